"""``mav-ssl`` command line: one sub-command per job; ``--json`` prints one JSON object on stdout.

Human-readable text and progress go to stderr, so ``mav-ssl eval flow --json > flow.json`` works.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import math
import sys

from . import __version__

# Accuracy suites: name -> (module, one-line help). Each module has add_arguments(parser) and
# run(args) -> dict. Imported only when chosen, so one suite's dependencies never slow another.
EVAL_SUITES = {
    "flow": ("mav_ssl.eval.flow", "flow roughness, divergence, derotation and slope on rendered flights"),
    "appearance": ("mav_ssl.eval.appearance", "self-supervised obstacle appearance (textons, learner, Naive Bayes, dense map) learnt from flow"),
    "surfaces": ("mav_ssl.eval.surfaces", "traversable-surface classification (Low & Manzanera) on a landing field and a corridor"),
}


def _jsonable(obj):
    """NaN/inf are not JSON: report them as null rather than emit invalid JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalars
        return _jsonable(obj.item())
    return obj


def _print_result(result: dict, as_json: bool) -> None:
    if as_json:
        json.dump(_jsonable(result), sys.stdout, indent=2, sort_keys=False)
        sys.stdout.write("\n")
        return
    for line in _human_lines(_jsonable(result)):
        print(line)


def _human_lines(obj, prefix=""):
    if isinstance(obj, dict):
        for k, v in obj.items():
            if isinstance(v, dict) or (isinstance(v, list) and v and isinstance(v[0], dict)):
                yield f"{prefix}{k}:"
                yield from _human_lines(v, prefix + "  ")
            else:
                yield f"{prefix}{k}: {_fmt(v)}"
    elif isinstance(obj, list) and all(isinstance(v, dict) for v in obj):
        # rows of one table (e.g. figures per condition): one line each under a header
        cols = list(dict.fromkeys(k for row in obj for k in row))
        cells = [[_fmt(row.get(c)) for c in cols] for row in obj]
        widths = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(cols)]
        yield prefix + "  ".join(c.rjust(w) for c, w in zip(cols, widths))
        for r in cells:
            yield prefix + "  ".join(x.rjust(w) for x, w in zip(r, widths))


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def _add_eval(sub) -> None:
    p = sub.add_parser(
        "eval",
        help="accuracy suites on rendered flights",
        description="Run an accuracy suite on rendered flights and print its figures. "
        "Suites: " + "; ".join(f"{k}: {h}" for k, (_, h) in EVAL_SUITES.items()),
    )
    suites = p.add_subparsers(dest="suite", metavar="SUITE", required=True)
    for name, (module, help_text) in EVAL_SUITES.items():
        sp = suites.add_parser(name, help=help_text, description=help_text)
        sp.add_argument("--json", action="store_true", help="print one JSON object on stdout")
        importlib.import_module(module).add_arguments(sp)
        sp.set_defaults(func=_run_module(module))


def _run_module(module_name: str):
    def run(args):
        return importlib.import_module(module_name).run(args)

    return run


def _add_bench(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="per-stage timing on a standard rendered 320x240 sequence",
        description="Median per-stage time (ms) for a 320x240 frame, OpenCV and BLAS on one thread, "
        "over a standard rendered sequence. Baselines are timed in the same run so ratios are fair.",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    from . import bench

    bench.add_arguments(p)
    p.set_defaults(func=bench.run)


def _add_sim(sub) -> None:
    from .sim import vehicle

    p = sub.add_parser(
        "sim",
        help="the built-in MAVLink vehicle simulator (behaves as ArduPilot Copter on the wire)",
        description=vehicle.__doc__.strip().splitlines()[0] if vehicle.__doc__ else None,
    )
    vehicle.add_arguments(p)
    p.set_defaults(func=vehicle.run)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mav-ssl",
        description="Onboard vision for MAV landing: optical-flow surface roughness, self-supervised "
        "obstacle appearance, traversable-surface classification, MAVLink to ArduPilot/PX4.",
    )
    parser.add_argument("--version", action="version", version=f"mav-ssl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_eval(sub)
    _add_bench(sub)
    _add_sim(sub)
    return parser


@contextlib.contextmanager
def _blas_one_thread():
    """numpy's BLAS on one thread for every command.  The onboard loop is single-threaded and all
    its matrices are small: a multi-threaded BLAS spins more than it computes on them (the texton
    product of a frame, 30 x 41 @ 41 x 2028, took 7.7 ms on 2 busy cores against 0.15 ms on one)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        with _blas_one_thread():
            result = args.func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError) as exc:
        print(f"mav-ssl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    if isinstance(result, dict):
        _print_result(result, getattr(args, "json", False))
        return 0
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
