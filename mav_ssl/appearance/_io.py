"""Saving estimators as ``.npz``: constructor parameters as JSON, learned arrays as arrays (no pickle)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["save_npz", "load_npz"]


def _jsonable_params(params: dict) -> dict:
    out = {}
    for k, v in params.items():
        if isinstance(v, np.random.Generator):
            v = None  # a Generator's future draws are not part of the learned state
        if isinstance(v, tuple):
            v = list(v)
        if isinstance(v, np.generic):
            v = v.item()
        out[k] = v
    return out


def save_npz(path, kind: str, params: dict, arrays: dict, scalars: dict) -> Path:
    """Write ``kind``, ``params`` (JSON), ``scalars`` (JSON) and ``arrays`` into one ``.npz`` file."""
    path = Path(path)
    meta = {"kind": kind, "params": _jsonable_params(params), "scalars": scalars}
    arrays = {f"a_{k}": np.asarray(v) for k, v in arrays.items() if v is not None}
    with open(path, "wb") as fh:
        np.savez(fh, meta=np.array(json.dumps(meta)), **arrays)
    return path


def load_npz(path, kind: str) -> tuple[dict, dict, dict]:
    """Read what :func:`save_npz` wrote; ``ValueError`` if the file holds another kind of estimator."""
    with np.load(Path(path), allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        arrays = {k[2:]: z[k] for k in z.files if k.startswith("a_")}
    if meta.get("kind") != kind:
        raise ValueError(f"{path} holds a {meta.get('kind')!r}, not a {kind!r}")
    params = {k: (tuple(v) if isinstance(v, list) else v) for k, v in meta["params"].items()}
    return params, arrays, meta["scalars"]
