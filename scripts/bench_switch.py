"""Host rounds beside a thread that traces: the interpreter's switch interval (Python's 5 ms against
``background.SWITCH_S``).

    python scripts/bench_switch.py --rounds 60 --out results/bench/bench_switch_cpu.json

The main thread runs host rounds of the toy arm's active learning (:class:`tensegrax.active.HostRound`: each wakes
from several waits on the device); a :class:`tensegrax.background.Background` traces the MJX settle of 8,192 inputs
over and over (a new function each time, so each is a real trace), as the reproduction's compiles beside the rounds
trace. Rounds alone, beside the tracing thread at
5 ms, and beside it at ``SWITCH_S``; each arm's mean round time. Prints a table and writes JSON.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np

from tensegrax import acquisition as acq
from tensegrax import active, background, toy, train, vae
from tensegrax.benchmeta import run_meta
from tensegrax.robot import Measurement
from tensegrax.sim.mjx import MjxSettler

CFG = vae.VAEConfig(n_u=3, n_y=2, n_z=1, hidden=(64, 32))
TC = train.TrainConfig(epochs=20, batch_size=50)
AC = acq.AcqConfig(populations=16, samples=64, elites=8, iterations=5, a=0.2)
AL = active.ALConfig(new_per_round=16, cem_budget=3, candidates=64, epochs_per_round=3)


class Arm:
    bounds = toy.BOUNDS

    def measure(self, u):
        y = toy.fk(np.asarray(u, float))
        return Measurement(y=y, settled=np.ones(len(u), bool), info={})


def rounds(host, state, n: int) -> float:
    """Mean seconds of n host rounds from ``state``."""
    t = time.perf_counter()
    for _ in range(n):
        state, _, _ = host(state, Arm())
    jax.block_until_ready(state)
    return (time.perf_counter() - t) / n


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=60)
    ap.add_argument("--out", default="results/bench/bench_switch_cpu.json")
    a = ap.parse_args()
    u, y = toy.sample(np.random.default_rng(0), 400)
    p = vae.init(CFG, jax.random.PRNGKey(0), toy.BOUNDS, y)
    state = active.init_state(p, train.init_opt_state(TC, p), train.make_dataset(u, y), jax.random.PRNGKey(2))
    host = active.HostRound(CFG, TC, AC, AL)
    rounds(host, state, 3)  # compiled
    settler = MjxSettler(batch_sizes=(8192,))
    spec = jax.ShapeDtypeStruct((8192, settler.model.nu), jnp.float32)
    rows = [{"arm": "alone", "switch_ms": 1e3 * background.sys.getswitchinterval(),
             "round_ms": 1e3 * rounds(host, state, a.rounds)}]
    for switch in (5e-3, background.SWITCH_S):
        background.SWITCH_S, stop, traces = switch, threading.Event(), []

        def trace():
            while not stop.is_set():
                t = time.perf_counter()
                jax.jit(lambda u: settler.solve_batch(settler.const, u)).trace(spec)  # a new function: traced anew
                traces.append(time.perf_counter() - t)

        b = background.Background("trace", trace)
        time.sleep(0.5)  # the thread is tracing
        ms = 1e3 * rounds(host, state, a.rounds)
        stop.set()
        b.join()
        rows.append({"arm": "beside a tracing thread", "switch_ms": 1e3 * switch, "round_ms": ms,
                     "traces": len(traces), "trace_s": float(np.mean(traces)) if traces else None})
    print("| rounds | switch interval | ms a round | the thread's traces (s each) |")
    print("|---|---|---|---|")
    for r in rows:
        tr = "-" if "traces" not in r else f"{r['traces']} ({r['trace_s']:.2f})" if r["traces"] else "0"
        print(f"| {r['arm']} | {r['switch_ms']:.1f} ms | {r['round_ms']:.1f} | {tr} |")
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": run_meta(), "rounds": a.rounds, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
