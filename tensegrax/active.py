"""Active learning: Algorithm 1 (adaptive sampling) and Algorithm 2 (the parallel round), pure and fixed-shape.

One round, ``al_step(state) -> (state, metrics)``, entered with model t-1 (``state.params``) and the
dataset D_t (``state.data``, a fixed-capacity :class:`~tensegrax.train.Dataset`):

* **train** model t on D_t, warm-started from model t-1 (``epochs_per_round`` epochs, Adam state kept);
* **sample** with model t-1, independently of the training (Algorithm 2): repeated CEM runs on
  F(u) (eq. 9) with greedy acceptance at distance > ``a`` from D_t and from the points accepted so
  far, until S points are accepted or ``cem_budget`` runs are spent (Algorithm 1, lines 1-10);
* **measure** the accepted points through the robot;
* **update**: D_{t+1} = D_t with its n lowest-F rows (F by model t-1, the model Algorithm 1 was given)
  replaced by the n accepted points that the robot measured (lines 11-14). Points that did not
  settle are never added, and then one fewer old row is removed, so the dataset keeps its size.

It leaves with model t and D_{t+1}. Two ways to run it share these functions:

* :func:`make_al_step` traces a pure ``robot_fn`` (the MJX settle) into the round: one compiled call.
* :class:`HostRound` runs the same round for a robot that cannot be traced (C MuJoCo, hardware):
  compiled ``propose`` is dispatched first, compiled ``train`` second (JAX dispatch is asynchronous,
  so it runs while the host measures), then compiled ``update``. Same keys, same result.

The first round after the initial training therefore trains on D_0 again (D_1 := D_0 in Algorithm 2's
terms): no model exists to sample with while model 0 is trained.
"""
from __future__ import annotations

import dataclasses
import functools
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from . import acquisition as acq
from . import checkpoint, train, vae
from .background import Background, Group
from .checks import check_int


@dataclasses.dataclass(frozen=True)
class ALConfig:
    """Sizes of one round.

    new_per_round: S, the capacity of D_new (paper: ~170 a round); a multiple of the device count
      when the robot is sharded.
    cem_budget: CEM runs a round at most (Algorithm 1's continuation condition C).
    candidates: the L best points of each CEM run considered for acceptance.
    epochs_per_round: training epochs on D_t per round (warm start from model t-1).
    """

    new_per_round: int = 176
    cem_budget: int = 4
    candidates: int = 512
    epochs_per_round: int = 5

    def __post_init__(self):
        for k in ("new_per_round", "cem_budget", "candidates", "epochs_per_round"):
            check_int(f"active-learning config: {k}", getattr(self, k))


@struct.dataclass
class ALState:
    """Everything a round needs and a checkpoint stores.

    params: model t-1 on entry to a round (it samples), model t on exit; opt_state: its Adam state;
    data: D_t (u [N, n] MPa, y [N, m] m, mask [N]); key: PRNG key; t: rounds done; adopted: points
    added so far (all rounds).
    """

    params: dict
    opt_state: object
    data: train.Dataset
    key: jax.Array
    t: jax.Array
    adopted: jax.Array


@struct.dataclass
class Proposal:
    """Algorithm 1's output before measuring: u [S, n] MPa, mask [S], F of D_t [N] and of u [S]."""

    u: jax.Array
    mask: jax.Array
    F_train: jax.Array
    F_new: jax.Array
    cem_runs: jax.Array


def init_state(params, opt_state, data: train.Dataset, key) -> ALState:
    return ALState(params=params, opt_state=opt_state, data=data, key=key, t=jnp.int32(0), adopted=jnp.int32(0))


def split_round_key(key):
    """(next state key, training key, sampling key) of one round; both round runners use this."""
    k = jax.random.split(key, 3)
    return k[0], k[1], k[2]


