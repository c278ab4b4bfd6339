"""What a new process spends before the reproduction's settles can run, without and with their traced programs
kept on disk (:class:`tensegrax.jaxcache.Stored`), in one run.

    python scripts/bench_stored.py --out results/bench/bench_stored_cpu.json

Four fresh processes, one after another, sharing one new XLA cache folder: "off, cold" and "off, cached" (no
program store, each trace runs as before: XLA compiles, then reads its cache back), "stored, first" (the store
exports and writes each program; XLA compiles the exported programs) and "stored, again" (it reads them back,
and XLA its cache). Each compiles,
without running, the programs a paper reproduction compiles first: the MJX settle of 8,192 inputs (D_0), of
256 (a round's proposals), of 256 from given starts, and the refinement's IFT Jacobians of 128 samples. Per
program and process: seconds, and what the main thread spent tracing, lowering and compiling
(:class:`tensegrax.jaxcache.CompileClock`; "compile" includes reading XLA's cache back). Prints a table and
writes JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

from tensegrax.benchmeta import run_meta

_CHILD = r"""
import json, sys, time
import jax
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
from tensegrax import jaxcache
from tensegrax.sim import make_settler
from tensegrax.sim.implicit import ImplicitEquilibrium
if sys.argv[2].startswith("stored"):
    jaxcache.keep_programs(sys.argv[1] + "/" + jaxcache.PROGRAMS)
clock = jaxcache.CompileClock()
s = make_settler("mjx")
ie = ImplicitEquilibrium(s)
rows = {}
for name, f in (("settle 8,192", lambda: s.precompile(8192)), ("settle 256", lambda: s.precompile(256)),
                ("settle 256 from starts", lambda: s.precompile(256, starts=True)),
                ("IFT Jacobians 128", lambda: ie.precompile(128))):
    clock.lap()
    t = time.perf_counter()
    f()
    rows[name] = {"s": round(time.perf_counter() - t, 2), **clock.lap()}
print(json.dumps(rows))
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/bench/bench_stored_cpu.json")
    a = ap.parse_args()
    runs = {}
    with tempfile.TemporaryDirectory() as cache:
        for arm in ("off, cold", "off, cached", "stored, first", "stored, again"):
            env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
            out = subprocess.run([sys.executable, "-c", _CHILD, cache, arm], env=env, capture_output=True, text=True)
            if out.returncode:
                sys.exit(f"bench_stored: the {arm!r} process failed: {out.stderr.strip().splitlines()[-1:]}")
            runs[arm] = json.loads(out.stdout.strip().splitlines()[-1])
    print("seconds (trace / lower / compile) a program, each process")
    print(f"{'program':24s}" + "".join(f"{arm:>26s}" for arm in runs))
    for name in runs["off, cold"]:
        cells = [f"{r[name]['s']:7.2f} ({r[name]['trace']:.2f}/{r[name]['lower']:.2f}/{r[name]['compile']:.2f})"
                 for r in runs.values()]
        print(f"{name:24s}" + "".join(f"{c:>26s}" for c in cells))
    totals = {arm: round(sum(v["s"] for v in r.values()), 2) for arm, r in runs.items()}
    print("in all: " + ", ".join(f"{k} {v} s" for k, v in totals.items()))
    path = pathlib.Path(a.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"meta": run_meta(), "runs": runs, "totals_s": totals}, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
