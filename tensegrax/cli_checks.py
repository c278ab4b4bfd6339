"""What the command line checks before any work: an output path it can write, a hardware config it can read,
training arguments. Each refuses with SystemExit and one line naming the problem (no traceback, nothing
written)."""
from __future__ import annotations

import os
import pathlib

from .checks import is_number, nearest_existing

#: the widest layer ``tensegrax train --hidden`` takes (the paper's is 512; 1e8 exhausted a 24 GiB machine)
MAX_WIDTH = 65_536


def writable_file(out: str, what: str) -> None:
    """SystemExit unless ``out`` can be written as a new file: not a folder, under no file, not read-only,
    and no existing file it would overwrite."""
    import tempfile

    path = pathlib.Path(out)
    if path.is_dir():
        raise SystemExit(f"{what} {out} is a folder; name a file")
    if path.exists():
        raise SystemExit(f"{what} {out} exists; choose another name or delete it (it is not overwritten)")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, prefix=".write-check-"):
            pass
    except OSError as e:
        raise SystemExit(f"{what} {out} cannot be written: {e.strerror or e}")


def writable_folder(out: str, what: str) -> None:
    """SystemExit unless ``out`` is a folder, or can be made one, that can be written: not a file, under no
    file, not read-only. Nothing is created."""
    path = pathlib.Path(out)
    if path.exists() and not path.is_dir():
        raise SystemExit(f"{what} {out} is a file; name a folder")
    top = nearest_existing(path)
    if not top.is_dir():
        raise SystemExit(f"{what} {out} cannot be made: {top} is a file")
    if not os.access(top, os.W_OK | os.X_OK):
        raise SystemExit(f"{what} {out} cannot be written: {top} is read-only")


def hw_config(a):
    """The ``--hw-config`` file of the command ``a`` loaded (:func:`tensegrax.hw.config.load`), with the DDS
    domain it will use checked (``--domain``, else the config's, else ``ROS_DOMAIN_ID``); SystemExit naming
    the problem (missing file, bad TOML, a missing or mistyped entry, a limit the valves cannot take, a domain
    outside 0-232). Needs the hardware extra (the callers import it first)."""
    from .hw import config as hwc
    from .hw import msgs

    try:
        cfg = hwc.load(a.hw_config)
        msgs.domain_id(a.domain if getattr(a, "domain", None) is not None else cfg.domain_id)
        return cfg
    except (OSError, ValueError) as e:
        raise SystemExit(f"tensegrax {a.cmd}: {e}")


def train_args(a) -> tuple[int, ...]:
    """``tensegrax train``'s arguments: the encoder widths from --hidden; SystemExit naming every bad argument,
    before anything is read."""
    bad = [f"--{k.replace('_', '-')} must be an integer >= 1, got {getattr(a, k)}"
           for k in ("epochs", "batch_size", "chunk_epochs") if getattr(a, k) < 1]
    if not (is_number(a.lr, above=0) and a.lr <= 1):
        bad.append(f"--lr must be a finite number in (0, 1], got {a.lr}")
    if not is_number(a.gamma, least=0):
        bad.append(f"--gamma must be a finite number >= 0, got {a.gamma}")
    try:
        hidden = tuple(int(h) for h in a.hidden.split(","))
        if not hidden or min(hidden) < 1 or max(hidden) > MAX_WIDTH or len(hidden) > 16:
            raise ValueError
    except ValueError:
        bad.append(f"--hidden must be 1-16 comma-separated integers in 1-{MAX_WIDTH:,}, got {a.hidden!r}")
        hidden = ()
    from .vae import ACTIVATIONS

    if a.activation not in ACTIVATIONS:
        bad.append(f"--activation must be one of {', '.join(sorted(ACTIVATIONS))}, got {a.activation!r}")
    if bad:
        raise SystemExit("tensegrax train: " + "; ".join(bad))
    return hidden
