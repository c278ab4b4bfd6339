"""Acquisition (eq. 9), a vectorised cross-entropy method, and Algorithm 1's selection and replacement.

All functions are pure and fixed-shape (masks instead of variable-length lists), so they trace into
the compiled active-learning round.

F(u) = Ky sigma_y + Kz sigma_z + Ku sigma_u (eq. 9). sigma_y, sigma_z come from the encoder at u;
sigma_u from decoding (mu_y, mu_z) deterministically, as the paper does. Per-dimension sigmas are
reduced to a scalar by the mean over dimensions in normalised units (u scaled to [-1, 1] by the
control bounds, y by the dataset std, z is already unit-scaled), so no dimension dominates by its
physical unit.

The three terms still differ in size and spread by orders of magnitude, and in which points they
favour. Paper preset, 8,000 points of D_0 under the model of round 45 of a CPU run with K = 1
(model 0's means, from a later run's calibration: 0.0107, 0.999, 0.557): mean sigma_y 0.0115 (std 0.0053,
correlation with the tip's distance from the axis +0.85: the forward model is unsure at the
periphery), sigma_z 0.993 (std 0.0026: collapsed units sit at 1), sigma_u 0.561 (std 0.0079,
correlation -0.77: the inverse is least determined at the centre, where many pressure sets reach one
tip). With K = 1 each, F's variation is sigma_u's, F correlates -0.31 with the radius, and the rounds
replaced peripheral points by central ones (tip radius p90 0.345 -> 0.315 m over 45 rounds). The paper
gives no K values; ``relative=True`` (default) makes the K's weights of *relative* uncertainty:
each term is divided by its mean over D_0 under model 0 (:func:`calibrate`, once per run), so a term
counts by its relative spread (sigma_y's 46 % against 1.4 % and 0.3 %).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from . import vae


@dataclasses.dataclass(frozen=True)
class AcqConfig:
    """Weights of eq. 9, CEM settings, and Algorithm 1's distance threshold ``a`` (normalised u)."""

    Ky: float = 1.0
    Kz: float = 1.0
    Ku: float = 1.0
    populations: int = 16  # independent CEM runs in parallel
    samples: int = 256  # candidates per population and iteration
    elites: int = 16
    iterations: int = 10
    smoothing: float = 0.7  # weight of the new elite statistics
    init_std: float = 0.5  # normalised units
    min_std: float = 0.02
    a: float = 0.3  # acceptance distance, normalised control space (Euclidean)
    relative: bool = True  # divide each term by its mean over D_0 under model 0 (see calibrate)
    scale_y: float = 1.0  # the divisors, set by calibrate
    scale_z: float = 1.0
    scale_u: float = 1.0


def sigma_terms(cfg: vae.VAEConfig, params, u):
    """(sigma_y, sigma_z, sigma_u), each [B], for u [B, n] MPa: per-dimension sigmas averaged in
    normalised units; sigma_u from decoding (mu_y, mu_z)."""
    un = vae.norm_u(params, u)
    my, sy, mz, sz = vae.encode_n(cfg, params, un)
    _, su = vae.decode_n(cfg, params, my, mz)
    return sy.mean(-1), sz.mean(-1), su.mean(-1)


def acquisition(cfg: vae.VAEConfig, params, u, ac: AcqConfig, scales=None):
    """F(u) [B] for u [B, n] MPa (eq. 9): sum of K * sigma / scale over the three terms. ``scales`` [3] (an
    array, e.g. traced: :func:`scales_of`) replaces ``ac``'s scale_y/z/u, so a program need not hold them."""
    sy, sz, su = sigma_terms(cfg, params, u)
    if scales is None:
        return ac.Ky * sy / ac.scale_y + ac.Kz * sz / ac.scale_z + ac.Ku * su / ac.scale_u
    return ac.Ky * sy / scales[0] + ac.Kz * sz / scales[1] + ac.Ku * su / scales[2]


def scales_of(ac: AcqConfig) -> np.ndarray:
    """``ac``'s divisors (scale_y, scale_z, scale_u) as a float32 [3] array (:func:`acquisition`'s ``scales``)."""
    return np.asarray([ac.scale_y, ac.scale_z, ac.scale_u], np.float32)


def uncalibrated(ac: AcqConfig) -> AcqConfig:
    """``ac`` without its calibration (divisors 1): the configuration a program taking ``scales`` is built for."""
    return dataclasses.replace(ac, scale_y=1.0, scale_z=1.0, scale_u=1.0)


def calibrate(cfg: vae.VAEConfig, params, u, mask, ac: AcqConfig, chunk: int = 8192) -> AcqConfig:
    """``ac`` with scale_y/z/u = the mean of each sigma term over the valid rows of u [N, n] MPa
    (mask [N]) under ``params``; unchanged if ``ac.relative`` is False. Host-side, once per run."""
    if not ac.relative:
        return ac
    f = jax.jit(lambda x: sigma_terms(cfg, params, x))
    u, mask = np.asarray(u), np.asarray(mask, bool)
    if not mask.any():
        raise ValueError("calibrate needs at least one valid row")
    if len(u) > chunk:  # every chunk one shape, so the function compiles once (padding rows are masked)
        pad = -len(u) % chunk
        u = np.concatenate([u, np.broadcast_to(u[:1], (pad, u.shape[1]))])
        mask = np.concatenate([mask, np.zeros(pad, bool)])
    parts = [np.stack([np.asarray(t) for t in f(jnp.asarray(u[i:i + chunk]))], 1) for i in range(0, len(u), chunk)]
    means = np.concatenate(parts)[mask].mean(0)
    if not np.all(np.isfinite(means) & (means > 0)):
        raise ValueError(f"sigma means are not finite and positive: {means}")
    return dataclasses.replace(ac, scale_y=float(means[0]), scale_z=float(means[1]), scale_u=float(means[2]))


