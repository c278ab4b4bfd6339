"""Run storage for the evaluation: content digests, and the reference set and trained models kept in a
reproduce folder's ``eval/`` under them (read back only under the key they were saved with)."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import shutil

import jax
import jax.numpy as jnp
import numpy as np

from . import checkpoint, evaluate, vae
from .data import save_npz_atomic


def digest(*arrays, **info) -> str:
    """A short hex digest of arrays (dtype, shape and bytes) and JSON-able ``info``: a cache key."""
    h = hashlib.sha256(json.dumps(info, sort_keys=True, default=str).encode())
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:20]


def model_key(cfg: vae.VAEConfig, tc, bounds, u, y, epochs: int, seed: int, model_seed: int = 0, **info) -> str:
    """The digest a model trained from scratch is kept under: its data u, y, the box ``bounds``, the
    configurations, epochs, the run's seed and the training seed (``info``: anything else it depends on, such as
    the tips that normalise its y). Active learning's model 0 and the evaluation's models share it."""
    return digest(u, y, *bounds, vae=dataclasses.asdict(cfg), train=dataclasses.asdict(tc), **info, epochs=int(epochs),
                  seed=int(seed), **({"model_seed": int(model_seed)} if model_seed else {}))


def load_reference(path, key: str) -> evaluate.ReferenceSet | None:
    """The reference set stored at ``path`` if it was built under ``key``, else None."""
    path = pathlib.Path(path)
    if not path.exists():
        return None
    with np.load(path) as d:
        return evaluate.ReferenceSet(y=d["y"], u=d["u"], kind=d["kind"]) if str(d["key"]) == key else None


def save_reference(path, key: str, ref: evaluate.ReferenceSet) -> None:
    save_npz_atomic(path, y=ref.y, u=ref.u, kind=ref.kind, key=np.array(key))


def load_model(directory, key: str, cfg: vae.VAEConfig) -> tuple[dict, dict] | None:
    """(params, per-epoch metrics) stored in ``directory`` if trained under ``key``, else None."""
    directory = pathlib.Path(directory)
    mpath = directory.parent / (directory.name + ".metrics.npz")
    step = checkpoint.latest_step(directory)
    if step is None or not mpath.exists() or checkpoint.restore_meta(directory, step)[1].get("key") != key:
        return None
    with np.load(mpath) as d:
        if str(d["key"]) != key:
            return None
        metrics = {k: d[k] for k in d.files if k != "key"}
    params = checkpoint.restore_tree(directory, {"params": checkpoint.params_template(cfg)}, step)["params"]
    # orbax gives arrays committed to a device, a model trained here has uncommitted ones: a jitted function takes
    # the placement into its key, so a model read back would compile every evaluation program again
    return jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a)), params), metrics


def save_model(directory, key: str, params, metrics: dict) -> None:
    """Metrics first (``<directory>.metrics.npz``), then the orbax checkpoint, the mark of a complete save."""
    directory = pathlib.Path(directory)
    metrics = {k: np.asarray(v) for k, v in metrics.items()}
    if directory.exists():  # a model of another key: orbax would not overwrite its step
        shutil.rmtree(directory)
    save_npz_atomic(directory.parent / (directory.name + ".metrics.npz"), key=np.array(key), **metrics)
    checkpoint.save_tree(directory, len(metrics["loss"]), {"params": params}, {"key": key}, keep=1)
