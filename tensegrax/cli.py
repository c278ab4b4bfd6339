"""The ``tensegrax`` command line."""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import pathlib
import shlex
import sys
import time

import numpy as np

from . import assets, cli_checks, cli_ik, jaxcache, snapshot
from .checks import MAX_POINTS
from .data import RunFolderError
from .cli_ik import CONTACT_HELP


@contextlib.contextmanager
def log_above_bars():
    """Console log records (JAX_LOG_COMPILES's compile lines among them) on lines of their own above
    tqdm's progress bars, not glued to a bar's last draw: a root stderr handler if none is set, its
    output routed through ``tqdm.write`` while the block runs; the logging setup is restored after."""
    import logging

    from tqdm.contrib.logging import logging_redirect_tqdm

    own = None if logging.root.handlers else logging.StreamHandler()  # stderr, "%(message)s"
    if own is not None:
        logging.root.addHandler(own)
    try:
        with logging_redirect_tqdm():
            yield
    finally:
        if own is not None:
            logging.root.removeHandler(own)


def _collect_args(a) -> None:
    bad = []
    if not 1 <= a.n <= MAX_POINTS:
        bad.append(f"--n must be between 1 and {MAX_POINTS:,}, got {a.n}")
    if a.chunk < 1:
        bad.append(f"--chunk must be >= 1, got {a.chunk}")
    if a.threads is not None and a.threads < 1:
        bad.append(f"--threads must be >= 1, got {a.threads}")
    if a.seed < 0:
        bad.append(f"--seed must be >= 0, got {a.seed}")
    if not a.out.endswith(".npz"):  # the dataset is a numpy .npz archive, and its name should say so
        bad.append(f"--out must name an .npz file, got {a.out}")
    if bad:
        raise SystemExit("tensegrax collect: " + "; ".join(bad))
    cli_checks.writable_file(a.out, "tensegrax collect: --out")


def _collect(a) -> int:
    from . import data, robot
    from .sim import make_settler, resolve_backend

    _collect_args(a)
    xml = assets.sim_xml(a.strut_contact)
    backend = resolve_backend(a.backend)  # the dataset records the physics it was settled with, not "auto"
    settler = make_settler(backend, nthread=a.threads, xml=xml)
    rng = np.random.default_rng(a.seed)
    u = robot.sample_uniform(rng, a.n)
    config = {"command": "collect", "n": a.n, "seed": a.seed, "backend": backend, "strut_contact": a.strut_contact,
              "sampling": "uniform, paper layer ranges", "chunk": a.chunk}
    mh = assets.model_hash(xml)
    partial = a.out + ".partial.npz"
    t0 = time.time()

    def settle(uc):
        eq = settler.settle(uc)
        return {"y": np.where(eq.converged[:, None], eq.tip, np.nan), "nodes": eq.nodes, "converged": eq.converged,
                "residual": eq.residual}

    cat = data.measure_resumable(settle, u, partial, a.chunk, meta={**config, "model_hash": mh},
                                 progress=not a.quiet, desc="settle", unit="eq")
    data.save_dataset(a.out, u, config=config, model_hash=mh, **cat)
    os.unlink(partial)
    conv = cat["converged"].mean()
    print(json.dumps({"out": a.out, "n": a.n, "converged_fraction": float(conv),
                      "seconds": round(time.time() - t0, 2)}))
    return 0