def propose(cfg: vae.VAEConfig, ac: acq.AcqConfig, al: ALConfig, params, data: train.Dataset, key,
            scales=None) -> Proposal:
    """Algorithm 1, lines 1-12, with the model ``params``. CEM runs in normalised control space [-1, 1]^n.
    ``scales``: eq. 9's divisors as an array in place of ``ac``'s (:func:`acquisition.acquisition`)."""
    S, n = al.new_per_round, cfg.n_u
    lo, hi = -jnp.ones(n), jnp.ones(n)
    f = lambda un: acq.acquisition(cfg, params, vae.denorm_u(params, un)[0], ac, scales)
    existing = vae.norm_u(params, data.u)

    def cond(c):
        return (c[2] < al.cem_budget) & (c[1].sum() < S)

    def body(c):
        new, mask, k, key = c
        key, kc = jax.random.split(key)
        cand, _ = acq.cem(kc, f, lo, hi, ac, al.candidates, per_population=True)
        new, mask = acq.greedy_accept(cand, jnp.ones(cand.shape[0], bool), existing, data.mask, ac.a, S,
                                      init=(new, mask))
        return new, mask, k + 1, key

    c0 = (jnp.zeros((S, n), existing.dtype), jnp.zeros(S, bool), jnp.int32(0), key)
    new, mask, runs, _ = jax.lax.while_loop(cond, body, c0)
    u_new = jnp.clip(vae.denorm_u(params, new)[0], params["norm"]["u_lo"], params["norm"]["u_hi"])
    u_new = jnp.where(mask[:, None], u_new, 0.5 * (params["norm"]["u_lo"] + params["norm"]["u_hi"]))
    F_train = acq.acquisition(cfg, params, data.u, ac, scales)
    F_new = acq.acquisition(cfg, params, u_new, ac, scales)
    return Proposal(u=u_new, mask=mask, F_train=F_train, F_new=F_new, cem_runs=runs)


def update(data: train.Dataset, prop: Proposal, y_new, ok):
    """Algorithm 1, lines 12-14: replace the lowest-F valid rows of D_t by the measured new points.

    y_new: [S, m] m; ok: [S] (accepted AND settled). Returns (D_{t+1}, removed [N] bool, n_added).
    The k-th removed row (by index) receives the k-th good new point.
    """
    S, N = prop.u.shape[0], data.capacity
    good = prop.mask & ok & jnp.all(jnp.isfinite(y_new), axis=-1)
    n_add = good.sum().astype(jnp.int32)
    removed = acq.replace_lowest(prop.F_train, data.mask, n_add)
    rows = jnp.nonzero(removed, size=S, fill_value=N)[0]  # out of range -> dropped
    src = jnp.nonzero(good, size=S, fill_value=0)[0]
    u = data.u.at[rows].set(prop.u[src].astype(data.u.dtype), mode="drop")
    y = data.y.at[rows].set(jnp.asarray(y_new)[src].astype(data.y.dtype), mode="drop")
    return data.replace(u=u, y=y), removed, n_add


def replaced_rows(data: train.Dataset, removed, S: int) -> dict:
    """The rows of D_t that a round replaced, fixed-shape: {u [S, n], y [S, m], mask [S]} (at most S rows go a
    round). The robot measured them, so the run keeps them (``replaced.npz``) though the online set drops them."""
    N = data.capacity
    rows = jnp.nonzero(removed, size=S, fill_value=N)[0]
    keep = rows < N
    rows = jnp.minimum(rows, N - 1)
    return {"u": data.u[rows], "y": data.y[rows], "mask": keep}


def _round_metrics(prop: Proposal, removed, n_add, train_metrics, data: train.Dataset):
    """Scalars of one round, and under ``"replaced"`` the rows of D_t it replaced (:func:`replaced_rows`)."""
    fm = jnp.where(prop.mask, prop.F_new, jnp.nan)
    ft = jnp.where(data.mask, prop.F_train, jnp.nan)
    last = jax.tree_util.tree_map(lambda a: a[-1], train_metrics)
    return {"accepted": prop.mask.sum(), "added": n_add, "cem_runs": prop.cem_runs,
            "F_new_mean": jnp.nanmean(fm), "F_new_max": jnp.nanmax(fm),
            "F_train_mean": jnp.nanmean(ft), "F_train_min": jnp.nanmin(ft),
            "F_removed_max": jnp.max(jnp.where(removed, prop.F_train, -jnp.inf)),
            **{f"train_{k}": v for k, v in last.items()},
            "replaced": replaced_rows(data, removed, prop.u.shape[0])}


