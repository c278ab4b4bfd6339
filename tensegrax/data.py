"""Datasets of measured equilibria: an open ``.npz`` format, written atomically.

File layout (numpy ``.npz``, readable with ``numpy.load`` from any language with an npz reader):

=============  =============  ======================================================
key            shape / dtype  meaning
=============  =============  ======================================================
u              [N, 40] f8     commanded pressures, MPa, cylinder order
y              [N, 3] f8      tip (top-ring centroid), m, NaN if not converged
nodes          [N, 40, 3] f8  node positions, m
converged      [N] bool       settle converged to a stable equilibrium
residual       [N] f8         final max generalised force, N or N m
config         [] str         JSON: how the data were made (command, seed, backend, ...)
model_hash     [] str         sha256 prefix of the MJCF text used
=============  =============  ======================================================
"""
from __future__ import annotations

import json
import os
import pathlib
import tempfile

import numpy as np

FIELDS = ("u", "y", "nodes", "converged", "residual")


def _write_atomic(path, write) -> pathlib.Path:
    """``write(f)`` to a temporary file in ``path``'s folder, synced, then renamed onto ``path``."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def save_npz_atomic(path: str | os.PathLike, **arrays) -> pathlib.Path:
    """Write ``arrays`` to ``path`` through a temporary file in the same folder and a rename."""
    return _write_atomic(path, lambda f: np.savez(f, **arrays))


def save_text_atomic(path: str | os.PathLike, text: str) -> pathlib.Path:
    """Write ``text`` (UTF-8) to ``path`` the same way: a kill leaves the old file or the new, never half."""
    return _write_atomic(path, lambda f: f.write(text.encode()))


def save_json_atomic(path: str | os.PathLike, obj, indent: int | None = None) -> pathlib.Path:
    """Write ``obj`` as JSON to ``path`` atomically (:func:`save_text_atomic`)."""
    return save_text_atomic(path, json.dumps(obj, indent=indent))


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """The rows of a JSON-lines log (none if it is missing), up to its last newline: each row is written
    with its newline, so text after the last one is a write cut short by a kill, and is left out (as
    ``snapshot.pack`` leaves it out). A complete line that is not JSON is a ValueError naming it."""
    path = pathlib.Path(path)
    text = path.read_text() if path.exists() else ""
    lines = [ln for ln in text[: text.rfind("\n") + 1].splitlines() if ln.strip()]
    rows = []
    for i, ln in enumerate(lines):
        try:
            rows.append(json.loads(ln))
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: line {i + 1} of {len(lines)} is not JSON ({e}); "
                             "only a last line without its newline can be cut by a kill") from e
    return rows


def save_dataset(path, u, y, nodes, converged, residual, config: dict, model_hash: str) -> pathlib.Path:
    n = len(u)
    for name, a in (("y", y), ("nodes", nodes), ("converged", converged), ("residual", residual)):
        if len(a) != n:
            raise ValueError(f"{name} has {len(a)} rows, u has {n}")
    return save_npz_atomic(path, u=np.asarray(u, float), y=np.asarray(y, float), nodes=np.asarray(nodes, float),
                           converged=np.asarray(converged, bool), residual=np.asarray(residual, float),
                           config=np.array(json.dumps(config, sort_keys=True)), model_hash=np.array(model_hash))


def load_dataset(path) -> dict:
    """Load a dataset file; returns a dict with the FIELDS arrays plus ``config`` (dict) and ``model_hash``."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"dataset {path} does not exist")
    with np.load(path, allow_pickle=False) as z:
        missing = [k for k in FIELDS + ("config", "model_hash") if k not in z.files]
        if missing:
            raise ValueError(f"{path} is not a tensegrax dataset: missing {missing}")
        out = {k: z[k] for k in FIELDS}
        out["config"] = json.loads(str(z["config"]))
        out["model_hash"] = str(z["model_hash"])
    return out