def _train(a) -> int:
    import jax
    from tqdm import tqdm

    from . import checkpoint, data, robot, train, vae
    from .sim.common import actuator_bounds

    hidden = cli_checks.train_args(a)
    cli_checks.writable_folder(a.out, "tensegrax train: --out")
    try:  # the dataset and the output folder are checked before anything is compiled or written
        u, y, settled = data.load_training_data(a.data)
        ok, note = data.check_training_rows(u, y, settled, actuator_bounds())
        cfg = vae.VAEConfig(hidden=hidden, activation=a.activation)
        tc = train.TrainConfig(epochs=a.epochs, batch_size=a.batch_size, learning_rate=a.lr, gamma=a.gamma)
    except (OSError, ValueError, TypeError) as e:
        raise SystemExit(f"tensegrax train: {a.data}: {e}" if str(a.data) not in str(e) else f"tensegrax train: {e}")
    if ok.sum() < 2:
        raise SystemExit(f"tensegrax train: {a.data} has {int(ok.sum())} usable rows (a model needs 2 or more)")
    if checkpoint.latest_step(pathlib.Path(a.out) / "checkpoint") is not None:  # a refusal is the only line
        raise SystemExit(f"tensegrax train: {a.out} already holds a trained model; choose another --out "
                         "(nothing there is overwritten)")
    if note:
        print(f"tensegrax train: {note}", file=sys.stderr)
    if tc.batch_size > ok.sum():  # the same training (padding rows weigh 0), without a minibatch of padding
        tc = dataclasses.replace(tc, batch_size=int(ok.sum()))
        print(f"tensegrax train: --batch-size {a.batch_size} is more than the {tc.batch_size} usable rows: one "
              f"minibatch of {tc.batch_size} an epoch", file=sys.stderr)
    ds = train.make_dataset(u, y, mask=ok, n_u=cfg.n_u, n_y=cfg.n_y)  # checks before compiling
    key = jax.random.PRNGKey(a.seed)
    kinit, key = jax.random.split(key)
    params = vae.init(cfg, kinit, robot.paper_bounds(), y, mask=ok)
    opt_state = train.init_opt_state(tc, params)
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    mfile = out / "metrics.jsonl"
    mfile.write_text("")
    t0 = time.time()
    with tqdm(total=a.epochs, unit="epoch", desc="train", disable=a.quiet) as bar, mfile.open("a") as mf:
        def log(done, m):
            e = len(m["loss"])
            for i in range(e):
                row = {"epoch": done - e + i + 1, **{n: float(m[n][i]) for n in ("loss", "recon", "kl", "task", "u_mse")},
                       "kl_units": [round(float(x), 5) for x in m["kl_units"][i]]}
                mf.write(json.dumps(row) + "\n")
            mf.flush()
            bar.update(e)
            bar.set_postfix(loss=f"{float(m['loss'][-1]):.3f}", active=int((m["kl_units"][-1] > 0.1).sum()))

        params, opt_state, m = train.fit(cfg, tc, params, opt_state, ds, key, a.epochs,
                                         chunk=min(a.chunk_epochs, a.epochs), on_chunk=log)
    checkpoint.save_checkpoint(out / "checkpoint", a.epochs, params, opt_state, cfg, tc,
                          extra={"data": str(a.data), "seed": a.seed, "n_valid": int(ok.sum())})
    print(json.dumps({"out": str(out), "epochs": a.epochs, "n_valid": int(ok.sum()), "final_loss": float(m["loss"][-1]),
                      "active_units(kl>0.1)": int((m["kl_units"][-1] > 0.1).sum()),
                      "seconds": round(time.time() - t0, 2)}))
    return 0


