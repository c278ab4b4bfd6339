"""End-to-end runs: initial data, initial training, active-learning rounds; checkpoints, resume, logs.

``run_active_learning(out, preset, robot)`` writes into ``out``:

* ``run.json``: the run's configuration (preset, seed, robot), written before anything is measured; a
  rerun with another configuration is refused, even while D_0 is still being collected;
* ``initial.npz``: D_0 (u, y, settled), collected through ``robot.measure`` in chunks, each chunk
  saved as it arrives (``initial.partial.npz``) so an interrupted collection resumes;
* ``ckpt/<t>``: orbax checkpoint of the whole active-learning state after round t (t = 0: after the
  initial training), plus the run's configuration; a rerun with the same arguments resumes from the
  newest complete round and reproduces the uninterrupted run (same keys, same data);
* ``rounds.jsonl``: one line a round (acceptance, F statistics, training loss terms, coverage, timing),
  written before the round's checkpoint; a resume keeps the lines of the checkpointed rounds;
* ``final.npz``: the final dataset D_T (u, y).

``reproduce(out, ...)`` adds ``eval/``: the reference reachable set (``reference.npz``) and the two
models trained from scratch (``<name>_model/``, orbax, with their per-epoch metrics), each stored with
a digest of what it was computed from (data, configuration, seed, robot), so a rerun after an
interruption, or after more rounds (the random model and the reference set do not change), reuses
them and recomputes only what changed.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import shutil
import time

import jax
import numpy as np

from . import acquisition as acq
from . import active, evaluate, train, vae
from . import ik as iklib
from .data import read_jsonl, save_json_atomic, save_npz_atomic, save_text_atomic


def _int_at_least(v, lo: int) -> bool:
    """v is an integer (not a bool) >= lo: the check of every count a preset or a caller gives."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= lo


@dataclasses.dataclass(frozen=True)
class Preset:
    """A complete experiment configuration.

    n_initial: |D_0| (random paper-range pressures); initial_epochs: training of model 0;
    max_rounds / adopt_total: stop after this many rounds or once this many points were adopted.
    """

    name: str
    n_initial: int
    initial_epochs: int
    max_rounds: int
    adopt_total: int
    vae: vae.VAEConfig
    train: train.TrainConfig
    acq: acq.AcqConfig
    al: active.ALConfig
    chunk: int = 64  # points per robot call while collecting D_0
    # evaluation (tensegrax reproduce)
    ref_random: int = 2000  # random samples in the reference reachable set
    ref_azimuths: int = 32  # coordinated bends: azimuths x amplitudes x 2 sharpnesses
    ref_amplitudes: int = 8
    ik_samples: int = 100  # z* samples per IK target (paper: 100)
    interference_samples: int = 512  # training rows re-settled per model for the strut-clearance row

    # the integer fields and their least values: |D_0| >= 2 (y's statistics need two rows), no rounds or
    # no adoption allowed (a run of model 0 alone)
    _LEAST = {"n_initial": 2, "initial_epochs": 1, "max_rounds": 0, "adopt_total": 0, "chunk": 1, "ref_random": 1,
              "ref_azimuths": 1, "ref_amplitudes": 1, "ik_samples": 1, "interference_samples": 1}

    def __post_init__(self):
        bad = [f"{k}={getattr(self, k)!r} (needs an integer >= {lo})" for k, lo in self._LEAST.items()
               if not _int_at_least(getattr(self, k), lo)]
        S = self.al.new_per_round
        if not bad and self.max_rounds > 0 and self.n_initial < S:  # a round replaces S of the |D_0| online points
            bad.append(f"n_initial={self.n_initial} is below the {S} points a round adds (new_per_round): the online "
                       f"training set holds |D_0| points and a round replaces S of them")
        if bad:  # before any measurement: a bad override is refused here, not rounds later
            raise ValueError(f"preset {self.name!r}: " + ", ".join(bad))

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


PRESETS = {
    # Minutes on a 2-core CPU with the C MuJoCo robot: the README's main job.
    "small": Preset(
        name="small", n_initial=600, initial_epochs=100, max_rounds=6, adopt_total=10 ** 9,
        vae=vae.VAEConfig(hidden=(256, 128, 64)),
        train=train.TrainConfig(epochs=100, batch_size=100),
        # Raw sigmas (relative=False) here: at this size they reach the outer shell and relative
        # weights do not (300 points, 3 rounds, CPU, seed 0: active shell coverage 0.014 raw vs 0.0
        # relative; random D0 0.0); at the paper's size it is the other way round (acquisition.py).
        acq=acq.AcqConfig(populations=16, samples=64, elites=8, iterations=6, a=0.5, relative=False),
        al=active.ALConfig(new_per_round=48, cem_budget=3, candidates=64, epochs_per_round=10),
        ref_random=400, ref_azimuths=16, ref_amplitudes=4, ik_samples=16, interference_samples=128),
    # The paper (section IV): 40,000 initial points, 500 epochs at batch 100, ~170 new points a round
    # until 30,000 were adopted (~176 rounds). Training per round is a short warm-started fine-tune
    # (the paper trained for the ~5 min the robot needed for 170 points).
    "paper": Preset(
        name="paper", n_initial=40000, initial_epochs=500, max_rounds=400, adopt_total=30000,
        vae=vae.VAEConfig(),
        train=train.TrainConfig(epochs=500, batch_size=100),
        acq=acq.AcqConfig(populations=64, samples=256, elites=16, iterations=10, a=0.5),
        al=active.ALConfig(new_per_round=176, cem_budget=8, candidates=512, epochs_per_round=5),
        chunk=8192, ref_random=20000, ref_azimuths=64, ref_amplitudes=16, ik_samples=100),
}


