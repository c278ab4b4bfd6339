"""Orbax checkpoints of trained models and of active learning's state: each step written atomically, the newest
readable one restored (a damaged step set aside, never deleted), shapes from a template or from the files."""
from __future__ import annotations

import dataclasses
import pathlib

import jax

from . import vae
from .train import TrainConfig, init_opt_state


def save_tree(directory, step: int, tree, meta: dict, keep: int = 3):
    """Save a pytree of arrays and a JSON ``meta`` under ``directory/step`` (orbax; atomic per step)."""
    import orbax.checkpoint as ocp

    directory = pathlib.Path(directory).absolute()
    with ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep)) as mgr:
        mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta)))
        mgr.wait_until_finished()


def complete_steps(directory) -> list[int]:
    """Steps (ascending) that orbax finalised in ``directory``: integer-named folders with their
    ``_CHECKPOINT_METADATA``. A step folder without it is a save cut short, not a checkpoint (orbax's own
    ``latest_step`` would count it)."""
    d = pathlib.Path(directory)
    if not d.is_dir():
        return []
    return sorted(int(p.name) for p in d.iterdir()
                  if p.is_dir() and p.name.isdigit() and (p / "_CHECKPOINT_METADATA").exists())


def latest_step(directory) -> int | None:
    """The newest complete step in ``directory`` (None if there is none)."""
    steps = complete_steps(directory)
    return steps[-1] if steps else None


def set_aside(directory, keep_through: int | None) -> list[str]:
    """Rename every step folder of ``directory`` above ``keep_through`` (all of them for None) to
    ``<step>.unreadable`` (kept, not deleted), so that orbax, which skips a save at or below its newest
    step, writes the next ones. Returns the new names."""
    moved = []
    for p in sorted(pathlib.Path(directory).iterdir()):
        if p.is_dir() and p.name.isdigit() and (keep_through is None or int(p.name) > keep_through):
            dest = p.with_name(p.name + ".unreadable")
            n = 1
            while dest.exists():
                dest, n = p.with_name(f"{p.name}.unreadable{n}"), n + 1
            p.rename(dest)
            moved.append(dest.name)
    return moved


def restore_newest(directory, restore):
    """(step, restore(step)) of the newest complete step of ``directory`` that can be read, or (None, None)
    when it has none. A step that cannot be read (a corrupted file) is set aside with a warning on stderr
    that names it and the error, and the one before it is tried; so are step folders that never completed.
    Raises RuntimeError when no step can be read (they are all set aside then)."""
    import sys

    steps = complete_steps(directory)
    errors = []
    for step in reversed(steps):
        try:
            value = restore(step)
        except Exception as e:  # noqa: BLE001 - orbax/tensorstore raise many kinds for a damaged file
            errors.append(f"step {step}: {type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ''}")
            print(f"warning: checkpoint {pathlib.Path(directory) / str(step)} cannot be read ({errors[-1]}); "
                  "trying the one before", file=sys.stderr)
            continue
        moved = set_aside(directory, step)
        if moved:
            print(f"warning: resuming from step {step}; set aside {', '.join(moved)} in {directory}", file=sys.stderr)
        return step, value
    if steps:
        set_aside(directory, None)
        raise RuntimeError(f"no checkpoint in {directory} can be read ({'; '.join(errors)}); all set aside")
    return None, None


def restore_meta(directory, step: int | None = None) -> tuple[int, dict]:
    """(step, meta) of ``step`` (default: latest). Raises FileNotFoundError if there is no checkpoint."""
    import orbax.checkpoint as ocp

    directory = pathlib.Path(directory).absolute()
    step = latest_step(directory) if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {directory}")
    with ocp.CheckpointManager(directory) as mgr:
        return step, mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]


def restore_tree(directory, target, step: int):
    """The pytree saved at ``step``, restored into the structure, shapes and dtypes of ``target``."""
    import orbax.checkpoint as ocp

    directory = pathlib.Path(directory).absolute()
    with ocp.CheckpointManager(directory) as mgr:
        return mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target)))["state"]


def restore_saved(directory, step: int):
    """The pytree saved at ``step`` in its own structure, on this machine's first device: a checkpoint written
    on another machine (a GPU run packed for a CPU) restores without a target, which orbax refuses because the
    saved shardings name devices this machine does not have."""
    import orbax.checkpoint as ocp

    directory = pathlib.Path(directory).absolute()
    here = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    saved = ocp.StandardCheckpointHandler().metadata(directory / str(step) / "state")
    target = jax.tree_util.tree_map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=here), saved)
    return restore_tree(directory, target, step)


def save_checkpoint(directory, step: int, params, opt_state, cfg: vae.VAEConfig, tc: TrainConfig,
                    extra: dict | None = None, keep: int = 3):
    """Save params (incl. normalisation), optimiser state and configs under ``directory/step``."""
    meta = {"vae": dataclasses.asdict(cfg), "train": dataclasses.asdict(tc), **(extra or {})}
    save_tree(directory, step, {"params": params, "opt_state": opt_state}, meta, keep=keep)


def configs_from_meta(meta: dict) -> tuple[vae.VAEConfig, TrainConfig]:
    cfg = vae.VAEConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["vae"].items()})
    return cfg, TrainConfig(**meta["train"])


def params_template(cfg: vae.VAEConfig):
    """Parameters of the right structure and shapes (values meaningless), a restore target (:func:`vae.template`)."""
    return vae.template(cfg)


def load_checkpoint(directory, step: int | None = None):
    """Returns (params, opt_state, VAEConfig, TrainConfig, meta) of ``step`` (default: latest)."""
    step, meta = restore_meta(directory, step)
    cfg, tc = configs_from_meta(meta)
    params0 = params_template(cfg)
    state = restore_tree(directory, {"params": params0, "opt_state": init_opt_state(tc, params0)}, step)
    return state["params"], state["opt_state"], cfg, tc, meta