def _robot(a, backend: str | None = None):
    """The robot named by --robot (sim: C MuJoCo or MJX by --backend, or by ``backend``) and its name for
    the run's metadata, which a resume must match. ``--backend auto`` is named by the backend it resolved
    to here, so a run begun on a GPU (MJX) is not resumed on a CPU (C MuJoCo) without notice."""
    from . import robot
    from .sim import resolve_backend

    warm = {"auto": None, "on": True, "learned": True, "off": False}[a.warm_starts]
    if a.robot == "sim":
        if warm and _traced(a):  # before anything is built or measured
            raise SystemExit(f"--warm-starts {a.warm_starts} keeps the equilibria on the host, so its rounds are host rounds: "
                             "pass --rounds-mode host or auto, or --warm-starts off for traced rounds")
        backend = resolve_backend(backend or a.backend)
        rob = robot.SimRobot(backend=backend, xml=assets.sim_xml(a.strut_contact), warm_start=warm,
                             learned_starts=a.warm_starts == "learned")
        return rob, f"sim:{backend}" + ("+strut-contact" if a.strut_contact else "")
    if a.robot == "hardware":
        if warm is not None:
            raise SystemExit("--warm-starts is the simulated robot's; the hardware measures every point itself")
        try:
            from .hw.robot import HardwareRobot
        except ImportError as e:
            raise SystemExit(f"--robot hardware needs the hardware extra (pip install 'tensegrax[hardware]'): {e}")
        if not a.arm:  # an unarmed adapter sends nothing, so its first point would stop the run
            raise SystemExit("--robot hardware sends nothing without --arm: pass --arm once the rig is ready")
        log = a.hw_log or os.path.join(a.out, "hardware")
        return HardwareRobot(cli_checks.hw_config(a), armed=a.arm, log_dir=log, domain=a.domain), "hardware"
    raise SystemExit(f"unknown robot {a.robot!r}")


def _add_robot_args(p):
    p.add_argument("--robot", default="sim", choices=["sim", "hardware"])
    p.add_argument("--backend", default="auto", choices=["auto", "mjx", "mujoco"], help="simulator backend")
    p.add_argument("--no-strut-contact", dest="strut_contact", action="store_false", help=CONTACT_HELP)
    p.add_argument("--hw-config", default=None, help="hardware TOML (default: the packaged default.toml)")
    p.add_argument("--arm", action="store_true", help="hardware: allow sending commands (nothing is sent without it)")
    p.add_argument("--domain", type=int, default=None, help="DDS domain (default: config, then ROS_DOMAIN_ID)")
    p.add_argument("--hw-log", default=None, help="hardware: command/pose/measurement logs (default: OUT/hardware)")