def get_preset(name: str, **overrides) -> Preset:
    """A preset by name, with top-level fields replaced (e.g. ``max_rounds=3``)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return dataclasses.replace(PRESETS[name], **overrides)


# ------------------------------------------------------------------------------ initial data
def collect(robot, u: np.ndarray, path, chunk: int = 64, progress: bool = True, desc: str = "collect D0") -> dict:
    """Measure u [N, n] through ``robot`` in chunks; resumable. Returns {u, y [N, m], settled [N]}.

    Every chunk is appended to ``<path>.partial.npz`` as it arrives; a rerun with the same u picks up
    where it stopped; the finished set goes to ``path`` atomically.
    """
    from tqdm import tqdm

    path = pathlib.Path(path)
    if path.exists():
        d = dict(np.load(path))
        if not np.array_equal(d["u"], u):
            raise ValueError(f"{path} holds other inputs than this run's; use a fresh output folder")
        return d
    partial = path.with_suffix(".partial.npz")
    ys, ok, done = [], [], 0
    if partial.exists():
        d = dict(np.load(partial))
        if np.array_equal(d["u"], u[: len(d["u"])]):
            ys, ok, done = [d["y"]], [d["settled"]], len(d["u"])
    with tqdm(total=len(u), initial=done, unit="pt", desc=desc, disable=not progress) as bar:
        while done < len(u):
            sl = slice(done, min(done + chunk, len(u)))
            m = robot.measure(u[sl])
            ys.append(np.asarray(m.y, float))
            ok.append(np.asarray(m.settled, bool))
            done = sl.stop
            save_npz_atomic(partial, u=u[:done], y=np.concatenate(ys), settled=np.concatenate(ok))
            bar.update(sl.stop - sl.start)
    d = {"u": u, "y": np.concatenate(ys), "settled": np.concatenate(ok)}
    save_npz_atomic(path, **d)
    partial.unlink()
    return d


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


def round_log(state: active.ALState, metrics: dict, timing: dict, y0: np.ndarray) -> dict:
    """One line of ``rounds.jsonl``: metrics (scalars), coverage of D_t vs D_0, timing."""
    y = np.asarray(state.data.y)[np.asarray(state.data.mask)]
    m = {k: (np.asarray(v).round(5).tolist()) for k, v in jax.device_get(metrics).items()}
    r, r0 = evaluate.radial(y), evaluate.radial(y0)
    return {"round": int(state.t), "adopted": int(state.adopted), **m,
            "voxels": evaluate.occupied_voxels(y), "voxels_initial": evaluate.occupied_voxels(y0),
            "radius_p90": float(np.percentile(r, 90)), "radius_p90_initial": float(np.percentile(r0, 90)),
            **{k: round(v, 4) for k, v in timing.items()}}


# ------------------------------------------------------------------------------ the driver
def _log_lines_through(log_path: pathlib.Path, step: int) -> list[str]:
    """The lines of ``rounds.jsonl`` for rounds 1..``step`` (the checkpoint's), for a resume to keep.

    A round's line is written before its checkpoint, so lines past ``step`` belong to rounds that the
    resume redoes, and a line cut short by a kill is left out (:func:`data.read_jsonl`)."""
    rows = read_jsonl(log_path)
    for i, r in enumerate(rows):
        if not isinstance(r, dict) or not _int_at_least(r.get("round"), 1):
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


def run_active_learning(out, preset: Preset, robot, seed: int = 0, robot_name: str = "sim",
                        traced: bool | None = None, progress: bool = True,
                        time_budget_s: float | None = None) -> dict:
    """Run (or resume) active learning into ``out``; returns a summary dict.

    time_budget_s: wall-clock budget of this call's rounds [s]; no round is started that would end
    after it (predicted from the slowest round so far, leaving out this call's first round, which
    compiles, once there are others). The summary's ``stopped`` says which limit
    ended the rounds: "rounds", "adopted" or "time". A later call resumes where this one stopped.
    ``rounds`` counts all rounds so far, ``rounds_run`` this call's; ``mode`` ("traced" or "host") is how
    this call's rounds ran, None if it ran none (a resume after the last round).

    robot: a :class:`~tensegrax.robot.Robot` (``bounds``, ``measure``); if it offers ``traceable``
    (the MJX simulator) and ``traced`` is not False, rounds run as one compiled ``al_step`` with
    the settle inside, else as :class:`~tensegrax.active.HostRound`.
    """
    from tqdm import tqdm

    if time_budget_s is not None and not time_budget_s >= 0:  # before any measurement or training
        raise ValueError(f"time_budget_s must be >= 0 seconds, got {time_budget_s}")
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    P = preset
    cfg, tc, ac, al = P.vae, P.train, P.acq, P.al
    meta = {"preset": P.to_json(), "seed": int(seed), "robot": robot_name}
    ck = out / "ckpt"
    step = train.latest_step(ck)
    # The configuration is checked before anything is measured: run.json (written at a run's start, so
    # a D_0 cut short is never finished by another robot), else the newest checkpoint's (older runs).
    run_json = out / "run.json"
    old = (json.loads(run_json.read_text()) if run_json.exists()
           else train.restore_meta(ck, step)[1] if step is not None else None)
    if old is not None and old != json.loads(json.dumps(meta)):
        raise ValueError(f"{out} holds a run with another configuration ({config_diff(old, json.loads(json.dumps(meta)))});"
                         " rerun with its settings to resume, or use a fresh --out")
    if not run_json.exists():
        save_json_atomic(run_json, meta, indent=1)

    rng = np.random.default_rng(seed)
    lo, hi = (np.asarray(b, float) for b in robot.bounds)
    u0 = rng.uniform(lo, hi, size=(P.n_initial, lo.shape[0]))
    t_start = time.time()
    phases = {}
    marks = out / "phases.jsonl"  # appended as each phase ends, so a killed call still says where its time went
    call = time.strftime("%Y-%m-%dT%H:%M:%S")

    def mark(name, t_from):
        phases[name] = time.time() - t_from
        with marks.open("a") as f:
            f.write(json.dumps({"call": call, "phase": name, "s": round(phases[name], 2),
                                "since_start_s": round(time.time() - t_start, 2)}) + "\n")

    d0 = collect(robot, u0, out / "initial.npz", chunk=P.chunk, progress=progress)
    mark("collect_s", t_start)
    ok0 = d0["settled"] & np.all(np.isfinite(d0["y"]), axis=1)
    if ok0.sum() < 2:
        raise RuntimeError(f"only {int(ok0.sum())} of {len(ok0)} initial points settled; cannot train")
    y0 = d0["y"][ok0]
    data0 = train.make_dataset(d0["u"], d0["y"], mask=ok0, n_u=cfg.n_u, n_y=cfg.n_y)

    key = jax.random.PRNGKey(seed)
    kinit, ktrain, kal = jax.random.split(key, 3)
    params = vae.init(cfg, kinit, (lo, hi), d0["y"], mask=ok0)
    opt_state = train.init_opt_state(tc, params)
    template = active.init_state(params, opt_state, data0, kal)
    log_path = out / "rounds.jsonl"
    t_phase = time.time()
    if step is None:
        with tqdm(total=P.initial_epochs, unit="epoch", desc="train model 0", disable=not progress) as bar:
            def tick(done, m):
                bar.update(done - bar.n)
                bar.set_postfix(loss=f"{float(m['loss'][-1]):.3f}")

            params, opt_state, _ = train.fit(cfg, tc, params, opt_state, data0, ktrain, P.initial_epochs,
                                             on_chunk=tick)
        jax.block_until_ready(params)
        mark("initial_train_s", t_phase)
        state = active.init_state(params, opt_state, data0, kal)
        train.save_tree(ck, 0, _to_tree(state), meta)
        save_text_atomic(log_path, "")
    else:
        state = _from_tree(train.restore_tree(ck, _to_tree(template), step))
        save_text_atomic(log_path, "".join(ln + "\n" for ln in _log_lines_through(log_path, step)))
        if progress:
            print(f"resuming {out} after round {step}")

    # eq. 9's weights relative to model 0's mean sigmas on D_0 (acq.calibrate), fixed for the run:
    # computed once at round 0 and read back on resume
    scales_path = out / "acq_scales.json"
    if scales_path.exists():
        ac = dataclasses.replace(ac, **json.loads(scales_path.read_text()))
    else:  # round 0 (or an interrupted round 0): state holds model 0 and D_0
        t_cal = time.time()
        ac = acq.calibrate(cfg, state.params, state.data.u, state.data.mask, ac)
        save_json_atomic(scales_path, {k: getattr(ac, k) for k in ("scale_y", "scale_z", "scale_u")})
        mark("calibrate_s", t_cal)

    fn = getattr(robot, "traceable", None) if traced is not False else None
    if fn is not None:
        step_fn = jax.jit(active.make_al_step(cfg, tc, ac, al, fn))
        place = getattr(getattr(robot, "settler", None), "replicate", None)
        if place is not None:  # inputs sharded like the round's outputs: one compile for all rounds
            state = place(state)

        def run_round(s):
            t0 = time.perf_counter()
            s, m = step_fn(s)
            jax.block_until_ready(s)
            return s, m, {"round_s": time.perf_counter() - t0}
    else:
        host = active.HostRound(cfg, tc, ac, al)
        run_round = lambda s: host(s, robot)

    t_rounds, took = time.perf_counter(), []  # this call's round times [s]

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
        while (stopped := stop_reason(state)) is None:
            t_r = time.perf_counter()
            state, m, timing = run_round(state)
            took.append(time.perf_counter() - t_r)
            if len(took) == 1:  # this call's first round compiles its programs
                mark("first_round_s", time.time() - took[0])
            row = round_log(state, m, timing, y0)
            lf.write(json.dumps(row) + "\n")  # log first: a kill before the save redoes this round
            lf.flush()
            train.save_tree(ck, int(state.t), _to_tree(state), meta)
            bar.update(1)
            bar.set_postfix(added=row["added"], voxels=row["voxels"], loss=f"{row['train_loss']:.3f}")
    u, y, mask = (np.asarray(a) for a in (state.data.u, state.data.y, state.data.mask))
    save_npz_atomic(out / "final.npz", u=u[mask], y=y[mask])
    return {"out": str(out), "rounds": int(state.t), "adopted": int(state.adopted),
            "seconds": round(time.time() - t_start, 2), "initial_settled": int(ok0.sum()),
            "rounds_run": len(took), "mode": ("traced" if fn is not None else "host") if took else None,
            "stopped": stopped,
            "acq_scales": [ac.scale_y, ac.scale_z, ac.scale_u],
            **{k: round(v, 2) for k, v in phases.items()}}


# ------------------------------------------------------------------------------ reproduce (section V)
PAPER = {"periphery_z_error_mm": (295.0, 41.0), "active_units": (7, 8)}


def digest(*arrays, **info) -> str:
    """A short hex digest of arrays (dtype, shape and bytes) and JSON-able ``info``: a cache key."""
    h = hashlib.sha256(json.dumps(info, sort_keys=True, default=str).encode())
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:20]


def load_reference(path, key: str) -> evaluate.ReferenceSet | None:
    """The reference set stored at ``path`` if it was built under ``key``, else None."""
    path = pathlib.Path(path)
    if not path.exists():
        return None
    with np.load(path) as d:
        return evaluate.ReferenceSet(y=d["y"], u=d["u"], kind=d["kind"]) if str(d["key"]) == key else None


def save_reference(path, key: str, ref: evaluate.ReferenceSet) -> None:
    save_npz_atomic(path, y=ref.y, u=ref.u, kind=ref.kind, key=np.array(key))


def build_reference(robot, preset: Preset, az, seed: int, folder, key: str, progress: bool = True):
    """The reference reachable set (:func:`evaluate.reference_set`'s inputs, seeded ``seed + 7``), measured
    through ``robot`` in resumable chunks of ``preset.chunk`` like D_0, then saved to
    ``folder/reference.npz`` under ``key``. A kill keeps the chunks done (the paper preset's 22,048
    settles take ~30 min on 2 CPU cores); they are stored under ``key``, so a rerun resumes only what
    the same robot and asset settled. az: the cylinders' azimuths [40] rad."""
    folder = pathlib.Path(folder)
    bounds = tuple(np.asarray(b, float) for b in robot.bounds)
    u, kind = evaluate.reference_inputs(bounds, az, np.random.default_rng(seed + 7), preset.ref_random,
                                        preset.ref_azimuths, preset.ref_amplitudes)
    settles = folder / f"reference_settles_{key}.npz"
    for old in folder.glob("reference_settles_*"):  # another key's chunks: never resumed
        if not old.name.startswith(settles.stem):
            old.unlink()
    d = collect(robot, u, settles, chunk=preset.chunk, progress=progress, desc="reference set")
    ok = d["settled"]
    ref = evaluate.ReferenceSet(y=d["y"][ok], u=u[ok], kind=kind[ok])
    save_reference(folder / "reference.npz", key, ref)
    settles.unlink()
    return ref


def load_model(directory, key: str, cfg: vae.VAEConfig) -> tuple[dict, dict] | None:
    """(params, per-epoch metrics) stored in ``directory`` if trained under ``key``, else None."""
    directory = pathlib.Path(directory)
    mpath = directory.parent / (directory.name + ".metrics.npz")
    step = train.latest_step(directory)
    if step is None or not mpath.exists() or train.restore_meta(directory, step)[1].get("key") != key:
        return None
    with np.load(mpath) as d:
        if str(d["key"]) != key:
            return None
        metrics = {k: d[k] for k in d.files if k != "key"}
    return train.restore_tree(directory, {"params": train.params_template(cfg)}, step)["params"], metrics


def save_model(directory, key: str, params, metrics: dict) -> None:
    """Metrics first (``<directory>.metrics.npz``), then the orbax checkpoint, the mark of a complete save."""
    directory = pathlib.Path(directory)
    metrics = {k: np.asarray(v) for k, v in metrics.items()}
    if directory.exists():  # a model of another key: orbax would not overwrite its step
        shutil.rmtree(directory)
    save_npz_atomic(directory.parent / (directory.name + ".metrics.npz"), key=np.array(key), **metrics)
    train.save_tree(directory, len(metrics["loss"]), {"params": params}, {"key": key}, keep=1)


def _fmt(v, nd=1):
    return "-" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


def _seed_cell(v) -> str:
    """One cell of the seed-spread table: the mean over seeds with the lowest and highest, over the
    seeds whose value is finite (NaN where a model's IK settled nothing), saying how many were not."""
    as_int = all(isinstance(x, (int, np.integer)) for x in v)  # active-unit counts print as counts
    v = np.asarray(v, dtype=float)
    ok = v[np.isfinite(v)]
    if ok.size == 0:
        return f"- (no seed of {v.size} gave a value)"
    lo, hi = (_fmt(int(x) if as_int else float(x)) for x in (ok.min(), ok.max()))
    miss = f"; {v.size - ok.size} of {v.size} seeds gave none" if ok.size < v.size else ""
    if as_int and lo == hi:  # a count every seed agrees on (counts are never NaN): not "3.0 (3 to 3)"
        return f"{lo} (every seed)"
    return f"{ok.mean():.1f} ({lo} to {hi}{miss})"


def _ik_errors(ik: dict, periph: np.ndarray) -> dict:
    """The report's IK numbers [mm] from :func:`evaluate.feedforward_ik`'s result; periph: [K] bool."""
    e = ik["error_xyz_mm"]
    return {"periphery_z_error_mm": float(np.nanmean(np.abs(e[periph, 2]))),
            "periphery_error_mm": float(np.nanmean(ik["error_mm"][periph])),
            "centre_error_mm": float(np.nanmean(ik["error_mm"][~periph])),
            "centre_z_error_mm": float(np.nanmean(np.abs(e[~periph, 2]))),
            "sample_error_mm": float(np.nanmean(ik["sample_error_mm"]))}


# the rows of the report's seed-spread table: results.json key, label
_SEED_ROWS = (("periphery_z_error_mm", "periphery z error of mean tip [mm]"),
              ("periphery_error_mm", "periphery error norm [mm]"), ("centre_error_mm", "centre error norm [mm]"),
              ("sample_error_mm", "mean per-sample error [mm]"), ("active_units", "active units (KL > 0.1 nats)"))


def reproduce(out, preset: Preset, robot, seed: int = 0, robot_name: str = "sim", progress: bool = True,
              time_budget_s: float | None = None, traced: bool | None = None, command: str | None = None,
              model_seeds: int = 1) -> dict:
    """Section V end to end: active learning, then the random-data model (D0) and the active model (DT)
    trained from scratch alike, both evaluated (coverage, feedforward IK, null space); figures,
    ``results.json`` and ``report.md`` in ``out``. ``robot`` must simulate (``robot.settler``);
    ``traced`` and ``time_budget_s`` go to :func:`run_active_learning`; ``command`` (the command line
    that ran it) goes into the report. ``model_seeds`` > 1 trains each model that many times (training
    seeds 0..N-1 on the same data) and reports the IK errors and active units over them: the figures
    and the main table are training seed 0's."""
    from . import assets, plots
    from . import geometry as geo

    if not _int_at_least(model_seeds, 1):
        raise ValueError(f"model_seeds must be an integer >= 1, got {model_seeds!r}")
    model_seeds = int(model_seeds)
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    from .benchmeta import run_meta

    meta = run_meta()  # at the start: the commit whose code this process runs, not HEAD at the end
    t0 = time.time()
    timing = {}

    def say(msg):  # progress line and a phase timer (results.json "timing")
        timing[msg] = round(time.time() - t0, 1)
        if progress:
            print(f"[{timing[msg]:6.1f} s] {msg}", flush=True)

    al_sum = run_active_learning(out / "active", preset, robot, seed=seed, robot_name=robot_name, progress=progress,
                                 time_budget_s=time_budget_s, traced=traced)
    d0 = dict(np.load(out / "active" / "initial.npz"))
    ok0 = d0["settled"] & np.all(np.isfinite(d0["y"]), axis=1)
    dT = dict(np.load(out / "active" / "final.npz"))
    sets = {"random": (d0["u"][ok0], d0["y"][ok0]), "active": (dT["u"], dT["y"])}
    cfg, tc = preset.vae, preset.train
    bounds = tuple(np.asarray(b, float) for b in robot.bounds)
    settler = robot.settler
    cached = {}

    def model(name, k=0):
        """The ``name`` model of training seed k, trained from scratch or read back from eval/."""
        u, y = sets[name]
        tag = name if k == 0 else f"{name}_seed{k}"  # seed 0 keeps the key and folder it always had
        key = digest(u, y, *bounds, vae=dataclasses.asdict(cfg), train=dataclasses.asdict(tc),
                     epochs=preset.initial_epochs, seed=seed, **({"model_seed": k} if k else {}))
        hit = load_model(out / "eval" / f"{tag}_model", key, cfg)
        cached[tag] = hit is not None
        if hit:
            say(f"the {tag} model: read back from eval/ (same data, configuration and seed)")
        else:
            say(f"training the {tag} model from scratch on {len(u)} points")
            rng = jax.random.PRNGKey(seed + 101)
            hit = train.fit_from_scratch(cfg, tc, bounds, u, y, rng if k == 0 else jax.random.fold_in(rng, k),
                                         preset.initial_epochs)
            save_model(out / "eval" / f"{tag}_model", key, *hit)
        return hit

    models = {name: model(name) for name in sets}  # same seed, same epochs: only the data differ

    mid = settler.settle(0.5 * (bounds[0] + bounds[1])[None])
    az = evaluate.cylinder_azimuths(np.asarray(mid.nodes[0]), geo.build_topology().cylinders)
    xml = getattr(settler, "xml", None) or assets.model_xml()
    ref_key = digest(*bounds, np.frombuffer(xml.encode(), np.uint8), robot=robot_name, seed=seed,
                     sizes=[preset.ref_random, preset.ref_azimuths, preset.ref_amplitudes])
    ref = load_reference(out / "eval" / "reference.npz", ref_key)
    cached["reference"] = ref is not None
    if ref is not None:
        say("reference reachable set: read back from eval/")
    else:
        say("reference reachable set")
        ref = build_reference(robot, preset, az, seed, out / "eval", ref_key, progress)
    targets, _, periph = evaluate.ik_targets(ref)
    z_ref = np.asarray(mid.nodes[0])[:, 2]
    mid_nodes = np.nonzero((z_ref > 0.35 * z_ref.max()) & (z_ref < 0.65 * z_ref.max()))[0]
    res = {"preset": preset.name, "seed": seed, "robot": robot_name, "command": command, "active_learning": al_sum,
           "model_seeds": model_seeds, "strut_contact": bool(settler.contact),
           "reference": {"n": int(len(ref.y)), "shell": int(ref.shell.sum()), "voxel_m": evaluate.VOXEL},
           "targets": targets.tolist(), "periphery": periph.tolist(), "models": {}, "cached": cached}
    sweeps, iks = {}, {}
    implicit = iklib.ImplicitEquilibrium(settler)  # the refined-IK column and figure

    def ik_of(params, u):
        """Feedforward IK of a model trained on u: the same targets and z* draws for every model."""
        inv = evaluate.vae_inverse_fn(cfg, params, u, n_samples=preset.ik_samples)
        return evaluate.feedforward_ik(inv, targets, settler, bounds, jax.random.PRNGKey(seed + 11))

    for name, (params, m) in models.items():
        say(f"evaluating the {name} model")
        u, y = sets[name]
        ik = ik_of(params, u)
        kl = np.asarray(m["kl_units"])
        unit = int(np.argmax(kl[-1]))
        sw = evaluate.null_space_sweep(cfg, params, targets[0], settler, bounds, unit, mid_nodes=mid_nodes)
        sweeps[name] = sw
        e = ik["error_xyz_mm"]
        support = evaluate.target_support(y, targets)
        res["models"][name] = {
            "n_train": int(len(u)),
            "coverage": evaluate.coverage(y, ref.y), "coverage_shell": evaluate.coverage(y, ref.y, ref_mask=ref.shell),
            "radius_p90_m": float(np.percentile(evaluate.radial(y), 90)),
            **_ik_errors(ik, periph),
            "target_support": support.tolist(), "support_radius_m": evaluate.SUPPORT_RADIUS,
            "centre_support": float(support[~periph].mean()), "periphery_support": float(support[periph].mean()),
            "ik_settled_fraction": float(np.mean(ik["settled_fraction"])),
            "ik_interference_fraction": float(np.mean(ik["interference_fraction"])),
            "data_interference": evaluate.strut_interference(settler, u, np.random.default_rng(seed + 13),
                                                              preset.interference_samples),
            "error_xyz_mm": e.tolist(), "error_mm": ik["error_mm"].tolist(),
            "active_units": evaluate.active_units(kl[-1]), "kl_final": kl[-1].round(4).tolist(),
            "kl_per_epoch": kl.round(4).tolist(), "final_loss": float(m["loss"][-1]),
            "sweep": {"unit": unit, "values": sw["values"].tolist(), "tip_drift_mm": sw["tip_drift_mm"],
                      "posture_change_mm": sw["posture_change_mm"], "converged": sw["converged"].tolist(),
                      "target_error_mm": sw["target_error_mm"].round(2).tolist()},
        }
        say(f"refined IK of the {name} model")
        res["models"][name].update(iklib.report_metrics(implicit, targets, ik["u"], bounds, periph))
        res["models"][name]["_ik"] = ik
        iks[name] = ik
        if model_seeds > 1:  # the same data, IK targets and z* draws; only the training seed differs
            per = [{**_ik_errors(ik, periph), "active_units": res["models"][name]["active_units"]}]
            for k in range(1, model_seeds):
                params_k, m_k = model(name, k)
                say(f"IK of the {name} model, training seed {k}")
                per.append({**_ik_errors(ik_of(params_k, u), periph),
                            "active_units": evaluate.active_units(np.asarray(m_k["kl_units"])[-1])})
            res["models"][name]["over_seeds"] = {"n": model_seeds,
                                                 **{k: [p[k] for p in per] for k in per[0]}}

    say("figures")
    plots.tip_clouds(sets["random"][1], sets["active"][1], ref.y, out / "fig4_tip_clouds.png")
    plots.ik_errors(res["models"]["random"].pop("_ik"), res["models"]["active"].pop("_ik"), out / "fig5_ik_errors.png")
    plots.kl_curves(models["random"][1]["kl_units"], models["active"][1]["kl_units"], out / "fig7_kl.png",
                    threshold=evaluate.ACTIVE_KL)
    sw = sweeps["active"]
    pick = np.linspace(0, len(sw["values"]) - 1, 5).round().astype(int)
    eqq = settler.settle(sw["u"][pick], return_qpos=True)
    renderer = plots.postures(xml, eqq[1], np.asarray(eqq[0].nodes),
                              [f"z{sw['unit']} = {v:+.1f}" for v in sw["values"][pick]], out / "fig6_null_space.png")
    # the paper's Fig. 6 claim made exact: several refined postures at one periphery target
    i = int(np.flatnonzero(periph)[0])
    sp = iklib.spread_postures(implicit, targets[i], iks["active"]["u"][i], bounds)
    res["refined_postures"] = {"target": targets[i].tolist(), "n": int(len(sp["u"])), "spread_mm": sp["spread_mm"],
                               "error_mm": sp["error_mm"].round(4).tolist(), "u": sp["u"].round(5).tolist()}
    plots.posture_overlay(sp["nodes"], targets[i], sp["error_mm"], out / "fig6b_refined_postures.png", sp["spread_mm"])
    res["figures"] = {"fig4": "fig4_tip_clouds.png", "fig5": "fig5_ik_errors.png", "fig6": "fig6_null_space.png",
                      "fig7": "fig7_kl.png", "fig6_renderer": renderer, "fig6b": "fig6b_refined_postures.png"}
    rows = read_jsonl(out / "active" / "rounds.jsonl")
    if rows:  # none when the preset ran no rounds
        plots.rounds(rows, out / "fig_rounds.png")
        res["figures"]["rounds"] = "fig_rounds.png"
    say("done")
    res["timing"] = timing
    res["seconds"] = round(time.time() - t0, 1)
    res["meta"] = meta
    save_json_atomic(out / "results.json", res, indent=1)
    save_text_atomic(out / "report.md", _report(res))
    return res


_STOPPED = {"rounds": "the preset's round limit", "adopted": "the preset's adoption target reached",
            "time": "stopped by the --max-minutes budget"}


def _report(r: dict) -> str:
    a, b = r["models"]["random"], r["models"]["active"]
    rows = [
        ("training points", None, None, a["n_train"], b["n_train"]),
        ("periphery z error of mean tip [mm]", *PAPER["periphery_z_error_mm"], a["periphery_z_error_mm"], b["periphery_z_error_mm"]),
        ("periphery error norm [mm]", None, None, a["periphery_error_mm"], b["periphery_error_mm"]),
        ("centre error norm [mm]", None, None, a["centre_error_mm"], b["centre_error_mm"]),
        ("mean per-sample error [mm]", None, None, a["sample_error_mm"], b["sample_error_mm"]),
        *[(f"training tips within {a['support_radius_m'] * 100:.0f} cm of a {w} target (mean)", None, None,
           a[f"{w}_support"], b[f"{w}_support"]) for w in ("centre", "periphery")],
        ("active units (KL > 0.1 nats)", *PAPER["active_units"], a["active_units"], b["active_units"]),
        ("coverage of reference voxels", None, None, a["coverage"], b["coverage"]),
        ("coverage of outer-shell voxels", None, None, a["coverage_shell"], b["coverage_shell"]),
        ("tip radius, 90th percentile [m]", None, None, a["radius_p90_m"], b["radius_p90_m"]),
        (f"training tips with struts interpenetrating (of {a['data_interference']['sampled']} re-settled)", None, None,
         a["data_interference"]["fraction"], b["data_interference"]["fraction"]),
        ("IK postures with struts interpenetrating", None, None, a["ik_interference_fraction"], b["ik_interference_fraction"]),
        (f"refined IK, best of {a.get('refined_postures', 8)} postures: centre error [mm]", None, None,
         a.get("refined_centre_error_mm"), b.get("refined_centre_error_mm")),
        ("refined IK: periphery error [mm]", None, None, a.get("refined_periphery_error_mm"),
         b.get("refined_periphery_error_mm")),
        ("refined IK: postures within 1 mm", None, None, a.get("refined_within_1mm"), b.get("refined_within_1mm")),
        ("null-space sweep: tip drift [mm]", None, None, a["sweep"]["tip_drift_mm"], b["sweep"]["tip_drift_mm"]),
        ("null-space sweep: mid-body motion [mm]", None, None, a["sweep"]["posture_change_mm"], b["sweep"]["posture_change_mm"]),
    ]
    m, s = r["meta"], r["active_learning"]
    lines = [f"# tensegrax reproduce: preset `{r['preset']}`", "",
             f"{m.get('date', '')}, {m.get('device', '')}, jax {m.get('jax', '')}, commit {m.get('commit', '')}; "
             f"seed {r['seed']}, robot {r['robot']}; {r['seconds']} s in all.", "",
             *([f"Command: `{r['command']}` (a rerun into the same folder resumes an interrupted run).", ""]
               if r.get("command") else []),
             f"Active learning: {s['rounds']} rounds, {s['adopted']} points adopted "
             f"({_STOPPED.get(s.get('stopped'), 'stopped')}); reference reachable set "
             f"{r['reference']['n']} tips ({r['reference']['shell']} in the outer shell), voxels "
             f"{r['reference']['voxel_m'] * 100:.0f} cm. Both models trained from scratch with the same seed and epochs; "
             f"IK: {len(r['targets'])} targets (1-8 centre, 9-16 periphery), z* from the encoder-mean normal.", "",
             "| metric | paper, random | paper, active | ours, random (D0) | ours, active (DT) |",
             "|---|---:|---:|---:|---:|"]
    for name, pa, pb, oa, ob in rows:
        nd = 3 if isinstance(oa, float) and abs(oa) < 2 else 1
        lines.append(f"| {name} | {_fmt(pa)} | {_fmt(pb)} | {_fmt(oa, nd)} | {_fmt(ob, nd)} |")
    lines += ["", "Figures: [tip clouds](fig4_tip_clouds.png), [IK errors](fig5_ik_errors.png), "
              f"[null-space postures](fig6_null_space.png) ({r['figures']['fig6_renderer']}), [KL per unit](fig7_kl.png)"
              + (", [coverage round by round](fig_rounds.png)" if "rounds" in r["figures"] else "")
              + (f", [refined postures at one periphery target](fig6b_refined_postures.png) "
                 f"({r['refined_postures']['n']} within 1 mm, mid-bodies {r['refined_postures']['spread_mm']:.0f} mm apart)"
                 if "refined_postures" in r else "") + ". "
              "All numbers: `results.json`. Refined IK: each target's first postures refined by Gauss-Newton on "
              "the simulator's dy/du (docs/differentiable.md)."
              + (" Fig. 6 is a wireframe drawing: no OpenGL renderer (EGL or OSMesa) was found on the machine that "
                 "made it." if r["figures"].get("fig6_renderer") == "wireframe" else ""), "",
              ("The struts collide (--strut-contact): a negative clearance is the small overlap of MuJoCo's soft "
               "contact where two struts press on each other (docs/model.md, \"Strut clearance\")."
               if r.get("strut_contact", "strut-contact" in str(r.get("robot", ""))) else  # older results: by name
               "Struts interpenetrate where the clearance between two of them is negative; the model has no strut "
               "contact, so those equilibria are ones the real tower would reach only with struts pressing on each "
               "other (docs/model.md, \"Strut clearance\")."), ""]
    if "over_seeds" in a and "over_seeds" in b:
        n = a["over_seeds"]["n"]
        lines += [f"Over {n} training seeds (the same data, IK targets and z* draws; seed 0 is the table above): "
                  "mean, with the lowest and highest in parentheses.", "",
                  "| metric | ours, random (D0) | ours, active (DT) |", "|---|---:|---:|"]
        for k, label in _SEED_ROWS:
            cells = [_seed_cell(v) for v in (a["over_seeds"][k], b["over_seeds"][k])]
            lines.append(f"| {label} | {cells[0]} | {cells[1]} |")
        lines.append("")
    return "\n".join(lines)
