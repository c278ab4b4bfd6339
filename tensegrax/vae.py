"""The paper's stochastic kinematics model (section III-A, Fig. 3, eqs. 2-8), in Flax linen.

Encoder q_phi(y, z | u) = q(y|u) q(z|u), both diagonal Gaussians; decoder p_theta(u | y, z), a diagonal
Gaussian. ``hidden`` fully connected layers sit between u and (y, z) (the paper: three) and, mirrored,
between (y, z) and u. Every sigma here is a standard deviation (the paper writes diag(sigma)).

Normalisation is part of the parameters (``params["norm"]``): u is mapped to [-1, 1] by the control
bounds, y is standardised by the statistics of the dataset the model was initialised on. The networks
see only normalised quantities; the public functions take and return physical units.
Log-likelihoods in the loss are in normalised units (a constant offset from physical units).

Shapes for a model of n controls, m task and d null dimensions (tensegrity: 40, 3, 37):
``u: [B, n] MPa``, ``y: [B, m] m``, ``z: [B, d]`` (dimensionless, prior N(0, I)).
"""
from __future__ import annotations

import dataclasses
import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from .checks import check_int

LOG2PI = math.log(2.0 * math.pi)
ACTIVATIONS = {"relu": nn.relu, "elu": nn.elu, "tanh": jnp.tanh, "swish": nn.swish, "gelu": nn.gelu}


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """Shapes and widths. ``hidden``: widths of the layers between u and (y, z) (decoder mirrored)."""

    n_u: int = 40
    n_y: int = 3
    n_z: int = 37
    hidden: tuple[int, ...] = (512, 256, 128)
    activation: str = "elu"
    sigma_min: float = 1e-3  # floor on every sigma, normalised units

    def __post_init__(self):
        for k in ("n_u", "n_y", "n_z"):
            check_int(f"VAE config: {k}", getattr(self, k))
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}; got {self.activation!r}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))


def _mlp(x, widths, act, name):
    for i, w in enumerate(widths):
        x = act(nn.Dense(w, name=f"{name}_{i}")(x))
    return x


class _Gauss(nn.Module):
    """Dense head -> (mu, sigma) with sigma = softplus(.) + sigma_min."""

    features: int
    sigma_min: float

    @nn.compact
    def __call__(self, h):
        mu = nn.Dense(self.features, name="mu")(h)
        s = nn.Dense(self.features, name="sigma", bias_init=nn.initializers.constant(-1.0))(h)
        return mu, nn.softplus(s) + self.sigma_min


class VAENet(nn.Module):
    """The two networks on normalised inputs: the parameters' structure and names. ``__call__`` only
    builds parameters (:func:`init`); the model is evaluated by :func:`encode_n` / :func:`decode_n`,
    pure functions of these parameters that give what ``encode`` / ``decode`` here give."""

    cfg: VAEConfig

    def setup(self):
        c = self.cfg
        self.act = ACTIVATIONS[c.activation]
        self.enc = [nn.Dense(w, name=f"enc_{i}") for i, w in enumerate(c.hidden)]
        self.dec = [nn.Dense(w, name=f"dec_{i}") for i, w in enumerate(reversed(c.hidden))]
        self.head_y = _Gauss(c.n_y, c.sigma_min, name="head_y")
        self.head_z = _Gauss(c.n_z, c.sigma_min, name="head_z")
        self.head_u = _Gauss(c.n_u, c.sigma_min, name="head_u")

    def encode(self, un):
        h = un
        for layer in self.enc:
            h = self.act(layer(h))
        return self.head_y(h) + self.head_z(h)

    def decode(self, yn, z):
        h = jnp.concatenate([yn, z], axis=-1)
        for layer in self.dec:
            h = self.act(layer(h))
        return self.head_u(h)

    def __call__(self, un):
        my, sy, mz, sz = self.encode(un)
        return self.decode(my, mz)


