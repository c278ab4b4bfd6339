"""Datasets of measured equilibria: an open ``.npz`` format, written atomically, and collected through a robot
in resumable chunks (:func:`collect`: D_0, the reference set, ``tensegrax collect``).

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
import sys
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


class RunFolderError(ValueError):
    """A run folder this command cannot take: it holds another configuration's run, or a damaged record."""


def read_run_json(path: str | os.PathLike) -> dict:
    """A run's ``run.json`` (its configuration, ``preset`` with the network's ``vae`` among it); RunFolderError
    naming the file if it is not JSON or not such a record."""
    path = pathlib.Path(path)
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise RunFolderError(f"{path} holds no readable run configuration (not JSON: {e})") from None
    if not (isinstance(meta, dict) and isinstance(meta.get("preset"), dict) and isinstance(meta["preset"].get("vae"), dict)):
        raise RunFolderError(f"{path} holds no readable run configuration (no preset with its network, 'vae')")
    return meta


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
    """Load a dataset file; returns a dict with the FIELDS arrays plus ``config`` (dict) and ``model_hash``.

    Raises FileNotFoundError for a missing file and ValueError, naming the file and the problem in one line,
    for anything that is not a whole tensegrax dataset: not an npz (a text file, a truncated download),
    missing keys, or arrays whose shapes do not agree (u [N, 40], y [N, 3], nodes [N, 40, 3], converged and
    residual [N]). Values are checked by :func:`check_training_rows`, not here (a dataset may hold unsettled
    rows)."""
    import zipfile

    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"dataset {path} does not exist" if not path.exists() else f"dataset {path} is not a file")
    if not zipfile.is_zipfile(path):  # np.load would take a text file for a pickle and say so
        raise ValueError(f"{path} is not a readable dataset (npz): not a zip archive")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in FIELDS + ("config", "model_hash") if k not in z.files]
            if missing:
                raise ValueError(f"{path} is not a tensegrax dataset: missing {missing}")
            out = {k: z[k] for k in FIELDS}
            out["config"] = json.loads(str(z["config"]))
            out["model_hash"] = str(z["model_hash"])
    except (zipfile.BadZipFile, EOFError, OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path} is not a readable dataset (npz): {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    except ValueError as e:
        if "tensegrax dataset" in str(e):
            raise
        raise ValueError(f"{path} is not a readable dataset (npz): {str(e).splitlines()[0]}") from None
    n = len(out["u"])
    shapes = {"u": (n, 40), "y": (n, 3), "nodes": (n, 40, 3), "converged": (n,), "residual": (n,)}
    bad = [f"{k} {out[k].shape} (expected {v})" for k, v in shapes.items() if k in out and out[k].shape != v]
    if bad or n == 0:
        raise ValueError(f"{path}: arrays do not agree: " + (", ".join(bad) if bad else "no rows"))
    return out


def check_training_rows(u, y, settled, bounds) -> tuple[np.ndarray, str]:
    """The rows of a dataset a model may train on, and a note on the rows left out.

    Raises ValueError for non-finite pressures or pressures outside the valve box ``bounds`` (they were never
    measured as such); rows whose tip is not finite or that did not settle are left out and counted."""
    u, y = np.asarray(u, float), np.asarray(y, float)
    lo, hi = (np.asarray(b, float) for b in bounds)
    if not np.all(np.isfinite(u)):
        rows = np.flatnonzero(~np.isfinite(u).all(1))
        raise ValueError(f"non-finite pressures in rows {rows[:8].tolist()}{' ...' if len(rows) > 8 else ''}")
    out = np.flatnonzero(((u < lo - 1e-6) | (u > hi + 1e-6)).any(1))
    if len(out):
        raise ValueError(f"pressures outside the valve box [{lo.min():g}, {hi.max():g}] MPa in rows "
                         f"{out[:8].tolist()}{' ...' if len(out) > 8 else ''}")
    ok = np.asarray(settled, bool) & np.isfinite(y).all(1)
    dropped = int((~ok).sum())
    note = (f"{dropped} of {len(u)} rows left out ({int((~np.isfinite(y).all(1)).sum())} with a non-finite tip, "
            f"{int((~np.asarray(settled, bool)).sum())} unsettled)") if dropped else ""
    return ok, note


def load_training_data(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u [N, 40], y [N, 3], settled [N]) of a ``tensegrax collect`` dataset or of an active-learning run's
    ``initial.npz`` / ``final.npz`` (u, y and, in initial.npz, settled): one reader for training."""
    try:
        d = load_dataset(path)
        return d["u"], d["y"], d["converged"]
    except ValueError as e:
        if "missing" not in str(e):
            raise
    with np.load(path, allow_pickle=False) as z:  # load_dataset has opened it: a readable npz
        if not {"u", "y"} <= set(z.files):
            raise ValueError(f"{path} is neither a tensegrax dataset nor a run's initial/final.npz (needs u and y)")
        u, y = np.asarray(z["u"], float), np.asarray(z["y"], float)
        settled = np.asarray(z["settled"], bool) if "settled" in z.files else np.ones(len(u), bool)
    if u.ndim != 2 or u.shape[1] != 40 or y.shape != (len(u), 3) or settled.shape != (len(u),) or not len(u):
        raise ValueError(f"{path}: arrays do not agree: u {u.shape}, y {y.shape}, settled {settled.shape}")
    return u, y, settled


def measured(out) -> tuple[np.ndarray, np.ndarray, int]:
    """Every point a finished run's robot measured and settled: D_0 and all adopted points, however Algorithm 1's
    replacement bounded the online set (D_T, ``replaced.npz`` and D_0, each point once). Returns (u, y, missing):
    ``missing`` counts the adopted points no file holds, 0 unless the run began before ``replaced.npz`` was kept
    and an adopted point was replaced later."""
    out = pathlib.Path(out)
    d0, dT = np.load(out / "initial.npz"), np.load(out / "final.npz")
    ok0 = d0["settled"] & np.all(np.isfinite(d0["y"]), axis=1)
    parts = [(d0["u"][ok0], d0["y"][ok0]), (dT["u"], dT["y"])]
    if (out / "replaced.npz").exists():
        with np.load(out / "replaced.npz") as r:
            parts.append((r["u"], r["y"]))
    u, y = (np.concatenate([np.asarray(p[i], float) for p in parts]) for i in (0, 1))
    _, first = np.unique(u.astype(np.float32), axis=0, return_index=True)  # as the online set holds a row
    first = np.sort(first)  # D_0's rows first, at full precision
    rows = read_jsonl(out / "rounds.jsonl")
    missing = int(ok0.sum()) + (rows[-1]["adopted"] if rows else 0) - len(first)
    return u[first], y[first], missing


def measure_resumable(fn, u: np.ndarray, partial, chunk: int = 64, meta: dict | None = None, progress: bool = True,
                      desc: str = "measure", unit: str = "pt") -> dict:
    """Measure u [N, n] in chunks through ``fn(u_chunk) -> {name: array [k, ...]}``; returns the fields for all N.

    After every chunk ``partial`` (npz: u measured so far, the fields, ``meta`` as JSON) is rewritten
    atomically, so a kill loses at most the chunk in flight; a rerun with the same u and ``meta`` resumes
    after the last saved chunk (another u or meta starts over). The caller writes its result and removes
    ``partial``. The one resumable loop behind ``tensegrax collect``, D_0 and the reference set.
    """
    from tqdm import tqdm

    partial, tag = pathlib.Path(partial), json.dumps(meta, sort_keys=True, default=str)
    parts, done = {}, 0
    if partial.exists():
        with np.load(partial) as d:
            prev = {k: d[k] for k in d.files}
        if str(prev.pop("meta", "")) == tag and np.array_equal(prev["u"], u[: len(prev["u"])]):
            done = len(prev.pop("u"))
            parts = {k: [v] for k, v in prev.items()}
            if progress:
                print(f"resuming from {partial}: {done}/{len(u)} done", file=sys.stderr)
    with tqdm(total=len(u), initial=done, unit=unit, desc=desc, disable=not progress) as bar:
        while done < len(u):
            sl = slice(done, min(done + chunk, len(u)))
            for k, v in fn(u[sl]).items():
                parts.setdefault(k, []).append(np.asarray(v))
            done = sl.stop
            save_npz_atomic(partial, u=u[:done], meta=np.array(tag), **{k: np.concatenate(v) for k, v in parts.items()})
            bar.update(sl.stop - sl.start)
    return {k: np.concatenate(v) for k, v in parts.items()}


def _once(f):
    """A function that calls ``f()`` (None: nothing) on its first call only."""
    done = [f is None]

    def call():
        if not done[0]:
            done[0] = True
            f()

    return call


def collect(robot, u: np.ndarray, path, chunk: int = 64, progress: bool = True, desc: str = "collect D0",
            first=None) -> dict:
    """Measure u [N, n] through ``robot`` in chunks; resumable. Returns {u, y [N, m], settled [N]}.
    ``first()``, where given, is called once: after the first chunk this call measures, or at once if it
    measures none.

    Every chunk goes to ``<path>.partial.npz`` as it arrives (:func:`data.measure_resumable`); a rerun with
    the same u picks up where it stopped; the finished set goes to ``path`` atomically.
    """
    path = pathlib.Path(path)
    once = _once(first)
    if path.exists():
        d = dict(np.load(path))
        if not np.array_equal(d["u"], u):
            raise ValueError(f"{path} holds other inputs than this run's; use a fresh output folder")
        once()
        return d

    def measure(uc):
        m = robot.measure(uc)
        once()
        return {"y": np.asarray(m.y, float), "settled": np.asarray(m.settled, bool)}

    partial = path.with_suffix(".partial.npz")
    d = {"u": u, **measure_resumable(measure, u, partial, chunk, progress=progress, desc=desc)}
    once()  # (a resume with every chunk measured already)
    save_npz_atomic(path, **d)
    partial.unlink()
    return d