def _add_experiment_args(p, out: str):
    p.add_argument("--preset", default="small", choices=["small", "paper"])
    p.add_argument("--rounds", type=int, default=None, help="override the preset's round limit")
    p.add_argument("--n-initial", type=int, default=None, help="override the preset's |D0|")
    p.add_argument("--new-per-round", type=int, default=None, help="override the preset's S")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="wall-clock budget of the active-learning rounds (no round starts that would end "
                        "after it; a rerun resumes)")
    p.add_argument("--rounds-mode", default="auto", choices=["auto", "traced", "host"],
                   help="traced: the MJX settle inside the compiled round; host: compiled propose / host "
                        "measure / compiled update (any robot); auto: traced where the robot allows it")
    p.add_argument("--warm-starts", default="auto", choices=["auto", "on", "learned", "off"],
                   help="simulated robot: start each settle from the nearest equilibrium it has settled (auto: on "
                        "with C MuJoCo, off with MJX; on: MJX races each start against the reference pose, host rounds; "
                        "learned: on, and the rows without a near bent neighbour from a quadratic map of the pressures "
                        "to the pose fitted on the kept equilibria, tensegrax.sim.starts)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=out)
    p.add_argument("--quiet", action="store_true")


def _preset(a):
    import dataclasses

    from . import pipeline

    overrides = {k: v for k, v in (("max_rounds", a.rounds), ("n_initial", a.n_initial)) if v is not None}
    try:  # a bad override is refused before the robot is built or anything measured; all at once, so the
        # checks that relate fields (|D_0| against S) see the final values
        if a.new_per_round is not None:
            al = pipeline.get_preset(a.preset).al
            overrides["al"] = dataclasses.replace(al, new_per_round=a.new_per_round)
        preset = pipeline.get_preset(a.preset, **overrides)
    except ValueError as e:
        raise SystemExit(f"--rounds / --n-initial / --new-per-round: {e}") from e
    return preset


def _traced(a) -> bool | None:
    """run_active_learning's ``traced`` from --rounds-mode (and active-learn's older --no-traced)."""
    if not getattr(a, "traced", True):
        return False
    return {"auto": None, "traced": True, "host": False}[a.rounds_mode]


def _budget(a) -> float | None:
    if a.max_minutes is None:
        return None
    if not a.max_minutes >= 0:
        raise SystemExit(f"--max-minutes must be >= 0, got {a.max_minutes}")
    return 60.0 * a.max_minutes


def _emulate(a) -> int:
    from .hw.emulator import Emulator

    em = Emulator(cli_checks.hw_config(a), domain=a.domain, log_path=a.log, seed=a.seed)
    print(json.dumps({"emulating": True, "domain": em.domain, "command_topic": em.cfg.command_topic,
                      "pose_topic": em.cfg.pose_topic}), flush=True)
    em.run_forever()
    return 0


def _run_args(a) -> None:
    """What active-learn and reproduce check before run.json is written or the robot built."""
    if a.seed < 0:
        raise SystemExit(f"--seed must be >= 0, got {a.seed}")
    cli_checks.writable_folder(a.out, f"tensegrax {a.cmd}: --out")


def _active_learn(a) -> int:
    from . import pipeline

    _run_args(a)
    preset = _preset(a)
    rob, name = _robot(a)
    stops = ()  # what stops a run on the rig: one line, and what was measured is kept for the rerun
    if a.robot == "hardware":
        from .hw.robot import HardwareError

        stops = (HardwareError,)
    try:
        summary = pipeline.run_active_learning(a.out, preset, rob, seed=a.seed, robot_name=name,
                                               traced=_traced(a), progress=not a.quiet,
                                               time_budget_s=_budget(a))
    except RunFolderError as e:  # another run's folder, or a damaged run.json
        raise SystemExit(f"tensegrax active-learn: {e}")
    except stops as e:
        raise SystemExit(f"tensegrax active-learn: {e}{_where(a)}; every point measured is kept in "
                         f"{os.path.join(a.hw_log or os.path.join(a.out, 'hardware'), 'measurements.jsonl')}: rerun the same "
                         "command to resume")
    finally:
        if hasattr(rob, "close"):
            rob.close()
    print(json.dumps(summary))
    return 0


def _reproduce(a) -> int:
    if a.model_seeds < 1:  # before any measurement or training
        raise SystemExit(f"--model-seeds must be >= 1, got {a.model_seeds}")
    _run_args(a)
    preset = _preset(a)
    rob, name = _robot(a)
    ev_rob, ev_name = (rob, name) if a.eval_backend == "same" else _robot(a, a.eval_backend)
    from . import reproduction

    try:
        res = reproduction.reproduce(a.out, preset, rob, seed=a.seed, robot_name=name, progress=not a.quiet,
                                     time_budget_s=_budget(a), traced=_traced(a), command=a.command,
                                     model_seeds=a.model_seeds, eval_robot=ev_rob, eval_robot_name=ev_name)
    except RunFolderError as e:  # another run's folder, or a damaged run.json
        raise SystemExit(f"tensegrax reproduce: {e}")
    print((pathlib.Path(a.out) / "report.md").read_text())
    print(json.dumps({"out": a.out, "seconds": res["seconds"]}))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="tensegrax", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect", help="settle N random paper-range pressure vectors and save a dataset")
    c.add_argument("--n", type=int, default=200)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--out", default="runs/collect.npz", help="the dataset (a new .npz file)")
    c.add_argument("--backend", default="auto", choices=["auto", "mjx", "mujoco"],
                   help="auto: MJX on an accelerator, C MuJoCo on CPU")
    c.add_argument("--threads", type=int, default=None)
    c.add_argument("--no-strut-contact", dest="strut_contact", action="store_false", help=CONTACT_HELP)
    c.add_argument("--chunk", type=int, default=64)
    c.add_argument("--quiet", action="store_true")
    c.set_defaults(func=_collect)
    t = sub.add_parser("train", help="train the VAE kinematics model on a dataset (checkpoint + metrics.jsonl)")
    t.add_argument("--data", required=True, help="dataset .npz from `tensegrax collect`")
    t.add_argument("--epochs", type=int, default=500)
    t.add_argument("--batch-size", type=int, default=100)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--gamma", type=float, default=1.0, help="KL weight of eq. 7")
    t.add_argument("--hidden", default="512,256,128", help="encoder widths (decoder mirrored)")
    t.add_argument("--activation", default="elu")
    t.add_argument("--chunk-epochs", type=int, default=10, help="epochs per compiled call (progress granularity)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", default="runs/train")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=_train)
    al = sub.add_parser("active-learn", help="active learning (Algorithms 1-2): D0, model 0, T rounds; "
                        "checkpoints every 30 s and resumes")
    _add_experiment_args(al, "runs/active")
    _add_robot_args(al)
    al.add_argument("--no-traced", dest="traced", action="store_false",
                    help="the same as --rounds-mode host")
    al.set_defaults(func=_active_learn)
    r = sub.add_parser("reproduce", help="section V: active learning, random vs active model, evaluation, "
                       "figures and report.md")
    _add_experiment_args(r, "runs/reproduce")
    r.add_argument("--backend", default="auto", choices=["auto", "mjx", "mujoco"])
    r.add_argument("--no-strut-contact", dest="strut_contact", action="store_false", help=CONTACT_HELP)
    r.add_argument("--model-seeds", type=int, default=1,
                   help="train each evaluated model with this many seeds and report the IK errors over them")
    r.add_argument("--eval-backend", default="same", choices=["same", "mjx", "mujoco"], help="the simulator the "
                   "evaluation settles on (e.g. mujoco: a GPU run evaluated on a CPU; its own reference set)")
    r.set_defaults(robot="sim", func=_reproduce)
    em = sub.add_parser("emulate", help="serve the simulated tower behind the hardware's DDS topics (until SIGINT)")
    em.add_argument("--hw-config", default=None)
    em.add_argument("--domain", type=int, default=None)
    em.add_argument("--log", default=None, help="JSONL event log (vents, watchdog, bad commands)")
    em.add_argument("--seed", type=int, default=0)
    em.set_defaults(func=_emulate)
    cli_ik.add_parsers(sub)
    sn = sub.add_parser("snapshot", help="pack a run folder into checked parts for another machine, or unpack one")
    snapshot.add_args(sn)
    sn.set_defaults(func=snapshot.run, prog="tensegrax snapshot")
    a = ap.parse_args(argv)
    a.command = "tensegrax " + " ".join(shlex.quote(x) for x in (sys.argv[1:] if argv is None else argv))
    jaxcache.enable()  # a rerun reads its compiled programs back (tensegrax/jaxcache.py)
    try:
        with log_above_bars():
            return a.func(a)
    except SystemExit as e:  # every refusal names its command
        if isinstance(e.code, str) and not e.code.startswith("tensegrax"):
            raise SystemExit(f"tensegrax {a.cmd}: {e.code}") from None
        raise
    except OSError as e:  # the machine's refusal (no such folder, disk full, permission): one line, no traceback
        where = f"{e.strerror}: {e.filename}" if e.strerror and e.filename else str(e)
        raise SystemExit(f"tensegrax {a.cmd}: {where}{_where(a)}") from None
    except KeyboardInterrupt:  # one line, not a traceback: what was kept and how to go on
        print(f"\ntensegrax {a.cmd}: interrupted{_where(a)}; rerun the same command to resume", file=sys.stderr)
        return 130


def _where(a) -> str:
    """' after round N' for a run folder with finished rounds (active-learn, reproduce), else ''."""
    out = getattr(a, "out", None)
    for log in ((pathlib.Path(out) / "rounds.jsonl", pathlib.Path(out) / "active" / "rounds.jsonl") if out else ()):
        try:
            from .data import read_jsonl

            rows = read_jsonl(log)
        except (OSError, ValueError):
            continue
        if rows:
            return f" after round {rows[-1].get('round')}"
    return ""


if __name__ == "__main__":
    sys.exit(main())
