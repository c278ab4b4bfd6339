"""What every benchmark records next to its numbers: date, machine, commit, jax and device."""
from __future__ import annotations

import datetime
import os
import platform
import subprocess


def run_meta() -> dict:
    import jax

    try:  # a device machine gets a copy of the tree without .git: the caller passes TENSEGRAX_COMMIT
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
        if commit and subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                     capture_output=True, text=True).stdout.strip():
            commit += "+dirty"
    except OSError:
        commit = ""
    commit = commit or os.environ.get("TENSEGRAX_COMMIT", "unknown")
    dev = jax.devices()
    return {"date": datetime.date.today().isoformat(), "machine": platform.node(), "commit": commit,
            "jax": jax.__version__, "device": f"{len(dev)} x {dev[0].device_kind}", "cpu_cores": os.cpu_count(),
            "cpu": platform.processor() or platform.machine()}
