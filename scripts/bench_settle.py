"""Converged equilibria per second: MJX (all local accelerators) vs C MuJoCo (all CPU cores), one run.

    python scripts/bench_settle.py --batches 1024,8192,32768,131072 --c-samples 4000

Prints a table and writes JSON (default runs/bench_settle.json). Every MJX row is timed on a second
call with fresh random inputs; the first call, which compiles, settles the same shape of mid-range
pressures (a few iterations), so ``first_call_s`` is ~ the compile time and a 128k row runs once.
Also checks MJX against C MuJoCo on --agree samples (max tip / node distance, mm). ``--contact on,off`` runs
the whole table for the committed asset (strut contact) and the contact-free model, one after the other.
``--starts reference,model``: each row also from learned starts (tensegrax.sim.starts): a quadratic map of the
pressures fitted, untimed, on the cold settles of --fit-samples other random inputs; the timed call includes
the prediction (on the device: MJX takes the starts there), and runs without the race against the reference pose
(a start that fails counts unconverged).
``--variants "factor=direction,compact=32;check_at=step"``: instead of the grid, one row a settler with those
``MjxOptions`` fields, all on the same inputs, each compared with C MuJoCo on the first --agree of them;
``--trace DIR`` adds each row's device kernels (a third call inside ``jax.profiler.trace``, scripts/trace_kernels.py).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time

import jax
import numpy as np

import trace_kernels  # scripts/, beside this file
from tensegrax import assets, robot
from tensegrax.benchmeta import run_meta
from tensegrax.sim import starts
from tensegrax.sim.mjx import MjxSettler
from tensegrax.sim.options import MjxOptions
from tensegrax.sim.mujoco_c import MujocoSettler


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", default="1024,8192")
    ap.add_argument("--c-samples", type=int, default=400)
    ap.add_argument("--agree", type=int, default=64)
    ap.add_argument("--mode", default="chord", choices=("chord", "newton"))
    ap.add_argument("--jac-chunk", default="0",
                    help="comma list: samples per chunk of Jacobians (MjxSettler.jac_chunk; 0: its default)")
    ap.add_argument("--res-chunk", default="0", help="comma list: samples per chunk of residuals "
                    "(MjxSettler.res_chunk; 0: its default; at least the batch: every sample's residual each iteration)")
    ap.add_argument("--tail", default="default", help="comma list of default/on/off: MjxSettler.tail_chunks "
                    "(a tail of stragglers in one small chunk; default: its own, on for an accelerator)")
    ap.add_argument("--max-halvings", default="default", help="comma list: MjxSettler.max_halvings "
                    "(default: its own; none: a sample never stops before max_iter)")
    ap.add_argument("--relin-frac", default="0.375,1.0",
                    help="comma list: Jacobian slots per iteration as a fraction of the batch (MjxSettler.relin_frac)")
    ap.add_argument("--pools", default="0",
                    help="comma list: 0 = settle each batch in one loop; P = stream it through P slots per device "
                         "(MjxSettler.pool; rows with P >= batch are skipped)")
    ap.add_argument("--broyden", default="0", help="comma list of 0/1: without / with Broyden updates "
                    "of the stored inverses between Jacobians (MjxSettler.broyden)")
    ap.add_argument("--stiffness", default="assembled", help="comma list: assembled (the closed form's Hessian element "
                    "by element, tensegrax.sim.stiffness), closed_form (forward mode of tensegrax.sim.statics' rest "
                    "force) and/or mjx (forward mode through MJX's pipeline); MjxSettler.stiffness")
    ap.add_argument("--step-residual", default="mjx", help="comma list: mjx (steps on MJX's residual) and/or "
                    "closed_form (steps on the closed form, MJX's residual decides at the end; MjxSettler.step_residual)")
    ap.add_argument("--contact", default="on", help="comma list of on/off: the committed asset (strut contact) "
                    "and/or the contact-free model (--no-strut-contact)")
    ap.add_argument("--factor", default="default", help="comma list of default/lu/inverse: MjxSettler.factor, "
                    "what a sample keeps of its stiffness between Jacobians (default: the settler's own)")
    ap.add_argument("--starts", default="reference", help="comma list of reference/model: settles from the "
                    "reference pose and/or from learned starts (tensegrax.sim.starts, fitted on --fit-samples)")
    ap.add_argument("--fit-samples", type=int, default=4096,
                    help="random inputs settled cold (untimed) to fit the learned starts on")
    ap.add_argument("--variants", default="", help="semicolon list of settler variants, each a comma list of "
                    "MjxOptions fields (e.g. 'factor=cholesky,check_at=step;jac_chunk=2048'; a tuple as "
                    "'shifts=1e-5/1e-3'; an empty item: the base settler): replaces the grid of --relin-frac ... --factor; every variant settles the same "
                    "inputs of each batch, and the first --agree of them are compared with C MuJoCo")
    ap.add_argument("--trace", default="", help="with --variants: a folder; every variant's row then settles its "
                    "inputs a third time inside jax.profiler.trace, and the row keeps the kernels' summary "
                    "(scripts/trace_kernels.py)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/bench_settle.json")
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    meta = {**run_meta(), "mode": a.mode}
    print(meta, flush=True)
    t0 = time.perf_counter()
    fracs = [float(f) for f in a.relin_frac.split(",")]
    stiff = [(st, sr) for st in a.stiffness.split(",") for sr in a.step_residual.split(",")]
    rows = []
    agree = {}
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)

    def dump():  # after every row, so a run cut short by a time limit keeps what it measured
        out.write_text(json.dumps({"meta": meta, "agreement": agree, "rows": rows}, indent=2))

    if set(a.tail.split(",")) - {"default", "on", "off"}:
        raise SystemExit(f"--tail takes default, on and/or off; got {a.tail!r}")
    if set(a.starts.split(",")) - {"reference", "model"}:
        raise SystemExit(f"--starts takes reference and/or model; got {a.starts!r}")
    for contact in a.contact.split(","):
        if contact not in ("on", "off"):
            raise SystemExit(f"--contact takes on and/or off; got {contact!r}")
        xml = assets.sim_xml(strut_contact=contact == "on")
        _bench_model(a, xml, "strut contact" if contact == "on" else "contact-free", rng, fracs, stiff, meta, t0,
                     rows, agree, dump)

    hdr = f"{'model':<14} {'backend':<56} {'batch':>7} {'s':>8} {'conv %':>7} {'eq/s':>10} {'iters':>6} {'max':>4} {'x C':>6}"
    print(hdr)
    for r in rows:
        if "error" in r:
            print(f"{r['model']:<14} {r['backend']:<56} {r['batch']:>7} {r['error']}")
            continue
        print(f"{r['model']:<14} {r['backend']:<56} {r['batch']:>7} {r['seconds']:>8.2f} {100 * r['converged_frac']:>7.2f} "
              f"{r['eq_per_s']:>10.0f} {r['iters_mean']:>6.1f} {r['iters_max']:>4} {r.get('x_c_mujoco', 1.0):>6.1f}")
    dump()


def _bench_model(a, xml, model, rng, fracs, stiff, meta, t0, rows, agree, dump):
    """The C MuJoCo row, the agreement check and the MJX grid of one model (rows tagged with its name)."""
    settlers = {}

    def settler(st, frac, pool=0, br=False, jc=0, rc=0, mh="default", tl="default", fa="default"):  # one per configuration, shared by the agreement check and the grid
        key = (st, frac, pool, br, jc, rc, mh, tl, fa)  # (learned starts run without the race: race_starts=False)
        if key not in settlers:
            kw = {} if mh == "default" else {"max_halvings": None if mh == "none" else int(mh)}
            settlers[key] = MjxSettler(xml=xml, jacobian_mode=a.mode, jac_chunk=jc or None, res_chunk=rc or None, **kw,
                                       tail_chunks=None if tl == "default" else tl == "on",
                                       relin_frac=frac,
                                       pool=pool or None, broyden=br, stiffness=st[0], step_residual=st[1],
                                       factor=None if fa == "default" else fa, race_starts=False)
        return settlers[key]

    settler(stiff[0], fracs[0])
    meta.setdefault("mjx_init_s", time.perf_counter() - t0)
    c = MujocoSettler(xml=xml)  # all cores

    # C MuJoCo on all cores
    u = robot.sample_uniform(rng, a.c_samples)
    c.settle(u[:32])
    t = time.perf_counter()
    ec = c.settle(u)
    dt = time.perf_counter() - t
    rows.append({"model": model, "backend": f"mujoco C, {c.nthread} threads", "batch": a.c_samples, "seconds": dt,
                 "converged_frac": float(ec.converged.mean()), "eq_per_s": float(ec.converged.sum() / dt),
                 "iters_mean": float(ec.iterations.mean()), "iters_max": int(ec.iterations.max())})
    print(rows[-1], flush=True)
    dump()
    c_rate = rows[-1]["eq_per_s"]

    start_model = _fit_starts(a, settler(stiff[0], fracs[0]), rng, meta, model, dump) if "model" in a.starts else None
    if start_model is not None:  # C MuJoCo from the same learned starts, the same inputs as its cold row
        starts.predict_starts(start_model, u).block_until_ready()  # compiled for this shape outside the timing
        t = time.perf_counter()
        ec2 = c.settle(u, qpos0=np.asarray(starts.predict_starts(start_model, u)))
        dt = time.perf_counter() - t
        rows.append({"model": model, "backend": f"mujoco C, {c.nthread} threads, learned starts", "batch": a.c_samples,
                     "seconds": dt, "converged_frac": float(ec2.converged.mean()),
                     "eq_per_s": float(ec2.converged.sum() / dt), "iters_mean": float(ec2.iterations.mean()),
                     "iters_max": int(ec2.iterations.max()), "starts": "model"})
        print(rows[-1], flush=True)
        dump()
    if a.variants:
        return _bench_variants(a, xml, model, rng, fracs[0], stiff[0], c, c_rate, start_model, rows, dump)
    # agreement on the accelerator, per stiffness mode (and from learned starts)
    ua = robot.sample_uniform(rng, a.agree)
    ecc = c.settle(ua)
    tag = lambda st: f"{st[0]}" + (", closed-form steps" if st[1] == "closed_form" else "")
    for st, learned in ((st, s) for st in stiff for s in a.starts.split(",")):
        q0 = np.asarray(starts.predict_starts(start_model, ua)) if learned == "model" else None
        em = settler(st, fracs[0]).settle(ua, qpos0=q0)
        both = em.converged & ecc.converged
        key = f"{model}, {tag(st)}" + (", learned starts" if learned == "model" else "")
        agree[key] = {"n": a.agree, "both_converged": int(both.sum()),
                      "tip_max_mm": float(1e3 * np.linalg.norm(em.tip - ecc.tip, axis=-1)[both].max()),
                      "node_max_mm": float(1e3 * np.linalg.norm(em.nodes - ecc.nodes, axis=-1)[both].max())}
        print("agreement", key, agree[key], flush=True)
        dump()

    pools = [int(p) for p in a.pools.split(",")]
    broydens = [bool(int(x)) for x in a.broyden.split(",")]
    chunks = [int(x) for x in a.jac_chunk.split(",")]
    rchunks = [int(x) for x in a.res_chunk.split(",")]
    halvings = a.max_halvings.split(",")
    tails = a.tail.split(",")
    factors = a.factor.split(",")
    grid = [(st, f, p, br, jc, rc, mh, tl, fa, int(b)) for st in stiff for f in fracs for p in pools for br in broydens
            for jc in chunks for rc in rchunks for mh in halvings for tl in tails for fa in factors
            for b in a.batches.split(",")]
    for (st, frac, pool, br, jc, rc, mh, tl, fa, B), learned in ((g, s) for g in grid for s in a.starts.split(",")):
        learned = learned == "model"
        mj = settler(st, frac, pool, br, jc, rc, mh, tl, fa)
        if pool and not mj.streams(B):  # the batch fits the pool: that row is the batch loop's
            continue
        name = (f"mjx ({a.mode}, relin {frac:g}" + (f", pool {pool}" if pool else "") + (", broyden" if br else "")
                + (f", jac chunk {mj.jac_chunk}" if len(chunks) > 1 else "")
                + (f", res chunk {mj.res_chunk}" if len(rchunks) > 1 else "")
                + (f", halvings {mj.max_halvings}" if len(halvings) > 1 else "")
                + (f", tail {tl}" if len(tails) > 1 else "")
                + (f", {mj.factor}" if len(factors) > 1 else "")
                + (", closed-form K" if st[0] == "closed_form" else "")
                + (", closed-form steps" if st[1] == "closed_form" else "")
                + (", learned starts)" if learned else ")"))
        start_of = (lambda u: starts.predict_starts(start_model, u)) if learned else (lambda u: None)
        try:
            eq, compile_s, dt = _timed_settle(mj, B, lambda: robot.sample_uniform(rng, B), start_of)
        except Exception as e:  # noqa: BLE001 - out of memory etc. is a result, reported as such
            rows.append({"model": model, "backend": name, "batch": B, "error": f"{type(e).__name__}: {str(e)[:200]}"})
            print(rows[-1], flush=True)
            dump()
            continue
        rows.append({"model": model, "backend": name, "batch": B, "relin_frac": frac, "pool": pool, "broyden": br,
                     "jac_chunk": mj.jac_chunk, "res_chunk": mj.res_chunk, "max_halvings": mj.max_halvings,
                     "tail_chunks": mj.tail_chunks, "stiffness": st[0], "factor": mj.factor,
                     "step_residual": st[1], "starts": "model" if learned else "reference",
                     "seconds": dt, "first_call_s": compile_s,
                     "converged_frac": float(eq.converged.mean()), "eq_per_s": float(eq.converged.sum() / dt),
                     "iters_mean": float(eq.iterations.mean()), "iters_max": int(eq.iterations.max()),
                     "relinearisations": mj.last_jacobians.tolist(),
                     "x_c_mujoco": float(eq.converged.sum() / dt / c_rate)})
        print(rows[-1], flush=True)
        dump()


def _variant(text: str) -> dict:
    """MjxOptions overrides of one --variants item: 'name=value,...' (ints, floats, true/false/none, a tuple of
    numbers as 'a/b/c', else text)."""
    out = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        name, sep, value = item.partition("=")
        if not sep or name not in {f.name for f in dataclasses.fields(MjxOptions)}:
            raise SystemExit(f"--variants: {item!r} is not field=value of an MjxOptions field")
        low = value.lower()
        if low in ("true", "false", "none"):
            out[name] = {"true": True, "false": False, "none": None}[low]
            continue
        if "/" in value:
            try:
                out[name] = tuple(float(v) for v in value.split("/"))
                continue
            except ValueError:
                raise SystemExit(f"--variants: {item!r}: a tuple is numbers separated by '/'") from None
        for kind in (int, float):
            try:
                out[name] = kind(value)
                break
            except ValueError:
                pass
        else:
            out[name] = value
    return out


def _bench_variants(a, xml, model, rng, frac, st, c, c_rate, start_model, rows, dump):
    """MJX rows of the --variants settlers on the same inputs per batch (and starts), each with its own agreement
    with C MuJoCo on the first --agree inputs (C settles them once per batch) and, against the first variant, the
    inputs whose converged flag differs."""
    variants = [_variant(v) for v in a.variants.split(";")]
    for B in (int(b) for b in a.batches.split(",")):
        u = robot.sample_uniform(rng, B)
        ec = c.settle(u[:a.agree])
        for learned in (s == "model" for s in a.starts.split(",")):
            first = None
            for kw in variants:
                opts = {**dict(jacobian_mode=a.mode, relin_frac=frac, stiffness=st[0], step_residual=st[1],
                               race_starts=False), **kw}
                name = "mjx (" + (", ".join(f"{k} {v}" for k, v in kw.items()) or "base") + (", learned starts)" if learned else ")")
                start_of = (lambda x: starts.predict_starts(start_model, x)) if learned else (lambda x: None)
                try:
                    mj = MjxSettler(xml=xml, **opts)
                    eq, compile_s, dt = _timed_settle(mj, B, lambda: u, start_of)
                except Exception as e:  # noqa: BLE001 - out of memory etc. is a result, reported as such
                    rows.append({"model": model, "backend": name, "batch": B, "error": f"{type(e).__name__}: {str(e)[:200]}"})
                    print(rows[-1], flush=True)
                    dump()
                    continue
                traced = _traced(a.trace, f"{B}-{len(rows)}", lambda: mj.settle(u, qpos0=start_of(u)).tip) if a.trace else None
                first = eq.converged if first is None else first
                both = eq.converged[:a.agree] & ec.converged
                tips = 1e3 * np.linalg.norm(eq.tip[:a.agree] - ec.tip, axis=-1)[both]
                rows.append({"model": model, "backend": name, "batch": B, "variant": kw, "options": repr(mj.options),
                             "starts": "model" if learned else "reference", "seconds": dt, "first_call_s": compile_s,
                             "converged_frac": float(eq.converged.mean()), "eq_per_s": float(eq.converged.sum() / dt),
                             "iters_mean": float(eq.iterations.mean()), "iters_max": int(eq.iterations.max()),
                             "relinearisations": mj.last_jacobians.tolist(),
                             "converged_unlike_first_variant": int(np.sum(eq.converged != first)),
                             "agree_both_converged": int(both.sum()),
                             "agree_tip_max_mm": float(tips.max()) if len(tips) else None,
                             "x_c_mujoco": float(eq.converged.sum() / dt / c_rate), "trace": traced})
                print({k: v for k, v in rows[-1].items() if k != "trace"}, flush=True)
                if traced:
                    trace_kernels.print_summary({**traced, "kernels": traced["kernels"][:15]})
                dump()


def _timed_settle(mj, B: int, inputs, start_of):
    """(Equilibrium, first call s, timed call s): mj settles B mid-range pressures (the compiling call, from
    start_of's starts), then ``inputs()``, timed, the prediction of the starts included."""
    t = time.perf_counter()
    mid = np.broadcast_to(mj.u_mid, (B, mj.u_mid.shape[0]))
    jax.block_until_ready(mj.settle(mid, qpos0=start_of(mid)).tip)
    compile_s = time.perf_counter() - t
    u = inputs()
    t = time.perf_counter()
    eq = mj.settle(u, qpos0=start_of(u))
    return eq, compile_s, time.perf_counter() - t


def _traced(folder, name, call):
    """The kernel summary (scripts/trace_kernels.py) of call() run inside jax.profiler.trace(folder/name)."""
    d = pathlib.Path(folder) / name
    with jax.profiler.trace(str(d)):
        jax.block_until_ready(call())
    return trace_kernels.summarise(d, top=60)


def _fit_starts(a, mj, rng, meta, model, dump):
    """Learned starts (tensegrax.sim.starts) fitted on --fit-samples random inputs settled cold by mj (untimed)."""
    t = time.perf_counter()
    u = robot.sample_uniform(rng, a.fit_samples)
    eq, q = mj.settle(u, return_qpos=True)
    settle_s = time.perf_counter() - t
    t = time.perf_counter()
    sm = starts.fit_for(mj.model, u[eq.converged], q[eq.converged])
    meta.setdefault("learned_starts", {})[model] = {"fit_samples": a.fit_samples, "fitted_on": int(sm.n_fit),
                                                    "settle_s": settle_s, "fit_s": time.perf_counter() - t}
    print("learned starts", model, meta["learned_starts"][model], flush=True)
    dump()
    return sm


if __name__ == "__main__":
    main()