def make_al_step(cfg: vae.VAEConfig, tc: train.TrainConfig, ac: acq.AcqConfig, al: ALConfig,
                 robot_fn: Callable):
    """The compiled round (Algorithm 2) with a traceable robot ``robot_fn(u [S, n]) -> (y [S, m], ok [S])``.

    Returns the pure ``al_step(state) -> (state, metrics)``; wrap it in ``jax.jit`` (one compile
    serves every round: all shapes are fixed).
    """
    train_fn = train.make_train_fn(cfg, tc, epochs=al.epochs_per_round)

    def al_step(state: ALState):
        key, kt, ks = split_round_key(state.key)
        params_t, opt_t, tm = train_fn(state.params, state.opt_state, state.data, kt)  # model t on D_t
        prop = propose(cfg, ac, al, state.params, state.data, ks)  # with model t-1 (independent of the above)
        y_new, ok = robot_fn(prop.u)
        data, removed, n_add = update(state.data, prop, y_new, ok & prop.mask)
        new = ALState(params=params_t, opt_state=opt_t, data=data, key=key, t=state.t + 1,
                      adopted=state.adopted + n_add)
        return new, _round_metrics(prop, removed, n_add, tm, state.data)

    return al_step


@functools.lru_cache(maxsize=None)
def round_trainer(cfg: vae.VAEConfig, tc: train.TrainConfig, epochs: int):
    """The host round's compiled training of ``epochs`` epochs (model t on D_t), one jitted function a
    configuration: every :class:`HostRound` of it shares the programs, so one compiled ahead of the first
    round (:func:`tensegrax.pipeline.run_active_learning`, while model 0 trains) serves it."""
    return jax.jit(train.make_train_fn(cfg, tc, epochs=epochs))


@functools.lru_cache(maxsize=None)
def round_proposer(cfg: vae.VAEConfig, ac: acq.AcqConfig, al: ALConfig):
    """The host round's compiled proposal ``f(params, data, key, scales)`` (eq. 9's divisors an argument, so
    model 0's calibration is not part of the program), one jitted function a configuration (``ac``
    :func:`acquisition.uncalibrated`): one compiled ahead of the first round serves it."""
    return jax.jit(lambda p, d, k, sc: propose(cfg, ac, al, p, d, k, sc))


def _compile_round_programs(cfg: vae.VAEConfig, tc: train.TrainConfig, ac: acq.AcqConfig, al: ALConfig,
                            capacity: int) -> None:
    """Compile the round's training and proposal for D_0's ``capacity`` rows, one after the other."""
    params = checkpoint.params_template(cfg)  # only shapes matter
    data = train.make_dataset(np.zeros((capacity, cfg.n_u)), np.zeros((capacity, cfg.n_y)))
    key = jax.random.PRNGKey(0)
    round_trainer(cfg, tc, al.epochs_per_round).lower(params, train.init_opt_state(tc, params), data, key).compile()
    round_proposer(cfg, acq.uncalibrated(ac), al).lower(params, data, key, acq.scales_of(ac)).compile()


class RoundPrograms:
    """The host rounds' programs that do not depend on model 0, each compiled in a background thread of its own:
    ``settle``, the robot's settle of S points (``robot.precompile(S)``; None for a robot without one: C MuJoCo
    compiles nothing, MJX takes ~25 s on a GPU), and ``training``, the round's training and then its proposal
    on a dataset of ``capacity`` rows (:func:`round_trainer`, :func:`round_proposer`). The pipeline starts them
    apart (``.settle.start()`` once model 0's training programs have compiled, in a thread started at D_0's first
    chunk; ``.training.start()`` once model 0's first chunk has trained), so that neither traces while the main
    thread or the other traces: two threads
    tracing at once share one interpreter lock. :meth:`join` waits for both (starting what has not started);
    ``seconds``: how long they ran, together. Model 0's calibration of eq. 9 is an argument of the proposal's
    program, not part of it."""

    def __init__(self, robot, cfg: vae.VAEConfig, tc: train.TrainConfig, ac: acq.AcqConfig, al: ALConfig,
                 capacity: int):
        self.settle = (Background("precompile-settle", robot.precompile, al.new_per_round, start=False)
                       if hasattr(robot, "precompile") else None)
        self.training = Background("precompile-training", _compile_round_programs, cfg, tc, ac, al, capacity,
                                   start=False)
        self._group = Group(self.settle, self.training)

    def start(self) -> None:
        self._group.start()

    def join(self) -> None:
        self._group.join()

    @property
    def seconds(self) -> float | None:
        return self._group.seconds


