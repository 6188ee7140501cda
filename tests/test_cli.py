"""The command line as a user meets it: help, errors, JSON on stdout, and the quick flow suite."""
import json
import subprocess
import sys

import pytest

from mav_ssl.cli import EVAL_SUITES, _jsonable, build_parser, main


def run_cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "mav_ssl.cli", *args], capture_output=True, text=True, timeout=timeout)


def test_help_lists_commands_and_suites():
    out = run_cli("--help")
    assert out.returncode == 0
    for cmd in ("eval", "bench"):
        assert cmd in out.stdout
    out = run_cli("eval", "--help")
    assert out.returncode == 0
    for suite in EVAL_SUITES:
        assert suite in out.stdout


def test_unknown_suite_is_a_usage_error():
    out = run_cli("eval", "no-such-suite")
    assert out.returncode == 2
    assert "invalid choice" in out.stderr


def test_bad_value_gives_a_clear_error_not_a_traceback(capsys):
    assert main(["bench", "--frames", "3"]) == 2
    err = capsys.readouterr().err
    assert "--frames=3 should be >= 10" in err and "Traceback" not in err


def test_json_has_no_nan():
    assert _jsonable({"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": 2.5}}) == {"a": None, "b": [1.0, None], "c": {"d": 2.5}}
    json.dumps(_jsonable({"x": float("nan")}), allow_nan=False)


def test_every_subcommand_has_help():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, p in sub.choices.items():
        assert p.format_help().strip(), name


@pytest.mark.parametrize("model", ["linear"])
def test_eval_flow_quick_is_json_and_sane(model):
    out = run_cli("eval", "flow", "--quick", "--json", "--model", model)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)  # progress went to stderr, stdout is one JSON object
    for key in ("obstacle_auc", "obstacle_auc_by_condition", "divergence_rel_err_median",
                "derotation_residual_px_rms", "slope_err_deg_median", "frames"):
        assert key in result
    assert result["frames"] > 0
    # every bin is reported, measurable or not, so the limits show
    assert len(result["obstacle_auc_by_condition"]) == 3 * 2
    # exact derotation beats the small-angle shortcut on the same frames
    assert result["derotation_residual_px_rms"] < result["derotation_residual_px_rms_small_angle"]
