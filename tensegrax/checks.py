"""Checks of the counts and numbers a caller gives: one wording everywhere, bools refused as numbers; and the
nearest existing part of a path, which the output-path checks look at.

The bottom of the import order (numpy only), so that the settles, the presets, the learner, IK and the hardware
config all call the same checks.
"""
from __future__ import annotations

import pathlib

import numpy as np

#: the most points one dataset holds: D_0 of a preset, one ``tensegrax collect`` (both are held in memory;
#: 10^7 equilibria are a few hours of a GPU)
MAX_POINTS = 10_000_000


def is_int(v, least: int | None = None) -> bool:
    """v is an integer (Python or numpy; not a bool) and, where ``least`` is given, v >= least."""
    return bool(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and (least is None or v >= least))


def is_number(v, least: float | None = None, above: float | None = None) -> bool:
    """v is a finite real number (not a bool), >= ``least`` and > ``above`` where they are given."""
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
        return False
    return bool((least is None or v >= least) and (above is None or v > above))


def check_int(name: str, v, least: int = 1, none_ok: bool = False) -> None:
    """Raise ValueError naming ``name`` unless v is an integer >= least (or None where ``none_ok``)."""
    if not (none_ok and v is None) and not is_int(v, least):
        raise ValueError(f"{name} must be an integer >= {least}{' or None' if none_ok else ''}, got {v!r}")


def check_number(name: str, v, least: float | None = None, above: float | None = None) -> None:
    """Raise ValueError naming ``name`` unless v is a finite number >= least / > above (the bounds given)."""
    if not is_number(v, least, above):
        bound = "".join(f" {op} {b:g}" for op, b in ((">=", least), (">", above)) if b is not None)
        raise ValueError(f"{name} must be a finite number{bound}, got {v!r}")


def nearest_existing(path) -> pathlib.Path:
    """The nearest part of ``path`` that exists: the path itself, else its closest existing parent (a folder
    to be made under a file cannot be made)."""
    path = pathlib.Path(path)
    return next(p for p in (path, *path.parents) if p.exists())
