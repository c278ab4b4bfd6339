"""Training the VAE: E epochs over a fixed-capacity masked dataset in one compiled call (checkpoints: :mod:`tensegrax.checkpoint`).

The compiled function is a nested ``lax.scan`` (epochs outside, minibatches inside), as brax's
``training/agents/bc``. Per epoch the valid rows are shuffled to the front (a random key per row,
+inf for padding, argsort), so a minibatch holds valid rows first and padding last; padded rows get
weight 0 and their values are replaced before use, and minibatches without valid rows skip the
update (parameters and Adam state unchanged). Changing padded rows therefore changes nothing, and
one compilation serves every dataset of the same capacity (active learning grows/replaces rows in a
fixed-size buffer).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from . import vae
from .checks import check_int, check_number


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Epochs per call, batch size, Adam learning rate and the KL weight gamma (eq. 7).

    unroll: minibatch steps per iteration of the compiled minibatch loop (``lax.scan(unroll=...)``);
    None: 4 on a GPU (paper setting, rows aligned to 16, on an H200: 98.3 / 100.4 / 102.2 us a step at
    4 / 2 / 1), 1 elsewhere (on a CPU it gains nothing and lengthens the compile). A speed knob only:
    results agree up to float32 reassociation.
    row_align: a minibatch is computed on its rows padded with weight-0 rows to a multiple of this
    (None: 16 on a GPU, 1 elsewhere). At the paper's batch of 100, XLA's GPU matrix products pad their
    contraction over the rows to 112 in a kernel of its own before every weight gradient; given 112
    rows (12 of weight 0) they do not (H200: 98.3 against 105.9 us a step at unroll 4). The minibatches and
    the arithmetic on their rows are those of ``batch_size``: results agree up to float32 reassociation.
    flat_optimizer: the Adam state's form, in memory and in checkpoints: one moment vector of all
    parameters (``optax.flatten``'s state) or one per parameter array (the default). Training runs on
    one flat parameter vector either way (:func:`make_train_fn`): the same arithmetic.
    clip_norm: each minibatch's gradient is clipped to this global norm before Adam (None: no clip).
    Active learning needs it. The acquisition seeks points where the model is unsure, and on the
    paper preset those lie far outside the data (tip z down to 0.77 m against 0.98-1.23 m in D_0, 16
    standard deviations of the normalised z); a minibatch holding one has a gradient ~10^3-10^4 x a
    typical one, so unclipped these minibatches set Adam's moments and the fine-tune chases them:
    the CPU run of the paper preset diverged from round 3 on (KL of z 0.004 -> 767, loss 25 ->
    1.7e4, then the acquisition proposing points of a broken model). Typical gradient norms there are
    200-1,600 (growing as the sigmas shrink), so 1.0 normalises every minibatch and each one counts
    alike: the same fine-tune on the round-21 dataset stays at loss 24.4-24.8 (unclipped: 609 after
    5 epochs); model 0 after 60 epochs is unchanged (loss 25.2 vs 25.1). On the toy arm (150 epochs)
    the clip costs a little: forward error 0.023 vs 0.019 m.
    """

    epochs: int = 500
    batch_size: int = 100
    learning_rate: float = 1e-3
    gamma: float = 1.0
    unroll: int | None = None
    row_align: int | None = None
    flat_optimizer: bool = False
    clip_norm: float | None = 1.0

    def __post_init__(self):
        for k in ("epochs", "batch_size") + tuple(k for k in ("unroll", "row_align") if getattr(self, k) is not None):
            check_int(f"training config: {k}", getattr(self, k))
        check_number("training config: learning_rate", self.learning_rate, above=0)
        check_number("training config: gamma", self.gamma, least=0)
        if self.clip_norm is not None:
            check_number("training config: clip_norm", self.clip_norm, above=0)

    def loop_shape(self) -> tuple[int, int]:
        """(unroll, row_align) on this process's default backend."""
        gpu = jax.default_backend() == "gpu"
        return (self.unroll if self.unroll is not None else (4 if gpu else 1),
                self.row_align if self.row_align is not None else (16 if gpu else 1))


@struct.dataclass
class Dataset:
    """Fixed-capacity dataset. u: [N, n] MPa, y: [N, m] m, mask: [N] bool (False = empty slot)."""

    u: jax.Array
    y: jax.Array
    mask: jax.Array

    @property
    def capacity(self) -> int:
        return self.u.shape[0]