def init(cfg: VAEConfig, key: jax.Array, u_bounds, y_data, mask=None) -> dict:
    """Parameters {"net", "norm"}: network weights and the normalisation (u bounds [n] MPa, y mean/std [m] m).

    y_data: [N, m] m, the dataset the y statistics come from (rows where ``mask`` is False are ignored).
    """
    lo, hi = (np.asarray(b, np.float32) for b in u_bounds)
    y = np.asarray(y_data, np.float64)
    if lo.shape != (cfg.n_u,) or hi.shape != (cfg.n_u,) or np.any(hi <= lo):
        raise ValueError(f"u_bounds must be two [{cfg.n_u}] arrays with hi > lo")
    if y.ndim != 2 or y.shape[1] != cfg.n_y:
        raise ValueError(f"y_data must be [N, {cfg.n_y}]; got {y.shape}")
    m = np.ones(len(y), bool) if mask is None else np.asarray(mask, bool)
    if m.sum() < 2:
        raise ValueError("need at least two valid rows to normalise y")
    ym, ys = y[m].mean(0), y[m].std(0)
    if not np.all(np.isfinite(ym)) or np.any(ys <= 0):
        raise ValueError("y statistics are not finite/positive; check the dataset")
    norm = {"u_lo": jnp.asarray(lo), "u_hi": jnp.asarray(hi),
            "y_mean": jnp.asarray(ym, jnp.float32), "y_std": jnp.asarray(ys, jnp.float32)}
    return {"net": _init_net(cfg, key), "norm": norm}


@functools.partial(jax.jit, static_argnums=0)
def _init_net(cfg: VAEConfig, key: jax.Array) -> dict:
    """The network's initial weights, one compiled program a configuration: run eagerly, Flax's initialisers
    compiled each of their operations on first use (the paper preset's: 6.5 of 8.1 s on the 2-core dev box)."""
    return VAENet(cfg).init(key, jnp.zeros((1, cfg.n_u)))["params"]


def template(cfg: VAEConfig) -> dict:
    """Parameters of the right structure and shapes (values meaningless): a restore target, or what a program is
    compiled for before a model exists."""
    return init(cfg, jax.random.PRNGKey(0), (np.zeros(cfg.n_u), np.ones(cfg.n_u)),
                np.stack([np.zeros(cfg.n_y), np.ones(cfg.n_y)]))


# ------------------------------------------------------------------------------ normalisation
def norm_u(params, u):
    n = params["norm"]
    return 2.0 * (u - n["u_lo"]) / (n["u_hi"] - n["u_lo"]) - 1.0


def denorm_u(params, un, sn=None):
    n = params["norm"]
    h = 0.5 * (n["u_hi"] - n["u_lo"])
    return (un + 1.0) * h + n["u_lo"], (None if sn is None else sn * h)


def norm_y(params, y):
    n = params["norm"]
    return (y - n["y_mean"]) / n["y_std"]


def denorm_y(params, yn, sn=None):
    n = params["norm"]
    return yn * n["y_std"] + n["y_mean"], (None if sn is None else sn * n["y_std"])


# ------------------------------------------------------------------------------ public model functions
def _dense(p, x):
    return x @ p["kernel"] + p["bias"]


def _gauss_heads(heads, h, sigma_min: float):
    """The Gaussian heads on one hidden layer h as one matrix product (a launch-bound GPU step pays
    per kernel): [(mu, sigma) of each head], as :class:`_Gauss` computes them one by one."""
    W = jnp.concatenate([hd[k]["kernel"] for hd in heads for k in ("mu", "sigma")], axis=1)
    o = h @ W + jnp.concatenate([hd[k]["bias"] for hd in heads for k in ("mu", "sigma")])
    sizes = [hd[k]["bias"].shape[0] for hd in heads for k in ("mu", "sigma")]
    parts = jnp.split(o, np.cumsum(sizes)[:-1], axis=-1)
    return [(parts[2 * i], nn.softplus(parts[2 * i + 1]) + sigma_min) for i in range(len(heads))]


def encode_n(cfg, params, un):
    """Encoder on normalised u: (mu_y, sigma_y, mu_z, sigma_z), normalised units. A pure function of
    ``params["net"]``, the same as :meth:`VAENet.encode` with both heads in one matrix product."""
    net, act = params["net"], ACTIVATIONS[cfg.activation]
    h = un
    for i in range(len(cfg.hidden)):
        h = act(_dense(net[f"enc_{i}"], h))
    (my, sy), (mz, sz) = _gauss_heads([net["head_y"], net["head_z"]], h, cfg.sigma_min)
    return my, sy, mz, sz


def decode_n(cfg, params, yn, z):
    """Decoder on normalised y and z: (mu_u, sigma_u), normalised units (as :meth:`VAENet.decode`)."""
    net, act = params["net"], ACTIVATIONS[cfg.activation]
    h = jnp.concatenate([yn, z], axis=-1)
    for i in range(len(cfg.hidden)):
        h = act(_dense(net[f"dec_{i}"], h))
    return _gauss_heads([net["head_u"]], h, cfg.sigma_min)[0]