def precompile_round(robot, cfg: vae.VAEConfig, tc: train.TrainConfig, ac: acq.AcqConfig, al: ALConfig,
                     capacity: int, start: bool = True) -> RoundPrograms:
    """:class:`RoundPrograms` of a round, both started at once (``start``) or left to the caller."""
    pre = RoundPrograms(robot, cfg, tc, ac, al, capacity)
    if start:
        pre.start()
    return pre


class HostRound:
    """The same round for a robot measured on the host (``robot.measure(u [k, n]) -> Measurement``).

    Compiled pieces: ``propose`` (model t-1), ``train`` (model t on D_t), ``update``. ``propose`` is
    dispatched first and ``train`` second; only the proposal is waited for before measuring, so the
    training runs on the device while the robot moves. ``__call__`` returns (state, metrics, timing); timing
    also holds the settle's Newton iterations (mean and max over the points) where the robot is a simulator
    that reports them (``Measurement.info["equilibrium"]``).
    """

    def __init__(self, cfg: vae.VAEConfig, tc: train.TrainConfig, ac: acq.AcqConfig, al: ALConfig):
        self.cfg, self.al = cfg, al
        self.train = round_trainer(cfg, tc, al.epochs_per_round)
        proposer, scales = round_proposer(cfg, acq.uncalibrated(ac), al), jnp.asarray(acq.scales_of(ac))
        self.propose = lambda p, d, k: proposer(p, d, k, scales)  # Algorithm 1 with ac's calibration
        self.update = jax.jit(lambda d, pr, y, ok: update(d, pr, y, ok))
        self.metrics = jax.jit(_round_metrics)

    def __call__(self, state: ALState, robot):
        t0 = time.perf_counter()
        key, kt, ks = split_round_key(state.key)
        prop = self.propose(state.params, state.data, ks)
        params_t, opt_t, tm = self.train(state.params, state.opt_state, state.data, kt)  # async
        u = np.asarray(prop.u)  # waits for the proposal only
        sel = np.asarray(prop.mask)
        lo, hi = (np.asarray(b, float) for b in robot.bounds)
        u_cmd = np.clip(u.astype(float), lo, hi)  # float32 rounding at the box edges (~1e-8 MPa)
        t1 = time.perf_counter()
        y = np.full((u.shape[0], self.cfg.n_y), np.nan)
        ok = np.zeros(u.shape[0], bool)
        settle = {}
        if sel.any():
            m = robot.measure(u_cmd[sel])
            y[sel], ok[sel] = m.y, np.asarray(m.settled, bool)
            eq = (m.info or {}).get("equilibrium")  # a simulator's: how long its settle's slowest sample took
            if eq is not None:
                settle = {"settle_iterations_mean": float(np.mean(eq.iterations)),
                          "settle_iterations_max": int(np.max(eq.iterations))}
        t2 = time.perf_counter()
        data, removed, n_add = self.update(state.data, prop, jnp.asarray(y, jnp.float32), jnp.asarray(ok))
        new = ALState(params=params_t, opt_state=opt_t, data=data, key=key, t=state.t + 1,
                      adopted=state.adopted + n_add)
        metrics = self.metrics(prop, removed, n_add, tm, state.data)
        jax.block_until_ready((new, metrics))
        t3 = time.perf_counter()
        timing = {"propose_s": t1 - t0, "measure_s": t2 - t1, "finish_s": t3 - t2, "round_s": t3 - t0, **settle}
        return new, metrics, timing
