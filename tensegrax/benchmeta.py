"""What every benchmark records next to its numbers: date, machine, commit, jax and device."""
from __future__ import annotations

import datetime
import os
import platform
import subprocess


def run_meta() -> dict:
    import jax

    # TENSEGRAX_COMMIT first: a device machine's copy of the tree may carry a .git of an older HEAD
    # (a lent device's copy named an older HEAD, "+dirty")
    commit = os.environ.get("TENSEGRAX_COMMIT", "")
    try:
        if not commit:
            # the project's own tree (the package's folder), not whatever checkout the process runs in
            here = os.path.dirname(os.path.abspath(__file__))
            commit = subprocess.run(["git", "-C", here, "rev-parse", "--short", "HEAD"], capture_output=True,
                                    text=True).stdout.strip()
            if commit and subprocess.run(["git", "-C", here, "status", "--porcelain", "--untracked-files=no"],
                                         capture_output=True, text=True).stdout.strip():
                commit += "+dirty"
    except OSError:
        commit = ""
    commit = commit or "unknown"
    dev = jax.devices()
    return {"date": datetime.date.today().isoformat(), "machine": platform.node(), "commit": commit,
            "jax": jax.__version__, "device": f"{len(dev)} x {dev[0].device_kind}", "cpu_cores": os.cpu_count(),
            "cpu": platform.processor() or platform.machine(), "xla_flags": os.environ.get("XLA_FLAGS", "")}