def encode(cfg, params, u):
    """u: [B, n] MPa -> (mu_y [B, m] m, sigma_y [B, m] m, mu_z [B, d], sigma_z [B, d])."""
    my, sy, mz, sz = encode_n(cfg, params, norm_u(params, u))
    my, sy = denorm_y(params, my, sy)
    return my, sy, mz, sz


def forward(cfg, params, u):
    """Forward kinematics: u [B, n] MPa -> (mu_y [B, m] m, sigma_y [B, m] m)."""
    my, sy, _, _ = encode(cfg, params, u)
    return my, sy


def inverse(cfg, params, y, z):
    """Inverse kinematics: y [B, m] m, z [B, d] -> (mu_u [B, n] MPa, sigma_u [B, n] MPa)."""
    mu, su = decode_n(cfg, params, norm_y(params, y), z)
    return denorm_u(params, mu, su)


# ------------------------------------------------------------------------------ forward projection
PROJECT_DAMPING = 1e-4  # Levenberg damping of a projection step, normalised y units squared


def project(cfg, params, u, y, steps: int, damping: float = PROJECT_DAMPING):
    """Decoded pressures moved onto the learned forward model's level set of their targets.

    u: [B, n] MPa (e.g. :func:`inverse`'s mu_u), y: [B, m] m. ``steps`` damped Gauss-Newton steps on
    mu_y(u) = y in normalised units, each the least-norm one (no component in the null space of the
    forward Jacobian, so the posture the decoder chose is kept as far as the target allows), clipped to
    the control box. Both halves of the model act: the decoder picks a posture, the forward model,
    which is the more accurate half, corrects its tip. ``steps`` = 0 returns u (the paper's decoding).
    """
    if int(steps) == 0:
        return u
    un, yn = norm_u(params, u), norm_y(params, y)
    f = lambda x: encode_n(cfg, params, x[None])[0][0]  # one row: normalised u [n] -> mu_y [m]

    def step(x, t):
        J = jax.jacrev(f)(x)  # [m, n]: m backward passes
        dx = J.T @ jnp.linalg.solve(J @ J.T + damping * jnp.eye(J.shape[0]), f(x) - t)
        return jnp.clip(x - dx, -1.0, 1.0)

    un = jax.lax.fori_loop(0, int(steps), lambda _, x: jax.vmap(step)(x, yn), un)
    return denorm_u(params, un)[0]


# ------------------------------------------------------------------------------ z* sampler (section V-B)
#: rows of a dataset encoded at once by :func:`fit_z_prior` (fewer rows: the next power of two above them)
PRIOR_CHUNK = 8192


@functools.partial(jax.jit, static_argnums=0)
def _prior_moments(cfg, params, u, w):
    """(sum w, weighted mean, sum w (mu_z - mean)(mu_z - mean)^T about that mean) of the encoder means over
    one chunk u [C, n] MPa with weights w [C] (a chunk of weight 0 gives a zero mean and scatter)."""
    _, _, mz, _ = encode(cfg, params, u)
    n = w.sum()
    mean = (w[:, None] * mz).sum(0) / jnp.maximum(n, 1e-30)
    dz = mz - mean
    return n, mean, (dz * w[:, None]).T @ dz


def fit_z_prior(cfg, params, u, mask=None):
    """Mean [d] and covariance [d, d] of the encoder means mu_z over a dataset u [N, n] MPa (masked).

    One pass of zero-weight-padded chunks of :data:`PRIOR_CHUNK`: each chunk's weight, mean and scatter about
    its own mean, combined on the host in float64 (Chan et al.'s pairwise update), so one compiled program
    serves every dataset of that size or more (the reproduction's 40,000 and 70,000 rows alike), where an
    eager encoding compiled each of its operations again for each new row count. Raises ValueError when no
    row has weight."""
    u = np.asarray(u, np.float32)
    w = np.ones(len(u), np.float32) if mask is None else np.asarray(mask, np.float32)
    if w.shape != (len(u),):
        raise ValueError(f"fit_z_prior: a mask of shape {w.shape} for {len(u)} rows")
    if not w.sum() > 0:
        raise ValueError(f"fit_z_prior: no row of the {len(u)} has weight")
    c = min(PRIOR_CHUNK, 1 << max(int(len(u)) - 1, 0).bit_length())
    pad = -len(u) % c
    u, w = np.concatenate([u, np.zeros((pad, u.shape[1]), np.float32)]), np.concatenate([w, np.zeros(pad, np.float32)])
    parts = [[np.asarray(a, np.float64) for a in _prior_moments(cfg, params, u[i:i + c], w[i:i + c])]
             for i in range(0, len(u), c)]
    n = sum(p[0] for p in parts)
    mean = sum(p[0] * p[1] for p in parts) / n
    scatter = sum(p[2] + p[0] * np.outer(p[1] - mean, p[1] - mean) for p in parts)
    return jnp.asarray(mean, jnp.float32), jnp.asarray(scatter / max(n - 1.0, 1.0), jnp.float32)


