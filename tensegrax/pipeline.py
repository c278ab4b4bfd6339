"""End-to-end runs: initial data, initial training, active-learning rounds; checkpoints, resume, logs.

``run_active_learning(out, preset, robot)`` writes into ``out``:

* ``run.json``: the run's configuration (preset, seed, robot), written before anything is measured; a
  rerun with another configuration is refused, even while D_0 is still being collected;
* ``initial.npz``: D_0 (u, y, settled), collected through ``robot.measure`` in chunks, each chunk
  saved as it arrives (``initial.partial.npz``) so an interrupted collection resumes;
* ``model0/`` (orbax, with ``model0.metrics.npz``): model 0, trained from scratch on D_0's settled points with
  :func:`train.scratch_key`, kept under :func:`store.model_key`'s digest: it is the evaluation's random-data
  model, which ``reproduce`` then reads instead of training it again;
* ``ckpt/<t>``: orbax checkpoint of the whole active-learning state after round t (t = 0: after the
  initial training), plus the run's configuration: a round every ``checkpoint_s`` (30 s) and the last
  round of a call; a rerun with the same arguments resumes from the newest complete one, redoes the
  rounds after it and reproduces the uninterrupted run (same keys, same data);
* ``rounds.jsonl``: one line a round (acceptance, F statistics, training loss terms, coverage, timing),
  written as the round ends; a resume keeps the lines of the checkpointed rounds;
* ``replaced.npz``: the rows of D_t each round replaced (u, y, round), written with each checkpoint:
  Algorithm 1 bounds the online training set, not what the robot measured, so D_0 and every adopted point
  stay on disk (D_T and ``replaced.npz`` together);
* ``final.npz``: the final dataset D_T (u, y).

:func:`tensegrax.reproduction.reproduce` adds ``eval/``: the reference reachable set (``reference.npz``) and the
models trained from scratch (``<name>_model/``, orbax, with their per-epoch metrics), each stored with
a digest of what it was computed from (data, configuration, seed, robot), so a rerun after an
interruption, or after more rounds (the random model and the reference set do not change), reuses
them and recomputes only what changed.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import jax
import numpy as np

from . import acquisition as acq
from . import active, checkpoint, evaluate, store, train
from .background import Background, host_idle
from .checks import check_number, is_int
from .data import RunFolderError, collect, read_jsonl, read_run_json, save_json_atomic, save_npz_atomic, save_text_atomic
from .jaxcache import CompileClock
from .presets import PRESETS, Preset, get_preset
from .protocols import TraceableRobot

__all__ = ["PRESETS", "Preset", "get_preset", "collect", "config_diff", "round_log", "run_active_learning"]


# ------------------------------------------------------------------------------ state <-> checkpoint
def _to_tree(s: active.ALState) -> dict:
    return {"params": s.params, "opt_state": s.opt_state,
            "data": {"u": s.data.u, "y": s.data.y, "mask": s.data.mask},
            "key": s.key, "t": s.t, "adopted": s.adopted}


def _from_tree(t: dict) -> active.ALState:
    d = t["data"]
    return active.ALState(params=t["params"], opt_state=t["opt_state"],
                          data=train.Dataset(u=d["u"], y=d["y"], mask=d["mask"]), key=t["key"],
                          t=t["t"], adopted=t["adopted"])


def tip_stats(y: np.ndarray) -> dict:
    """Coverage statistics of tips y [N, 3] m: occupied voxels and the 90th percentile of the radius."""
    return {"voxels": evaluate.occupied_voxels(y), "radius_p90": float(np.percentile(evaluate.radial(y), 90))}


def round_log(state: active.ALState, metrics: dict, timing: dict, initial: dict) -> dict:
    """One line of ``rounds.jsonl``: metrics (scalars), coverage of D_t vs D_0 (``initial``: :func:`tip_stats`
    of D_0's tips, computed once a run), timing."""
    y = np.asarray(state.data.y)[np.asarray(state.data.mask)]
    m = {k: (np.asarray(v).round(5).tolist()) for k, v in jax.device_get(metrics).items()}
    now = tip_stats(y)
    return {"round": int(state.t), "adopted": int(state.adopted), **m,
            "voxels": now["voxels"], "voxels_initial": initial["voxels"],
            "radius_p90": now["radius_p90"], "radius_p90_initial": initial["radius_p90"],
            **{k: round(v, 4) for k, v in timing.items()}}


class _Replaced:
    """``replaced.npz``: the rows each round took out of D_t (u, y, round), kept through round ``step``.
    Rows are added each round and written with each checkpoint (:meth:`save`, before the checkpoint: a
    resume keeps the rows of the rounds it does not redo)."""

    def __init__(self, path: pathlib.Path, step: int | None, n_u: int, n_y: int):
        self.path = path
        self.u, self.y, self.round = [np.zeros((0, n_u), np.float32)], [np.zeros((0, n_y), np.float32)], []
        if step is not None and path.exists():  # a resume: the rows of the checkpointed rounds
            with np.load(path) as d:
                keep = d["round"] <= step
                self.u, self.y, self.round = [d["u"][keep]], [d["y"][keep]], [d["round"][keep]]
        self.save()

    def add(self, t: int, rep: dict) -> None:
        k = np.asarray(rep["mask"], bool)
        self.u.append(np.asarray(rep["u"])[k])
        self.y.append(np.asarray(rep["y"])[k])
        self.round.append(np.full(int(k.sum()), t, np.int32))

    def save(self):
        save_npz_atomic(self.path, u=np.concatenate(self.u), y=np.concatenate(self.y),
                        round=np.concatenate([np.zeros(0, np.int32), *self.round]))


# ------------------------------------------------------------------------------ the driver
#: seconds between round checkpoints (:func:`run_active_learning`): a paper-preset checkpoint costs ~0.2-0.3 s
#: on the 2-core box, a GPU round ~0.5 s
CHECKPOINT_S = 30.0

def _log_lines_through(log_path: pathlib.Path, step: int) -> list[str]:
    """The lines of ``rounds.jsonl`` for rounds 1..``step`` (the checkpoint's), for a resume to keep.

    A round's line is written before its checkpoint, so lines past ``step`` belong to rounds that the
    resume redoes, and a line cut short by a kill is left out (:func:`data.read_jsonl`)."""
    rows = read_jsonl(log_path)
    for i, r in enumerate(rows):
        if not isinstance(r, dict) or not is_int(r.get("round"), 1):
            raise ValueError(f"{log_path}: line {i + 1} of {len(rows)} has no integer \"round\" >= 1; "
                             "it is not a line of this run's round log")
    return [json.dumps(r) for r in rows if r["round"] <= step]


def config_diff(old: dict, new: dict, prefix: str = "") -> str:
    """The fields in which two run configurations differ, in one line: ``preset.max_rounds: 6 -> 3, seed: 0 -> 1``."""
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            d = config_diff(a, b, f"{prefix}{k}.")
            out += [d] if d else []
        elif a != b:
            out.append(f"{prefix}{k}: {json.dumps(a)} in the folder, {json.dumps(b)} now")
    return ", ".join(out)


def _check_config(out: pathlib.Path, meta: dict, ck: pathlib.Path, step: int | None) -> None:
    """Refuse a folder that holds a run of another configuration; write run.json for a new one.

    Checked before anything is measured: run.json (written at a run's start, so a D_0 cut short is never
    finished by another robot), else the newest checkpoint's configuration (older runs)."""
    run_json = out / "run.json"
    old = (read_run_json(run_json) if run_json.exists()
           else checkpoint.restore_newest(ck, lambda s: checkpoint.restore_meta(ck, s)[1])[1] if step is not None else None)
    now = json.loads(json.dumps(meta))
    if old is not None and "preset" in old:  # runs recorded the evaluation's fields too: not part of the run
        old = {**old, "preset": {k: v for k, v in old["preset"].items() if k not in Preset.EVALUATION_FIELDS}}
    if old is not None and old != now:
        raise RunFolderError(f"{out} holds a run with another configuration ({config_diff(old, now)});"
                         " rerun with its settings to resume, or use a fresh --out")
    if not run_json.exists():
        save_json_atomic(run_json, meta, indent=1)


class _Phases:
    """Phase times of one call, appended to ``phases.jsonl`` as each ends (a killed call still says where
    its time went)."""

    def __init__(self, out: pathlib.Path):
        self.path, self.s = out / "phases.jsonl", {}
        self.call, self.t_start = time.strftime("%Y-%m-%dT%H:%M:%S"), time.time()
        self.clock = CompileClock()

    def mark(self, name: str, t_from: float, s: float | None = None) -> None:
        """Phase ``name`` took from ``t_from`` until now, or ``s`` seconds where given; ``compile_s``: what the
        main thread spent compiling since the last mark (:class:`~tensegrax.jaxcache.CompileClock`)."""
        self.s[name] = time.time() - t_from if s is None else s
        with self.path.open("a") as f:
            f.write(json.dumps({"call": self.call, "phase": name, "s": round(self.s[name], 2),
                                "since_start_s": round(time.time() - self.t_start, 2),
                                "compile_s": self.clock.lap()}) + "\n")


#: the folder of model 0 in a run folder (``store.save_model``'s layout)
MODEL0 = "model0"


def _model_zero(P: Preset, d0: dict, ok0, bounds, seed: int, ck, meta: dict, step, log_path, phases: _Phases,
                progress: bool, first_chunk=None) -> active.ALState:
    """The state after round 0 (model 0 trained on D_0 and checkpointed), or after round ``step`` read back;
    ``first_chunk()`` called once model 0's first chunk of epochs has trained. Model 0 trains on D_0's settled
    points padded to ``P.n_initial`` rows, so its programs are known before D_0 is (:func:`_ahead_of_model_zero`)."""
    from tqdm import tqdm

    cfg, tc = P.vae, P.train
    data0 = train.make_dataset(d0["u"], d0["y"], mask=ok0, n_u=cfg.n_u, n_y=cfg.n_y)
    kal = jax.random.split(jax.random.PRNGKey(seed), 3)[2]
    if step is not None:  # the newest readable round (a damaged newest one is set aside with a warning)
        params = checkpoint.params_template(cfg)
        target = _to_tree(active.init_state(params, train.init_opt_state(tc, params), data0, kal))
        step, tree = checkpoint.restore_newest(ck, lambda s: checkpoint.restore_tree(ck, target, s))
        state = _from_tree(tree)
        save_text_atomic(log_path, "".join(ln + "\n" for ln in _log_lines_through(log_path, step)))
        if progress:
            print(f"resuming {ck.parent} after round {step}")
        return state
    t_phase = time.time()
    with tqdm(total=P.initial_epochs, unit="epoch", desc="train model 0", disable=not progress) as bar:
        def tick(done, m):
            if bar.n == 0 and first_chunk is not None:
                first_chunk()
            bar.update(done - bar.n)
            bar.set_postfix(loss=f"{float(m['loss'][-1]):.3f}")

        u0, y0 = d0["u"][ok0], d0["y"][ok0]  # trained as the evaluation trains its models: model 0 is the random one
        params, opt_state, m = train.fit_new(cfg, tc, bounds, u0, y0, train.scratch_key(seed), P.initial_epochs,
                                             on_chunk=tick, capacity=P.n_initial)
    jax.block_until_ready(params)
    phases.mark("initial_train_s", t_phase)
    store.save_model(ck.parent / MODEL0, store.model_key(cfg, tc, bounds, u0, y0, P.initial_epochs, seed), params, m)
    state = active.init_state(params, opt_state, data0, kal)
    checkpoint.save_tree(ck, 0, _to_tree(state), meta)
    save_text_atomic(log_path, "")
    return state


def _ahead_of_model_zero(P: Preset, pre: active.RoundPrograms) -> None:
    """Model 0's training programs (D_0's settled points padded to ``P.n_initial`` rows), then the start of round
    1's settle compile (``pre.settle``, in its own thread): what a fresh run compiles in a thread while D_0 is
    measured, model 0's first, since model 0 waits for it."""
    train.precompile_fit(P.vae, P.train, P.n_initial, P.initial_epochs)
    if pre.settle is not None:
        pre.settle.start()


def _calibrated(out: pathlib.Path, P: Preset, state: active.ALState, phases: _Phases) -> acq.AcqConfig:
    """eq. 9's weights relative to model 0's mean sigmas on D_0 (acq.calibrate), fixed for the run:
    computed once at round 0 and read back on resume."""
    path = out / "acq_scales.json"
    if path.exists():
        return dataclasses.replace(P.acq, **json.loads(path.read_text()))
    t_cal = time.time()  # round 0 (or an interrupted round 0): state holds model 0 and D_0
    ac = acq.calibrate(P.vae, state.params, state.data.u, state.data.mask, P.acq)
    save_json_atomic(path, {k: getattr(ac, k) for k in ("scale_y", "scale_z", "scale_u")})
    phases.mark("calibrate_s", t_cal)
    return ac


def _host_rounds(robot, traced: bool | None) -> bool:
    """Whether the rounds run as :class:`~tensegrax.active.HostRound` rather than one compiled ``al_step``."""
    return traced is False or not isinstance(robot, TraceableRobot)


def _round_runner(robot, P: Preset, ac, state, traced: bool | None):
    """(run_round(state) -> (state, metrics, timing), mode, state placed for it): one compiled ``al_step`` with
    a traceable robot's settle inside, else :class:`~tensegrax.active.HostRound`."""
    if _host_rounds(robot, traced):
        host = active.HostRound(P.vae, P.train, ac, P.al)
        return (lambda s: host(s, robot)), "host", state
    step_fn = jax.jit(active.make_al_step(P.vae, P.train, ac, P.al, robot.measure_fn()))
    state = robot.replicate(state)  # inputs sharded like the round's outputs: one compile for all rounds

    def run_round(s):
        t0 = time.perf_counter()
        s, m = step_fn(s)
        jax.block_until_ready(s)
        return s, m, {"round_s": time.perf_counter() - t0}

    return run_round, "traced", state


class _Saver:
    """Round checkpoints: ``replaced.npz`` first (a checkpoint's rounds always have their rows), then the state."""

    def __init__(self, ck, meta: dict, replaced: _Replaced, state: active.ALState):
        self.ck, self.meta, self.replaced = ck, meta, replaced
        self.saved, self.t = int(state.t), time.perf_counter()

    def __call__(self, state: active.ALState) -> None:
        if int(state.t) > self.saved:
            self.replaced.save()
            checkpoint.save_tree(self.ck, int(state.t), _to_tree(state), self.meta)
            self.saved, self.t = int(state.t), time.perf_counter()


def _rounds(P: Preset, state, run_round, replaced: _Replaced, y0, save: _Saver, log_path, time_budget_s,
            checkpoint_s: float, progress: bool, phases: _Phases, beside_rounds=None):
    """Rounds until a limit (:func:`run_active_learning`): each logged as it ends, checkpointed every
    ``checkpoint_s`` and at the end; ``beside_rounds()`` called after the first. Returns (state, the stop
    reason, this call's round times [s])."""
    from tqdm import tqdm

    initial = tip_stats(y0)  # before the rounds' clock starts: the time budget is the rounds'
    t_rounds, took = time.perf_counter(), []

    def stop_reason(s):
        if int(s.t) >= P.max_rounds:
            return "rounds"
        if int(s.adopted) >= P.adopt_total:
            return "adopted"
        slowest = max(took[1:] or took or [0.0])
        if time_budget_s is not None and time.perf_counter() - t_rounds + slowest > time_budget_s:
            return "time"
        return None

    with tqdm(total=P.max_rounds, initial=int(state.t), unit="round", desc="active learning",
              disable=not progress) as bar, log_path.open("a") as lf:
        try:
            while (stopped := stop_reason(state)) is None:
                t_r = time.perf_counter()
                new, m, timing = run_round(state)
                took.append(time.perf_counter() - t_r)
                m = dict(m)
                rep = jax.device_get(m.pop("replaced"))
                if len(took) == 1:  # this call's first round compiles its programs
                    phases.mark("first_round_s", time.time() - took[0])
                    if beside_rounds is not None:
                        beside_rounds()
                row = round_log(new, m, timing, initial)
                row["wall_s"] = round(time.perf_counter() - t_rounds, 3)  # since this call's rounds began
                lf.write(json.dumps(row) + "\n")  # log first: a kill before the checkpoint redoes this round
                lf.flush()
                replaced.add(int(new.t), rep)
                state = new  # logged and its rows kept: the state a checkpoint may save
                if time.perf_counter() - save.t >= checkpoint_s:
                    save(state)
                bar.update(1)
                bar.set_postfix(added=row["added"], voxels=row["voxels"], loss=f"{row['train_loss']:.3f}")
        finally:  # the rounds ended, or an exception (Ctrl-C, a robot's error) stopped them: keep what is done
            save(state)
    return state, stopped, took


def run_active_learning(out, preset: Preset, robot, seed: int = 0, robot_name: str = "sim",
                        traced: bool | None = None, progress: bool = True,
                        time_budget_s: float | None = None, checkpoint_s: float = CHECKPOINT_S,
                        precompile: bool | None = None, beside_rounds=None) -> dict:
    """Run (or resume) active learning into ``out``; returns a summary dict.

    time_budget_s: wall-clock budget of this call's rounds [s]; no round is started that would end
    after it (predicted from the slowest round so far, leaving out this call's first round, which
    compiles, once there are others). The summary's ``stopped`` says which limit
    ended the rounds: "rounds", "adopted" or "time". A later call resumes where this one stopped.
    checkpoint_s: a round is checkpointed once this many seconds have passed since the last checkpoint, and
    the last round a call completes always is (its rounds ended, or an exception such as Ctrl-C stopped
    it); 0: every round. A kill (SIGKILL, a lost machine) loses at most the rounds since the last
    checkpoint, which the resume redoes exactly. Every round's line is in ``rounds.jsonl`` as it ends.
    precompile: a fresh run with host rounds compiles round 1's programs that do not depend on model 0 while
    D_0 is collected and model 0 trains (:func:`~tensegrax.active.precompile_round`); False leaves them to
    round 1, as a resumed run does; None (default): on an accelerator only (:func:`background.host_idle`).
    beside_rounds: called once, after this call's first round, where work may start beside the later rounds
    (the reproduction's compiles of what follows them); not called when the call runs no round.
    ``rounds`` counts all rounds so far, ``rounds_run`` this call's; ``mode`` ("traced" or "host") is how
    this call's rounds ran, None if it ran none (a resume after the last round).

    robot: a :class:`~tensegrax.protocols.Robot` (``bounds``, ``measure``); if it is a
    :class:`~tensegrax.protocols.TraceableRobot` (the MJX simulator) and ``traced`` is not False, rounds run as one compiled ``al_step`` with
    the settle inside, else as :class:`~tensegrax.active.HostRound`.
    """
    if time_budget_s is not None and not time_budget_s >= 0:  # before any measurement or training
        raise ValueError(f"time_budget_s must be >= 0 seconds, got {time_budget_s}")
    check_number("checkpoint_s", checkpoint_s, least=0)
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    P = preset
    meta = {"preset": P.run_config(), "seed": int(seed), "robot": robot_name}
    ck = out / "ckpt"
    step = checkpoint.latest_step(ck)
    _check_config(out, meta, ck, step)

    lo, hi = (np.asarray(b, float) for b in robot.bounds)
    u0 = np.random.default_rng(seed).uniform(lo, hi, size=(P.n_initial, lo.shape[0]))
    phases = _Phases(out)
    # Round 1's model-independent programs compile while D_0 is collected and model 0 trains (a fresh run's):
    # the settle once D_0's first chunk is in, the training once model 0's is, so that neither traces while
    # this thread traces (two threads tracing share one interpreter lock: on an H200, D_0's settle and the
    # round's traced side by side in 13.5 and 17.2 s; on an H100 D_0's took 8.4 s alone).
    ahead = (host_idle() if precompile is None else precompile) and _host_rounds(robot, traced)
    fresh = step is None and P.max_rounds > 0 and time_budget_s != 0
    pre = (active.precompile_round(robot, P.vae, P.train, P.acq, P.al, P.n_initial, start=False)
           if ahead and fresh else None)
    zero = None if pre is None else Background("precompile-model0", _ahead_of_model_zero, P, pre, start=False)
    d0 = collect(robot, u0, out / "initial.npz", chunk=P.chunk, progress=progress,
                 first=None if zero is None else zero.start)
    phases.mark("collect_s", phases.t_start)
    if zero is not None:
        t_wait = time.time()
        zero.join()
        phases.mark("precompile_model0_s", t_wait, zero.seconds)
        phases.mark("precompile_model0_wait_s", t_wait)
    ok0 = d0["settled"] & np.all(np.isfinite(d0["y"]), axis=1)
    if ok0.sum() < 2:
        raise RuntimeError(f"only {int(ok0.sum())} of {len(ok0)} initial points settled; cannot train")
    y0 = d0["y"][ok0]
    log_path = out / "rounds.jsonl"
    state = _model_zero(P, d0, ok0, (lo, hi), seed, ck, meta, step, log_path, phases, progress,
                        first_chunk=None if pre is None else pre.training.start)
    ac = _calibrated(out, P, state, phases)
    if pre is not None:
        t_wait = time.time()
        pre.join()
        phases.mark("precompile_s", t_wait, pre.seconds)
        phases.mark("precompile_wait_s", t_wait)
    run_round, mode, state = _round_runner(robot, P, ac, state, traced)
    replaced = _Replaced(out / "replaced.npz", step, P.vae.n_u, P.vae.n_y)
    state, stopped, took = _rounds(P, state, run_round, replaced, y0, _Saver(ck, meta, replaced, state), log_path,
                                   time_budget_s, checkpoint_s, progress, phases, beside_rounds)
    u, y, mask = (np.asarray(a) for a in (state.data.u, state.data.y, state.data.mask))
    save_npz_atomic(out / "final.npz", u=u[mask], y=y[mask])
    return {"out": str(out), "rounds": int(state.t), "adopted": int(state.adopted),
            "seconds": round(time.time() - phases.t_start, 2), "initial_settled": int(ok0.sum()),
            "rounds_run": len(took), "mode": mode if took else None, "stopped": stopped,
            "acq_scales": [ac.scale_y, ac.scale_z, ac.scale_u],
            **{k: round(v, 2) for k, v in phases.s.items()}}