def make_dataset(u, y, mask=None, capacity: int | None = None, n_u: int | None = None,
                 n_y: int | None = None) -> Dataset:
    """Check and pad a dataset to ``capacity`` rows. Raises ValueError on bad data (before any compile).

    Rows with ``mask`` False are padding and may hold anything; valid rows must be finite.
    """
    u, y = np.asarray(u, np.float32), np.asarray(y, np.float32)
    if u.ndim != 2 or y.ndim != 2 or u.shape[0] != y.shape[0]:
        raise ValueError(f"u and y must be [N, n] and [N, m] with the same N; got {u.shape} and {y.shape}")
    if n_u is not None and u.shape[1] != n_u:
        raise ValueError(f"u must have {n_u} columns; got {u.shape[1]}")
    if n_y is not None and y.shape[1] != n_y:
        raise ValueError(f"y must have {n_y} columns; got {y.shape[1]}")
    m = np.ones(len(u), bool) if mask is None else np.asarray(mask, bool)
    if m.shape != (len(u),):
        raise ValueError(f"mask must be [{len(u)}]; got {m.shape}")
    if not m.any():
        raise ValueError("dataset is empty (no valid rows)")
    bad = ~(np.isfinite(u).all(1) & np.isfinite(y).all(1)) & m
    if bad.any():
        raise ValueError(f"non-finite values in valid rows {np.nonzero(bad)[0][:8].tolist()}"
                         f"{' ...' if bad.sum() > 8 else ''}; mask them out or drop them")
    cap = len(u) if capacity is None else int(capacity)
    if cap < len(u):
        raise ValueError(f"capacity {cap} < {len(u)} rows")
    pad = cap - len(u)
    if pad:
        u = np.concatenate([u, np.zeros((pad, u.shape[1]), np.float32)])
        y = np.concatenate([y, np.zeros((pad, y.shape[1]), np.float32)])
        m = np.concatenate([m, np.zeros(pad, bool)])
    return Dataset(u=jnp.asarray(u), y=jnp.asarray(y), mask=jnp.asarray(m))


def _adam(tc: TrainConfig) -> optax.GradientTransformation:
    adam = optax.adam(tc.learning_rate)
    return adam if tc.clip_norm is None else optax.chain(optax.clip_by_global_norm(tc.clip_norm), adam)


def make_optimizer(tc: TrainConfig) -> optax.GradientTransformation:
    """The optimiser on the network's parameter tree, its state in ``tc.flat_optimizer``'s form."""
    return optax.flatten(_adam(tc)) if tc.flat_optimizer else _adam(tc)


def init_opt_state(tc: TrainConfig, params):
    """Adam's initial state for ``params``' network (one compiled program a configuration and shape)."""
    return _opt_init(tc)(params["net"])


@functools.lru_cache(maxsize=None)
def _opt_init(tc: TrainConfig):
    return jax.jit(make_optimizer(tc).init)


METRICS = ("loss", "recon", "kl", "task", "u_mse", "kl_units")


def _state_flat(state, treedef):
    """An optimiser state with every part shaped as the network (a per-array moment) raveled to one
    vector: the state of the same optimiser on the flat parameter vector (optax.flatten's state)."""
    is_net = lambda x: jax.tree_util.tree_structure(x) == treedef
    return jax.tree_util.tree_map(lambda x: ravel_pytree(x)[0] if is_net(x) else x, state, is_leaf=is_net)


def _state_like(flat, template, treedef, unravel):
    """:func:`_state_flat`'s inverse: ``flat`` back into the form of ``template``."""
    is_net = lambda x: jax.tree_util.tree_structure(x) == treedef
    return jax.tree_util.tree_map(lambda t, f: unravel(f) if is_net(t) else f, template, flat, is_leaf=is_net)