def sample_z(key, mean, cov, n: int):
    """n samples z* [n, d] from the multivariate normal N(mean, cov) fitted by :func:`fit_z_prior`."""
    d = mean.shape[0]
    L = jnp.linalg.cholesky(cov + 1e-6 * jnp.eye(d))
    return mean + jax.random.normal(key, (n, d)) @ L.T


# ------------------------------------------------------------------------------ loss (eqs. 6-8)
def gauss_logpdf(x, mu, sigma):
    """Elementwise log N(x; mu, sigma^2)."""
    return -0.5 * (((x - mu) / sigma) ** 2 + 2.0 * jnp.log(sigma) + LOG2PI)


def kl_std_normal(mu, sigma):
    """Elementwise KL(N(mu, sigma^2) || N(0, 1))."""
    return 0.5 * (mu ** 2 + sigma ** 2 - 1.0) - jnp.log(sigma)


def loss_terms(cfg, params, key, u, y, w, gamma: float):
    """The paper's objective on a weighted batch, as a loss to minimise (= -L of eq. 6); the noise of
    its samples drawn from ``key`` (y, z and u in turn). See :func:`loss_terms_eps`."""
    ky, kz, ku = jax.random.split(key, 3)
    B = u.shape[0]
    eps = jnp.concatenate([jax.random.normal(ky, (B, cfg.n_y)), jax.random.normal(kz, (B, cfg.n_z)),
                           jax.random.normal(ku, (B, cfg.n_u))], axis=-1)
    return loss_terms_eps(cfg, params, eps, u, y, w, gamma)


def loss_terms_eps(cfg, params, eps, u, y, w, gamma: float):
    """The paper's objective on a weighted batch with given standard normal noise eps [B, m + d + n].

    u: [B, n] MPa, y: [B, m] m, w: [B] row weights (0 for padding; rows are averaged with w).
    One reparameterised sample of y, z (encoder) and of u (decoder output units) per row:
      recon = E_q[log p(u*|y,z)]  (eq. 7, first term; Gaussian log-density of u* under the decoder)
      kl    = |KL(q(z|u*) || N(0, I))|  (eq. 7, summed over the d units)
      task  = log q(y*|u*)  (eq. 8)
    Returns (loss, dict(loss, recon, kl, task, kl_units [d], u_mse)).
    """
    un, yn = norm_u(params, u), norm_y(params, y)
    ey, ez, eu = jnp.split(eps, [cfg.n_y, cfg.n_y + cfg.n_z], axis=-1)
    my, sy, mz, sz = encode_n(cfg, params, un)
    ys = my + sy * ey
    zs = mz + sz * ez
    mu, su = decode_n(cfg, params, ys, zs)
    u_sample = mu + su * eu  # reparameterised output units (Fig. 3)
    recon = gauss_logpdf(un, mu, su).sum(-1)
    kl_u = kl_std_normal(mz, sz)  # [B, d]
    kl = jnp.abs(kl_u.sum(-1))
    task = gauss_logpdf(yn, my, sy).sum(-1)
    W = jnp.maximum(w.sum(), 1e-12)
    mean = lambda x: (w * x).sum() / W
    terms = {"recon": mean(recon), "kl": mean(kl), "task": mean(task),
             "kl_units": (w[:, None] * kl_u).sum(0) / W, "u_mse": mean(((u_sample - un) ** 2).mean(-1))}
    loss = -(terms["recon"] - gamma * terms["kl"] + terms["task"])
    terms["loss"] = loss
    return loss, terms