def cem(key, f, lo, hi, ac: AcqConfig, L: int, per_population: bool = False):
    """Maximise f over the box [lo, hi] with ``ac.populations`` CEM runs in parallel.

    f: [B, n] -> [B] (batched). lo, hi: [n]. Returns (x [L, n], fx [L]): the L best points of the
    final iteration (samples and means) of all populations, best first. Sampling is Gaussian,
    clipped to the box. ``per_population``: instead the best L // P of each population, rank by
    rank (every population's best, best first, then every second best, ...), so candidates spread
    over the maxima the populations found rather than crowding the highest one.
    """
    n = lo.shape[0]
    P, N, E = ac.populations, ac.samples, ac.elites
    span = hi - lo
    k0, key = jax.random.split(key)
    mean = lo + span * jax.random.uniform(k0, (P, n))
    std = jnp.broadcast_to(ac.init_std * span / 2.0, (P, n))

    def draw(key, mean, std):
        x = mean[:, None] + std[:, None] * jax.random.normal(key, (P, N, n))
        x = jnp.clip(x, lo, hi)
        return x, f(x.reshape(P * N, n)).reshape(P, N)

    def it(carry, key):
        mean, std = carry
        x, fx = draw(key, mean, std)
        _, top = jax.lax.top_k(fx, E)  # [P, E]
        el = jnp.take_along_axis(x, top[..., None], axis=1)
        m2, s2 = el.mean(1), el.std(1)
        a = ac.smoothing
        mean = a * m2 + (1 - a) * mean
        std = jnp.maximum(a * s2 + (1 - a) * std, ac.min_std * span / 2.0)
        return (mean, std), None

    keys = jax.random.split(key, ac.iterations + 1)
    (mean, std), _ = jax.lax.scan(it, (mean, std), keys[:-1])
    x, fx = draw(keys[-1], mean, std)
    x = jnp.concatenate([x, mean[:, None]], 1)  # the final means are candidates too: [P, N + 1, n]
    fx = jnp.concatenate([fx, f(mean)[:, None]], 1)
    if per_population:
        k = max(L // P, 1)
        fk, ik = jax.lax.top_k(fx, k)  # [P, k]
        xk = jnp.take_along_axis(x, ik[..., None], axis=1)  # [P, k, n]
        order = jnp.argsort(-fk.T, axis=1)  # [k, P]: within each rank, best population first
        xr = jnp.take_along_axis(jnp.swapaxes(xk, 0, 1), order[..., None], axis=1)
        fr = jnp.take_along_axis(fk.T, order, axis=1)
        return xr.reshape(k * P, n)[:L], fr.reshape(k * P)[:L]
    fb, idx = jax.lax.top_k(fx.reshape(-1), L)
    return x.reshape(-1, n)[idx], fb


def greedy_accept(cand, cand_mask, existing, existing_mask, a: float, capacity: int, init=None):
    """Algorithm 1, lines 4-9, in fixed shapes: scan candidates best first, accept one if it is farther
    than ``a`` from every existing point and every point accepted so far.

    cand: [L, n] (normalised, best first), cand_mask: [L]; existing: [M, n], existing_mask: [M].
    init: optional (new [capacity, n], new_mask [capacity]) accepted by earlier CEM runs (valid
    rows first); new points are appended after them.
    Returns (new [capacity, n], new_mask [capacity]) with at most ``capacity`` accepted points.
    """
    d_exist = jnp.sqrt(((cand[:, None] - existing[None]) ** 2).sum(-1))  # [L, M]
    far_exist = jnp.all(jnp.where(existing_mask[None], d_exist > a, True), axis=1)

    def step(carry, i):
        new, mask, k = carry
        c = cand[i]
        d = jnp.sqrt(((new - c) ** 2).sum(-1))
        ok = cand_mask[i] & far_exist[i] & jnp.all(jnp.where(mask, d > a, True)) & (k < capacity)
        slot = jnp.minimum(k, capacity - 1)
        new = jnp.where(ok, new.at[slot].set(c), new)
        mask = jnp.where(ok, mask.at[slot].set(True), mask)
        return (new, mask, k + ok.astype(jnp.int32)), None

    if init is None:
        init = (jnp.zeros((capacity, cand.shape[1]), cand.dtype), jnp.zeros(capacity, bool))
    carry = (init[0], init[1], init[1].sum().astype(jnp.int32))
    (new, mask, _), _ = jax.lax.scan(step, carry, jnp.arange(cand.shape[0]))
    return new, mask


def replace_lowest(F_train, train_mask, n_new):
    """Algorithm 1, lines 12-13: a mask [N] of the ``n_new`` valid rows with the smallest F (ties by index)."""
    N = F_train.shape[0]
    order = jnp.argsort(jnp.where(train_mask, F_train, jnp.inf))
    rank = jnp.zeros(N, jnp.int32).at[order].set(jnp.arange(N, dtype=jnp.int32))
    return train_mask & (rank < n_new)