def make_train_fn(cfg: vae.VAEConfig, tc: TrainConfig, epochs: int | None = None):
    """A pure function ``train(params, opt_state, data, key) -> (params, opt_state, metrics)``.

    Runs ``epochs`` (default tc.epochs) epochs; metrics are per epoch: loss, recon, kl, task, u_mse
    ([E]) and kl_units ([E, d]), each averaged over the epoch's valid rows. A ``batch_size`` above the
    dataset's capacity trains as one minibatch of all of its rows. The normalisation in
    ``params["norm"]`` is fixed (not trained). Not jitted here: wrap with ``jax.jit`` or trace it into a
    larger compiled step (active learning).

    Inside, the parameters and Adam's moments are flat vectors, so a step's update is one fused
    kernel, not one per parameter array; an epoch gathers its minibatches and draws their noise once,
    and the minibatch loop carries the metrics' sums as one vector. The GPU step is launch-bound (a
    512-256-128 network on 100 rows), so kernels per step are its cost.
    """
    E = tc.epochs if epochs is None else int(epochs)
    opt = _adam(tc)
    unroll, align = tc.loop_shape()
    n_eps = cfg.n_y + cfg.n_z + cfg.n_u
    sizes = [cfg.n_z if k == "kl_units" else 1 for k in METRICS]

    def train(params, opt_state, data: Dataset, key):
        norm = params["norm"]
        theta, unravel = ravel_pytree(params["net"])
        treedef = jax.tree_util.tree_structure(params["net"])

        def step(carry, xs):
            theta, s, acc = carry
            u, y, valid, eps = xs
            w = valid.astype(jnp.float32)
            f = lambda th: vae.loss_terms_eps(cfg, {"net": unravel(th), "norm": norm}, eps, u, y, w, tc.gamma)
            (_, terms), g = jax.value_and_grad(f, has_aux=True)(theta)
            upd, s_new = opt.update(g, s, theta)
            has = w.sum() > 0  # a minibatch of padding only leaves parameters and Adam state alone
            theta = jnp.where(has, theta + upd, theta)
            s = jax.tree_util.tree_map(lambda a, b: jnp.where(has, a, b), s_new, s)
            sums = [jnp.ravel(terms[k]) * w.sum() for k in METRICS]  # weighted sums -> epoch means
            return (theta, s, acc + jnp.concatenate(sums + [w.sum()[None]])), None

        def epoch(carry, key):
            N = data.capacity
            bs = min(tc.batch_size, N)  # a batch larger than the dataset is one minibatch of all of it (static)
            nb, rows = -(-N // bs), -(-bs // align) * align
            kp, ke = jax.random.split(key)
            order = jnp.argsort(jnp.where(data.mask, jax.random.uniform(kp, (N,)), jnp.inf))  # valid first
            idx = jnp.concatenate([order, jnp.zeros(nb * bs - N, order.dtype)]).reshape(nb, bs)
            valid = data.mask[idx] & (jnp.arange(nb * bs) < N).reshape(nb, bs)
            pad = lambda a: jnp.pad(a, ((0, 0), (0, rows - bs)) + ((0, 0),) * (a.ndim - 2))
            idx, valid = pad(idx), pad(valid)  # weight-0 rows up to the alignment
            u = jnp.where(valid[..., None], data.u[idx], 0.5 * (norm["u_lo"] + norm["u_hi"]))
            y = jnp.where(valid[..., None], data.y[idx], norm["y_mean"])
            eps = pad(jax.random.normal(ke, (nb, bs, n_eps)))  # the same noise whatever the alignment
            (theta, s, acc), _ = jax.lax.scan(step, (*carry, jnp.zeros(sum(sizes) + 1)), (u, y, valid, eps),
                                              unroll=unroll)
            W = jnp.maximum(acc[-1], 1e-12)
            parts = jnp.split(acc[:-1] / W, np.cumsum(sizes)[:-1])
            return (theta, s), {k: p if k == "kl_units" else p[0] for k, p in zip(METRICS, parts)}

        s0 = _state_flat(opt_state, treedef)
        (theta, s), metrics = jax.lax.scan(epoch, (theta, s0), jax.random.split(key, E))
        return ({"net": unravel(theta), "norm": norm}, _state_like(s, opt_state, treedef, unravel), metrics)

    return train


#: how a stack of K models is vmapped: over parameters, Adam state and keys, with one dataset ("seeds") or a
#: dataset each ("sets"); None: one model, not vmapped
_AXES = {None: None, "seeds": (0, 0, None, 0), "sets": (0, 0, 0, 0)}


@functools.lru_cache(maxsize=None)
def _chunk_fn(cfg: vae.VAEConfig, tc: TrainConfig, epochs: int, stack: str | None):
    """The jitted training of ``epochs`` epochs that :func:`_fit_chunks` calls, one a (config, epochs, stack)."""
    fn = make_train_fn(cfg, tc, epochs=epochs)
    axes = _AXES[stack]
    return jax.jit(jax.vmap(fn, in_axes=axes) if axes else fn)


def precompile_fit(cfg: vae.VAEConfig, tc: TrainConfig, capacity: int, epochs: int, chunk: int = 50,
                   n_models: int | None = None) -> None:
    """Compile, without training, the programs a training of ``epochs`` epochs in chunks of ``chunk`` on a dataset
    of ``capacity`` rows runs: :func:`fit_new`'s with that ``capacity`` (``n_models`` None), or :func:`fit_sets`'
    for ``n_models`` sets padded to it. Shapes only, so it can run in a thread before the data exist (model 0
    while D_0 is measured, the reproduction's models beside the rounds)."""
    check_int("capacity", capacity)
    if n_models is not None:
        check_int("n_models", n_models, least=2)
    params = vae.template(cfg)  # only shapes matter
    one = (params, init_opt_state(tc, params),
           make_dataset(np.zeros((capacity, cfg.n_u)), np.zeros((capacity, cfg.n_y))), jax.random.PRNGKey(0))
    args = one if n_models is None else jax.tree_util.tree_map(
        lambda a: jax.ShapeDtypeStruct((n_models,) + a.shape, a.dtype), one)
    for e in sorted({min(chunk, epochs - d) for d in range(0, epochs, chunk)}):
        _chunk_fn(cfg, tc, e, None if n_models is None else "sets").lower(*args).compile()


def precompile_sets(cfg: vae.VAEConfig, tc: TrainConfig, n_models: int, capacity: int, epochs: int,
                    chunk: int = 50) -> None:
    """:func:`precompile_fit` of :func:`fit_sets`' program for ``n_models`` sets padded to ``capacity`` rows."""
    precompile_fit(cfg, tc, capacity, epochs, chunk, n_models=n_models)


def _fit_chunks(cfg: vae.VAEConfig, tc: TrainConfig, params, opt_state, data: Dataset, key, epochs: int,
                chunk: int, on_chunk, stack: str | None):
    """:func:`fit`'s loop, for one model (``stack`` None) or a stack of models with a key each, vmapped over their
    leading axis as :data:`_AXES` says (metrics [K, epochs, ...]). Compiled per (config, chunk, stack)."""
    axes = _AXES[stack]
    split = jax.vmap(jax.random.split) if axes else jax.random.split
    done, parts = 0, []
    while done < epochs:
        e = min(chunk, epochs - done)
        key, k = jnp.swapaxes(split(key), 0, 1) if axes else split(key)
        params, opt_state, m = _chunk_fn(cfg, tc, e, stack)(params, opt_state, data, k)
        parts.append(jax.tree_util.tree_map(np.asarray, m))
        done += e
        if on_chunk is not None:
            on_chunk(done, parts[-1])
    metrics = jax.tree_util.tree_map(lambda *a: np.concatenate(a, axis=int(axes is not None)), *parts)
    return params, opt_state, metrics


def fit(cfg: vae.VAEConfig, tc: TrainConfig, params, opt_state, data: Dataset, key, epochs: int,
        chunk: int = 50, on_chunk=None):
    """Train ``epochs`` epochs in compiled chunks of ``chunk`` epochs (for progress and logging).

    on_chunk(epochs_done, metrics_of_chunk) is called after every chunk (metrics as numpy, per epoch).
    Returns (params, opt_state, metrics concatenated over all epochs). Compiled functions are cached
    per (config, chunk length), so repeated fits of the same shapes compile once.
    """
    return _fit_chunks(cfg, tc, params, opt_state, data, key, epochs, chunk, on_chunk, None)


def scratch_key(seed: int, model_seed: int = 0):
    """The key of a model a run trains from scratch (``seed``: the run's; ``model_seed``: the training seed, 0 the
    main one): active learning's model 0 and the evaluation's models alike, so model 0 is the random-data model."""
    key = jax.random.PRNGKey(int(seed) + 101)
    return key if model_seed == 0 else jax.random.fold_in(key, model_seed)


def fit_new(cfg: vae.VAEConfig, tc: TrainConfig, bounds, u, y, key, epochs: int, chunk: int = 50, on_chunk=None,
            capacity: int | None = None):
    """A fresh model (initialised from ``key``, normalised by ``bounds`` and y) trained ``epochs`` epochs on
    u [N, n_u] MPa, y [N, n_y] m as :func:`fit` trains; returns (params, Adam state, per-epoch metrics).
    ``capacity``: the rows the dataset is padded to (default N), e.g. one :func:`precompile_fit` compiled for: the
    same model up to float rounding, and the same steps where ceil(capacity / batch) = ceil(N / batch)."""
    kinit, kt = jax.random.split(key)
    params = vae.init(cfg, kinit, bounds, y)
    if capacity is not None:
        check_int("capacity", capacity, least=len(u))
    ds = make_dataset(u, y, capacity=capacity, n_u=cfg.n_u, n_y=cfg.n_y)
    return fit(cfg, tc, params, init_opt_state(tc, params), ds, kt, epochs, chunk, on_chunk)


def fit_from_scratch(cfg: vae.VAEConfig, tc: TrainConfig, bounds, u, y, key, epochs: int):
    """:func:`fit_new`'s model and per-epoch metrics: (params, metrics)."""
    params, _, m = fit_new(cfg, tc, bounds, u, y, key, epochs)
    return params, m


def _fit_fresh(cfg, tc, bounds, datasets: list, y_norms: list, keys, epochs: int, chunk: int, on_chunk) -> list:
    """Fresh models, one a key (initialised and normalised as :func:`fit_from_scratch`'s, y by ``y_norms[k]``),
    trained together: datasets holds one Dataset for all (vmapped over the models, or not vmapped for one) or
    one a model of the same capacity. Returns [(params, metrics)]; on_chunk gets metrics [K, epochs, ...]."""
    inits, kts = [], []
    for key, yn in zip(keys, y_norms):
        kinit, kt = jax.random.split(key)
        inits.append(vae.init(cfg, kinit, bounds, yn))
        kts.append(kt)
    if len(keys) == 1:  # the plain program: on an H200 a vmap of one took 143 us a step, the plain one 98.7 (BENCHMARKS)
        lift = None if on_chunk is None else lambda done, m: on_chunk(done, jax.tree_util.tree_map(lambda a: a[None], m))
        p, _, m = _fit_chunks(cfg, tc, inits[0], init_opt_state(tc, inits[0]), datasets[0], kts[0], epochs, chunk,
                              lift, None)
        return [(p, m)]
    stack = lambda trees: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trees)
    shared = len(datasets) == 1
    params, _, metrics = _fit_chunks(cfg, tc, stack(inits), stack([init_opt_state(tc, p) for p in inits]),
                                     datasets[0] if shared else stack(datasets), jnp.stack(kts), epochs, chunk,
                                     on_chunk, "seeds" if shared else "sets")
    pick = lambda tree, i: jax.tree_util.tree_map(lambda a: a[i], tree)
    return [(pick(params, i), pick(metrics, i)) for i in range(len(inits))]


def fit_seeds(cfg: vae.VAEConfig, tc: TrainConfig, bounds, u, y, keys, epochs: int, chunk: int = 50,
              y_norm=None, on_chunk=None) -> list:
    """K fresh models, one a key of ``keys``, trained together in one vmapped run on the same data: a model is
    the one :func:`fit_from_scratch` gives with its key (the same initialisation, minibatch orders and draws),
    up to the float rounding of batched matrix products. On a GPU, at the paper's batch of 100, K models take
    little more time than one. ``y_norm``: the tips whose mean and spread normalise y (default ``y``).
    on_chunk(epochs_done, metrics_of_chunk [K, epochs, ...]) after every chunk, as :func:`fit`'s.
    Returns [(params, per-epoch metrics)] in the keys' order."""
    ds = make_dataset(u, y, n_u=cfg.n_u, n_y=cfg.n_y)
    return _fit_fresh(cfg, tc, bounds, [ds], [y if y_norm is None else y_norm] * len(keys), keys, epochs, chunk,
                      on_chunk)


def fit_sets(cfg: vae.VAEConfig, tc: TrainConfig, bounds, sets: list, keys, epochs: int, chunk: int = 50,
             on_chunk=None, capacity: int | None = None) -> list:
    """K fresh models, model k trained on ``sets[k]`` = (u, y, y_norm or None) with ``keys[k]``, together in one
    vmapped run: each dataset padded to the largest's rows. Model k is the one :func:`fit_seeds` gives for its
    set and key alone, up to the float rounding of batched products: an epoch shuffles the padding behind the
    valid rows, its minibatches of padding only leave the model alone, and a row's random draws do not depend
    on the capacity (jax's partitionable threefry, on by default; a test holds both). Each model still takes
    the steps of the largest set, so on a GPU, where K models cost little more than one, this pays; on a CPU
    training them one by one does. ``capacity``: the rows each set is padded to (default the largest set's; an
    epoch takes ceil(capacity / batch) steps), e.g. one :func:`precompile_sets` compiled for.
    Returns [(params, per-epoch metrics)] in the sets' order."""
    if len(sets) != len(keys):
        raise ValueError(f"fit_sets: {len(sets)} sets but {len(keys)} keys")
    cap = max(len(s[0]) for s in sets)
    if capacity is not None:
        check_int("capacity", capacity, least=cap)
        cap = int(capacity)
    ds = [make_dataset(u, y, capacity=cap, n_u=cfg.n_u, n_y=cfg.n_y) for u, y, _ in sets]
    return _fit_fresh(cfg, tc, bounds, ds, [y if yn is None else yn for _, y, yn in sets], keys, epochs, chunk,
                      on_chunk)
