"""MJX settle: batched static equilibria as one jit-compiled, vmapped, device-sharded Newton solve.

The same root as the C backend (:mod:`tensegrax.sim.mujoco_c`): the generalised force needed to hold
the tower at rest, ``r(q, u) = qfrc_inverse(q, v=0, a=0) - qfrc_actuator(q, u)``, evaluated by MJX
itself (kinematics, tendons, tendon springs, gravity via RNE, the soft end-stop constraints through
MJX's inverse constraint model, cylinder pulls through the actuator model, and the strut
contacts of the committed asset: MJX's capsule collision of its explicit pairs and their frictionless contact rows). Why Newton and not damped
time stepping: measured on the C backend, time stepping needs 10-20k steps of 0.5 ms (1 ms is unstable
with the cable stiffness) because the sway modes are ~10^5 times softer than the cables; Newton needs
~10.

* Coordinates: Newton works in the tangent space of qpos without the 20 strut-spin dofs (no
  stiffness): slides move additively, ball joints by a right-multiplied exponential map (the body-frame
  convention of ``mj_integratePos``), written here with a series-safe sinc so ``jax.jacfwd`` through it
  is exact at zero.
* Jacobian: forward mode (40 coloured tangent directions) of the tower's closed-form rest force
  (:mod:`tensegrax.sim.statics`, read from the same MjModel; a test holds it and its Jacobian to
  MJX's), 9-15x cheaper per sample than the same forward mode through MJX's pipeline on CPU
  (``stiffness="mjx"`` keeps that). Every residual, step acceptance and convergence verdict is
  MJX's own; the Jacobian only shapes the steps and decides stability. The first
  Jacobian of every sample is affine in the pressures at the reference pose, ``K0 + sum_c u_c K_c``,
  precomputed once, and so is the residual there (``r0 + sum_c u_c R_c``, u clamped to the control
  range as MuJoCo clamps ctrl); afterwards a chord scheme re-linearises only when a step fails or
  converges slowly.
  The re-linearisation decision is made for the whole local batch (``lax.cond`` on a scalar), so its
  cost is paid only on iterations that need it; in a large batch some sample needs one on nearly
  every iteration, so a fixed number of Jacobian slots (``relin_frac`` of the batch) serves the
  longest-waiting samples and the rest keep stepping with their old stiffness until a slot is free.
* Loop: one ``lax.while_loop`` over the local batch that stops when every sample has converged or the
  iteration budget is spent; converged samples are frozen (masks, fixed shapes). Opt-in
  (``pool=P``): a work queue of P slots per device that take the next inputs as samples finish, so
  a large batch does not run as long as its slowest member (:meth:`MjxSettler.solve_stream`).
* Globalisation: per-sample max-norm step cap and step halving when the residual does not decrease.
* Convergence: max |r| < ``tol`` (float32 floor measured at ~5e-3 N at a float64 solution, hence the
  default 1e-2 N) AND a positive-definite tangent stiffness at the returned state (Cholesky of a
  fresh Jacobian), so unstable equilibria are flagged, never returned as good. That Jacobian is
  taken inside the loop: a converged sample waits for a Jacobian slot like a stale one and is
  checked there, so the program traces the Jacobian once (a separate check after the loop was a
  second copy of the 40 JVPs: ~30 % of the settle's lowering and compile time).
* Devices: the batch axis is split over all local devices with ``jax.shard_map``; each device runs its
  own loop (no cross-device synchronisation per iteration). Batches are padded to a multiple of the
  device count with mid-range pressures and the padding is dropped from the result.
"""
from __future__ import annotations

import contextlib
import functools
import io

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from .. import assets
from .. import geometry as geo
from .common import Equilibrium, strut_clearance, strut_radius_of, tip_of, validate_pressures
from .statics import ClosedFormStatics, _quat_mul

try:  # jax >= 0.7
    _shard_map = jax.shard_map
except AttributeError:  # pragma: no cover - older jax
    from jax.experimental.shard_map import shard_map as _shard_map

# mujoco-mjx prints "Failed to import warp" (an optional backend this project does not use) on stdout,
# which would break `tensegrax ik --json` and every one-line CLI message: kept out
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx
from mujoco.mjx._src import collision_driver as _collision_driver
from mujoco.mjx._src import constraint as _constraint
from mujoco.mjx._src import inverse as _inverse
from mujoco.mjx._src import passive as _passive
from mujoco.mjx._src import smooth as _smooth


JACOBIAN_MODES = ("chord", "newton")
LINALG_MODES = ("auto", "lapack", "jax")
STIFFNESS_MODES = ("mjx", "closed_form")


@struct.dataclass
class _Const:
    """Model-derived constants traced into the solver (pytree of arrays)."""

    qpos_ref: jax.Array  # [nq]
    K0: jax.Array  # [nk, nk] tangent stiffness at the reference pose with u = 0
    Kc: jax.Array  # [nu, nk, nk] its change per MPa of each cylinder
    r0: jax.Array  # [nk] residual at the reference pose with u = 0
    Rc: jax.Array  # [nu, nk] its change per MPa of each cylinder
    ctrl_lo: jax.Array  # [nu] MPa, the clamp MuJoCo applies to ctrl
    ctrl_hi: jax.Array  # [nu] MPa


class _Layout:
    """Index maps between qpos, dofs and the reduced (spin-free) tangent space. Static numpy."""

    def __init__(self, m: mujoco.MjModel, contact_pairs: np.ndarray):
        slide_q, slide_v, ball_q, ball_v, spin = [], [], [], [], []
        for j in range(m.njnt):
            qa, va = m.jnt_qposadr[j], m.jnt_dofadr[j]
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE:
                slide_q.append(qa)
                slide_v.append(va)
            elif m.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL:
                ball_q.append(range(qa, qa + 4))
                ball_v.append(range(va, va + 3))
                spin.append(va + 2)
            else:  # pragma: no cover - the asset only has slides and balls
                raise ValueError(f"unsupported joint type {m.jnt_type[j]}")
        self.slide_q, self.slide_v = np.array(slide_q), np.array(slide_v)
        self.ball_q, self.ball_v = np.array(ball_q), np.array(ball_v)
        self.keep = np.setdiff1d(np.arange(m.nv), spin)
        self.nv, self.nk = m.nv, len(self.keep)
        # Structural sparsity of the stiffness: two dofs couple only if they move the same kinematic
        # tree (a strut and, for base struts, its slider), trees that share a tendon, or trees whose geoms can collide. A greedy distance-2 colouring of the
        # columns lets one forward-mode pass per colour recover the whole Jacobian (40 passes, not 92).
        body = m.body_rootid[m.dof_bodyid[self.keep]]
        coupled = np.eye(m.nbody, dtype=bool)
        for t in range(m.ntendon):
            adr, num = m.tendon_adr[t], m.tendon_num[t]
            bodies = {int(m.body_rootid[m.site_bodyid[m.wrap_objid[w]]]) for w in range(adr, adr + num)
                      if m.wrap_type[w] == mujoco.mjtWrap.mjWRAP_SITE}
            for a in bodies:
                for b in bodies:
                    coupled[a, b] = True
        for g1, g2 in contact_pairs:  # a contact couples the trees of two geoms that can collide
            a, b = m.body_rootid[m.geom_bodyid[g1]], m.body_rootid[m.geom_bodyid[g2]]
            coupled[a, b] = coupled[b, a] = True
        self.pattern = coupled[np.ix_(body, body)]
        self.color = _colour_columns(self.pattern)
        self.ncolor = int(self.color.max()) + 1
        self.seeds = (self.color[:, None] == np.arange(self.ncolor)[None]).astype(np.float32)  # [nk, ncolor]


def _contact_pairs(m: mujoco.MjModel) -> np.ndarray:
    """Geom pairs [C, 2] that MJX's collision checks (its own filter: contype/conaffinity, welds,
    parents, excludes); none when contact is disabled."""
    if not assets.has_contact(m):
        return np.zeros((0, 2), int)
    return np.array([(g1, g2) for g1, g2, _ in _collision_driver.geom_pairs(m)], int).reshape(-1, 2)


def _colour_columns(pattern: np.ndarray) -> np.ndarray:
    """Greedy colouring so that no row has nonzeros in two columns of one colour."""
    n = pattern.shape[1]
    color = -np.ones(n, int)
    for j in range(n):
        rows = pattern[:, j]
        used = {color[k] for k in range(j) if (pattern[rows, k]).any()}
        c = 0
        while c in used:
            c += 1
        color[j] = c
    return color


def _inv_gauss_jordan(A: jax.Array) -> jax.Array:
    """Inverse of A [n, n] by Gauss-Jordan elimination with partial pivoting, in plain JAX ops.

    Used instead of ``jnp.linalg.inv`` where the LAPACK custom call is not usable: inside
    ``shard_map`` over several forced host (CPU) devices it never returns (jax 0.10, 2 cores: the
    devices' batched LAPACK kernels run at once and deadlock XLA's thread pool, see :func:`_after`).
    Singular input gives non-finite entries, like LAPACK.
    """
    n = A.shape[-1]
    rows = jnp.arange(n)
    M = jnp.concatenate([A, jnp.eye(n, dtype=A.dtype)], axis=-1)

    def step(k, M):
        p = jnp.argmax(jnp.where(rows >= k, jnp.abs(M[:, k]), -1.0))
        rk, rp = M[k], M[p]
        M = M.at[k].set(rp).at[p].set(rk)
        row = M[k] / M[k, k]
        M = M - jnp.outer(M[:, k], row)
        return M.at[k].set(row)

    return jax.lax.fori_loop(0, n, step, M)[:, n:]


def _is_pd_elimination(A: jax.Array) -> jax.Array:
    """Whether the symmetric A [n, n] is positive definite: all pivots of unpivoted elimination > 0.

    Plain-JAX stand-in for a Cholesky (same criterion) where LAPACK is not usable (see above).
    """
    n = A.shape[-1]
    rows = jnp.arange(n)

    def step(k, c):
        M, ok = c
        piv = M[k, k]
        ok = ok & (piv > 0)
        M = M - jnp.where((rows > k)[:, None], jnp.outer(M[:, k], M[k]) / piv, 0.0)
        return M, ok

    return jax.lax.fori_loop(0, n, step, (A, jnp.bool_(True)))[1]


def _after(x: jax.Array, dep: jax.Array) -> jax.Array:
    """x, made data-dependent on dep (a zero added that XLA cannot fold: it tests dep for NaN).

    Why: jaxlib's batched LAPACK kernels on CPU (LU for ``inv``, Cholesky) split their batch over
    XLA's intra-op thread pool and block until the pieces are done, so two of them running at once
    on a pool of two workers (the 2-core CI box) each wait for a worker the other holds, forever
    (seen: a hung ``settle``, both workers in ``ParallelBatchMap`` of sgetrf and spotrf). XLA's CPU
    runtime runs data-independent ops concurrently; this makes one wait for the other.
    """
    z = jnp.sum(dep.astype(x.dtype))
    return x + jnp.where(jnp.isnan(z), z, jnp.zeros((), x.dtype))


def _exp_quat(w: jax.Array) -> jax.Array:
    """Unit quaternion exp(w/2) for rotation vectors w: [..., 3]; exact derivatives at w = 0."""
    t2 = jnp.sum(w * w, axis=-1, keepdims=True)  # theta^2
    small = t2 < 1e-6
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    c = jnp.where(small, 1.0 - t2 / 8.0 + t2 * t2 / 384.0, jnp.cos(0.5 * t))
    s = jnp.where(small, 0.5 - t2 / 48.0 + t2 * t2 / 3840.0, jnp.sin(0.5 * t) / t)  # sin(t/2)/t
    return jnp.concatenate([c, s * w], axis=-1)


def integrate(layout: "_Layout", qpos: jax.Array, dx: jax.Array) -> jax.Array:
    """qpos [nq] moved by a reduced tangent vector dx [nk] (m for slides, rad for balls): slides
    additively, balls by a right-multiplied exponential map (``mj_integratePos``'s body-frame convention)."""
    L = layout
    v = jnp.zeros(L.nv, dx.dtype).at[L.keep].set(dx)
    q = qpos.at[L.slide_q].add(v[L.slide_v])
    quat = _quat_mul(qpos[L.ball_q], _exp_quat(v[L.ball_v]))
    return q.at[L.ball_q].set(quat)


def broyden_inverse_update(H: jax.Array, dx: jax.Array, dr: jax.Array, mask: jax.Array) -> jax.Array:
    """"Good" Broyden update of inverse Jacobians H [B, n, n] from steps dx [B, n] and residual changes
    dr [B, n]: H + (dx - H dr)(dx^T H) / (dx^T H dr), so that the new H maps dr to dx (the secant
    condition). Rows with ``mask`` [B] False, or a vanishing denominator, keep their H."""
    Hdr = jnp.einsum("bij,bj->bi", H, dr)
    den = jnp.einsum("bi,bi->b", dx, Hdr)
    good = mask & (jnp.abs(den) > 1e-6 * jnp.linalg.norm(dx, axis=-1) * jnp.linalg.norm(Hdr, axis=-1))
    upd = (dx - Hdr)[:, :, None] * jnp.einsum("bi,bij->bj", dx, H)[:, None, :]
    return jnp.where(good[:, None, None], H + upd / jnp.where(good, den, 1.0)[:, None, None], H)


def put_model(m: mujoco.MjModel):
    """``mjx.put_model`` with a clear error when mujoco and mujoco-mjx are releases that don't pair.

    mujoco-mjx reads every MjModel field it knows by name; a mujoco release that renamed or dropped
    one (mujoco 4.1 beside mujoco-mjx 3.17: ``geom_solmix``) fails deep inside it with an
    AttributeError. Installing the two from the same release fixes it.
    """
    try:
        return mjx.put_model(m)
    except AttributeError as e:
        from importlib.metadata import PackageNotFoundError, version
        try:
            mjx_version = version("mujoco-mjx")
        except PackageNotFoundError:
            mjx_version = "unknown"
        raise RuntimeError(
            f"mujoco {mujoco.__version__} and mujoco-mjx {mjx_version} do not pair ({e}); install both "
            f"from one release, e.g. pip install -U 'mujoco-mjx<4.2' 'mujoco<4.2'") from e


class MjxSettler:
    """Batched static equilibria with MJX (JAX backend), jit-compiled and sharded over local devices.

    Args:
      xml: MJCF text (default: the committed asset).
      tol: converged when max |r| < tol [N or N m] (float32: keep >= ~1e-2). Default 1e-2, 3e-2 for a
        model with contact: at C MuJoCo's float64 equilibria with struts touching, MJX's float32
        residual is 0.016-0.019 N (0.001 N without contact), the stiff contact rows magnifying the
        round-off of positions; at 1e-2 such samples stall at that floor.
      max_iter: Newton iteration budget (the while loop stops earlier when the batch has converged).
        Default 150, measured on CPU: random inputs need 21 chord iterations (median; max 50 of 2,048),
        but the one-sided bends that reach the periphery, where active learning acquires its points,
        need 70-110 (C MuJoCo's full Newton: 35-46). A budget of 40 settled none of 256 points the
        paper preset's CPU run acquired; 150 settles 255 within 0.25 mm of C MuJoCo. A loop spends
        the extra iterations only while some sample still needs them.
      max_step: per-iteration cap on any tangent coordinate [m or rad].
      jac_chunk: samples per Jacobian evaluation (sequential chunks above it). None (default): with
        the closed-form Jacobian (0.52 MB of XLA temporaries per sample) 8,192 on an accelerator
        (~4.3 GB) and 64 on CPU (per sample 1.65 ms in chunks of 64 vs 2.85 ms in one vmap of 1,024);
        through MJX 1,024 (10.3 MB per sample by XLA's memory analysis, ~13.4 MB seen: 4,096 samples
        at once asked for 55 GB on CPU; 1,024 bounds it at ~14 GB on an 80 GB GPU).
      relin_frac: Jacobian slots per iteration as a fraction of the local batch. 1.0: every sample
        that needs a re-linearisation gets one (the Jacobian is evaluated for the whole batch on such
        iterations). Below 1: at most ceil(relin_frac * B) of the samples that ask are re-linearised
        per iteration (longest wait first, then largest residual); the others take chord steps with
        their old stiffness and wait their turn. A sample's iterates then depend on its batch-mates
        (the queue): other batchings give the same equilibria within the tolerance, not the same bits.
        Default 0.375, measured on CPU: 4,096 random inputs in 476 s vs 1,539 s at 1.0, 99.88 % vs
        99.98 % converged (BENCHMARKS.md). With contact 1.0: the touching bends change their active
        contacts as they move and need fresh stiffness (CPU, 8 bends + 8 others: 71-103 iterations and all
        converged at 1.0; 100-150 and one stalled at 0.375).
      broyden: False (default): a sample's stiffness inverse is kept until its next Jacobian slot
        (chord steps). True: every step also applies the "good" Broyden rank-1 update to it,
        H += (dx - H dr) (dx^T H) / (dx^T H dr) with the step dx and residual change dr, O(nk^2) per
        sample instead of a Jacobian's 40 JVPs and O(nk^3) inverse, so chord steps contract faster
        and fewer samples queue for Jacobians (the GPU run spent ~90 % of its time in them).
      pool: None (default): a call settles its whole (padded) batch in one loop, which runs until its
        slowest sample is done. An int: calls whose batch exceeds ``pool`` per device stream through
        ``pool`` slots per device instead (:meth:`solve_stream`).
      batch_sizes: the padded shapes a call compiles for. None (default): a call's batch is padded
        with mid-range pressures to the next power of two. A tuple of sizes (multiples of the device
        count): padded to the smallest size that holds it; a batch above the largest is settled in
        consecutive calls of the largest. Each new shape costs a compile (~35 s on the H100 for this
        model) while the GPU is latency-bound below a few thousand samples, so on an accelerator
        :func:`~tensegrax.sim.make_settler` uses (256, 8192): a reproduction compiles two shapes, not seven.
      stiffness: "closed_form" (default): Jacobians (the chord steps' stiffness and the stability
        check) are forward-mode derivatives of :class:`~tensegrax.sim.statics.ClosedFormStatics`'
        rest force, equal to MJX's within float32 round-off (tested) and 9-15x cheaper per sample on
        CPU; a settle of 256 random inputs ran 5.3x faster at the same iteration count (BENCHMARKS).
        "mjx": the same derivatives through MJX's pipeline. Residuals are MJX's either way. Keep
        "mjx" for checks: in float32 through MJX's pipeline the two softest (sway) eigenvalues lose
        their sign (at the reference pose under mid pressures -0.14 N/m, where C MuJoCo's float64
        finite differences give +0.34 and the closed form +0.30 / +0.33), so its stability check
        flags the standing tower as unstable.
      devices: devices to shard the batch over (default: all local devices of the default backend).
      linalg: "lapack" (``jnp.linalg``: LAPACK on CPU, cuSOLVER on GPU), "jax" (plain-JAX Gauss-Jordan
        inverse and pivot-sign PD test) or "auto": "jax" when sharding over several CPU devices,
        where the LAPACK custom call hangs inside ``shard_map``, else "lapack".
    """

    def __init__(self, xml: str | None = None, tol: float | None = None, max_iter: int = 150,
                 max_step: float = 0.05, jacobian_mode: str = "chord", refresh_ratio: float = 0.5,
                 check_stability: bool = True, colored: bool = True, jac_chunk: int | None = None,
                 relin_frac: float | None = None, pool: int | None = None, devices=None, linalg: str = "auto",
                 broyden: bool = False, batch_sizes: tuple[int, ...] | None = None, stiffness: str = "closed_form"):
        if stiffness not in STIFFNESS_MODES:
            raise ValueError(f"stiffness must be one of {STIFFNESS_MODES}; got {stiffness!r}")
        if linalg not in LINALG_MODES:
            raise ValueError(f"linalg must be one of {LINALG_MODES}; got {linalg!r}")
        if jacobian_mode not in JACOBIAN_MODES:
            raise ValueError(f"jacobian_mode must be one of {JACOBIAN_MODES}; got {jacobian_mode!r}")
        self.jacobian_mode = jacobian_mode
        self.refresh_ratio, self.check_stability = float(refresh_ratio), bool(check_stability)
        if jac_chunk is not None and (isinstance(jac_chunk, bool) or int(jac_chunk) != jac_chunk or jac_chunk < 1):
            raise ValueError(f"jac_chunk must be a positive integer or None; got {jac_chunk!r}")
        self.colored = bool(colored)
        if relin_frac is not None and not 0.0 < relin_frac <= 1.0:
            raise ValueError(f"relin_frac must be in (0, 1]; got {relin_frac}")
        self.broyden = bool(broyden)
        if pool is not None and (int(pool) != pool or pool < 1):
            raise ValueError(f"pool must be a positive integer or None; got {pool!r}")
        self.pool = None if pool is None else int(pool)
        self.xml = xml or assets.model_xml()
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        m = self.model
        self.strut_radius = strut_radius_of(m)
        self.contact = assets.has_contact(m)
        self.contact_pairs = _contact_pairs(m)
        self.relin_frac = float(relin_frac if relin_frac is not None else 1.0 if self.contact else 0.375)
        tol = tol if tol is not None else 3e-2 if self.contact else 1e-2
        self.tol, self.max_iter, self.max_step = float(tol), int(max_iter), float(max_step)
        self.layout = _Layout(m, self.contact_pairs)
        self.stiffness = stiffness
        if stiffness == "closed_form":
            self.statics  # built now: a model the closed form does not describe is refused here
        self.mx = put_model(m)
        self.site_ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"n{i:02d}") for i in range(geo.N_NODES)])
        self.cyl_ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, f"cyl{i:02d}") for i in range(geo.N_CYL)])
        self.ctrl_lo = m.actuator_ctrlrange[:, 0].copy()
        self.ctrl_hi = m.actuator_ctrlrange[:, 1].copy()
        self.u_mid = 0.5 * (self.ctrl_lo + self.ctrl_hi)
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        self.devices = list(devices) if devices is not None else jax.local_devices()
        n_dev = len(self.devices)
        if batch_sizes is not None:
            sizes = tuple(batch_sizes)
            if not sizes or any(isinstance(b, bool) or int(b) != b or b < 1 or b % n_dev for b in sizes):
                raise ValueError(f"batch_sizes must be None or positive integers that are multiples of the "
                                 f"{n_dev} devices; got {batch_sizes!r}")
            batch_sizes = tuple(sorted({int(b) for b in sizes}))
        self.batch_sizes = batch_sizes
        self.mesh = Mesh(np.array(self.devices), ("batch",))
        if jac_chunk is None:  # measured (BENCHMARKS): small vmaps are faster per sample on a CPU's caches
            on_cpu = self.devices[0].platform == "cpu"
            jac_chunk = 1024 if stiffness == "mjx" else (64 if on_cpu else 8192)
        self.jac_chunk = int(jac_chunk)
        if linalg == "auto":
            multi_cpu = len(self.devices) > 1 and self.devices[0].platform == "cpu"
            linalg = "jax" if multi_cpu else "lapack"
        self.linalg = linalg
        self._d0 = mjx.make_data(self.mx)
        qref = jnp.asarray(d.qpos, jnp.float32)
        # The reference Jacobians come from C MuJoCo's finite differences (same model, float64, same
        # tangent convention), which costs ~0.1 s instead of compiling a 41-way jacfwd.
        from .mujoco_c import MujocoSettler
        ref = MujocoSettler(xml=self.xml, nthread=1)
        assert np.array_equal(ref.keep, self.layout.keep)
        lin = {k: jnp.asarray(v, jnp.float32) for k, v in ref.reference_linearisation().items()}
        self.const = _Const(qpos_ref=qref, **lin, ctrl_lo=jnp.asarray(self.ctrl_lo, jnp.float32),
                            ctrl_hi=jnp.asarray(self.ctrl_hi, jnp.float32))
        spec = P("batch")
        per_device = lambda f: _shard_map(f, mesh=self.mesh, in_specs=spec, out_specs=spec, check_vma=False)
        self._solve_sharded = per_device(lambda u: self.solve_batch(self.const, u))
        self._solve = jax.jit(self._solve_sharded)
        self._in_sharding = NamedSharding(self.mesh, spec)
        if self.pool is not None:
            self._stream = jax.jit(per_device(lambda u: self.solve_stream(self.const, u, self.pool)))

    @functools.cached_property
    def statics(self) -> ClosedFormStatics:
        """The closed-form rest force of the model (built on first use with ``stiffness="mjx"``)."""
        return ClosedFormStatics(self.model, self.integrate, self.layout.nk,
                                 contact_pairs=self.contact_pairs)

    # ----------------------------------------------------------------------------- physics (pure)
    def integrate(self, qpos: jax.Array, dx: jax.Array) -> jax.Array:
        """qpos [nq] moved by a reduced tangent vector dx [nk] (m for slides, rad for balls)."""
        return integrate(self.layout, qpos, dx)

    def _data(self, qpos, u):
        d = self._d0
        return d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel), qacc=jnp.zeros_like(d.qacc),
                         ctrl=u.astype(d.ctrl.dtype))

    def residual_full(self, qpos: jax.Array, u: jax.Array) -> jax.Array:
        """Generalised rest force r [nv] (N, N m) at qpos [nq] under pressures u [40] MPa.

        ``mjx.inverse`` at v = 0, a = 0 minus the actuator force, restricted to the stages that
        matter at rest (kinematics, tendons, constraint rows, springs, inverse constraint forces,
        gravity via RNE, actuation): 2.5x cheaper than the whole ``mjx.inverse`` and equal to it
        (``residual_reference``; a test compares them).
        """
        mx, d = self.mx, self._data(qpos, u)
        d = _smooth.kinematics(mx, d)
        d = _smooth.com_pos(mx, d)
        d = _smooth.tendon(mx, d)
        if self.contact:  # the asset's strut capsule pairs (fixed shape; separated ones inactive)
            d = mjx.collision(mx, d)
        d = _constraint.make_constraint(mx, d)
        d = _smooth.transmission(mx, d)
        d = _passive.passive(mx, d)
        d = _inverse.inv_constraint(mx, d)
        d = _smooth.rne(mx, d)
        d = mjx.fwd_actuation(mx, d)
        return d.qfrc_bias - d.qfrc_passive - d.qfrc_constraint - d.qfrc_actuator

    def residual_reference(self, qpos: jax.Array, u: jax.Array) -> jax.Array:
        """The same residual through the whole public ``mjx.inverse`` (for checks)."""
        d = mjx.inverse(self.mx, self._data(qpos, u))
        d = mjx.fwd_actuation(self.mx, d)
        return d.qfrc_inverse - d.qfrc_actuator

    def residual(self, qpos: jax.Array, u: jax.Array) -> jax.Array:
        """Reduced residual [nk] (spin dofs dropped)."""
        return self.residual_full(qpos, u)[self.layout.keep]

    def jacobian(self, qpos: jax.Array, u: jax.Array, stiffness: str | None = None) -> jax.Array:
        """Symmetrised tangent stiffness [nk, nk] = d residual / d tangent at qpos (forward mode), of
        MJX's residual or of the closed form (``stiffness``, default the settler's)."""
        L = self.layout
        res = self.residual if (stiffness or self.stiffness) == "mjx" else self.statics.residual
        f = lambda dx: res(self.integrate(qpos, dx), u)
        x0 = jnp.zeros(L.nk, qpos.dtype)
        if self.colored:  # one JVP per colour, then scatter by the structural pattern
            JS = jax.vmap(lambda v: jax.jvp(f, (x0,), (v,))[1])(jnp.asarray(L.seeds.T, qpos.dtype))
            J = jnp.where(L.pattern, JS[L.color].T, 0.0)
        else:
            J = jax.jacfwd(f)(x0)
        return 0.5 * (J + J.T)

    def nodes(self, qpos: jax.Array):
        """Node positions [40, 3] m and cylinder lengths [40] m at qpos [nq]."""
        d = self._d0.replace(qpos=qpos)
        d = mjx.kinematics(self.mx, d)
        d = mjx.tendon(self.mx, d)
        return d.site_xpos[self.site_ids], d.ten_length[self.cyl_ids]

    # ----------------------------------------------------------------------------- solver (pure)
    def solve_batch(self, const: _Const, u: jax.Array):
        """Pure batched settle of u [B, 40] MPa on the current device(s); traceable (no checks).

        Returns (Equilibrium of jax arrays, qpos [B, nq], re-linearisation count [1]).
        Matrix products are traced at full float32 precision (no TF32 on GPUs).
        """
        with jax.default_matmul_precision("highest"):
            return self._solve_batch(const, u)

    def _jac_batched(self, q, u):
        """Jacobians [B, nk, nk], in sequential chunks of at most ``jac_chunk`` samples to bound memory.

        The chunks are equal (B split into k = ceil(B / jac_chunk) chunks, padded by < k repeated rows),
        so the Jacobian is traced once: ``lax.map``'s ``batch_size`` traces a second copy for a remainder.
        """
        f = jax.vmap(self.jacobian)
        B = q.shape[0]
        if B <= self.jac_chunk:
            return f(q, u)
        k = -(-B // self.jac_chunk)
        c = -(-B // k)
        pad = lambda a: jnp.concatenate([a, a[:k * c - B]]).reshape((k, c) + a.shape[1:])
        J = jax.lax.map(lambda a: f(*a), (pad(q), pad(u)))
        return J.reshape((k * c,) + J.shape[2:])[:B]

    def _inv(self, A: jax.Array) -> jax.Array:
        """Batched inverse [B, n, n]."""
        return jnp.linalg.inv(A) if self.linalg == "lapack" else jax.vmap(_inv_gauss_jordan)(A)

    def _is_pd(self, A: jax.Array) -> jax.Array:
        """Batched positive-definiteness [B] of symmetric A [B, n, n]."""
        if self.linalg == "lapack":
            return jnp.all(jnp.isfinite(jnp.linalg.cholesky(A)), axis=(-2, -1))
        return jax.vmap(_is_pd_elimination)(A)

    def _n_slots(self, B: int) -> int:
        return min(B, max(1, int(np.ceil(self.relin_frac * B))))

    @staticmethod
    def start_residual(const: _Const, u: jax.Array) -> jax.Array:
        """Residual [B, nk] at the reference pose under u [B, 40] MPa: affine in the (clamped)
        pressures, from C MuJoCo's float64 r0 + u.Rc, so the settle traces no residual for it."""
        return const.r0 + jnp.clip(u, const.ctrl_lo, const.ctrl_hi) @ const.Rc

    def _start(self, const: _Const, u: jax.Array):
        """Solver state of a batch u [B, 40] MPa at the reference pose."""
        B = u.shape[0]
        q = jnp.broadcast_to(const.qpos_ref, (B,) + const.qpos_ref.shape)
        # ctrl clamped as MuJoCo clamps it; the residual and the inverse tangent stiffness used for the
        # steps (the first step is exact at the reference pose) see the same pressures uc
        # (start_residual clips again for callers with raw u: a no-op on uc).
        uc = jnp.clip(u, const.ctrl_lo, const.ctrl_hi)
        r = self.start_residual(const, uc)
        Kinv = self._inv(const.K0 + jnp.einsum("bc,cij->bij", uc, const.Kc))
        # chk: the stability at q is known (from the start when no check is asked for); stable: its verdict
        return dict(q=q, r=r, rmax=jnp.max(jnp.abs(r), axis=-1), Kinv=Kinv,
                    stale=jnp.full(B, self.jacobian_mode == "newton"), scale=jnp.ones(B),
                    it=jnp.zeros(B, jnp.int32), wait=jnp.zeros(B, jnp.int32),
                    chk=jnp.full(B, not self.check_stability), stable=jnp.full(B, not self.check_stability))

    def _unchecked(self, c):
        """[B] converged samples of solver state c whose stability is not known yet."""
        return (c["rmax"] < self.tol) & ~c["chk"]

    def _iterate(self, s, u, active, n_slots, check):
        """One damped chord/Newton iteration of the samples with ``active`` [B]; the others are frozen.

        ``check`` [B] (converged, frozen samples whose stability is not known yet) take Jacobian slots
        too: their tangent stiffness at q is tested for positive definiteness (``stable``, ``chk``).
        Returns (new state, whether any sample asked for a Jacobian)."""
        B = u.shape[0]
        newton = self.jacobian_mode == "newton"
        need = (s["stale"] & active) | check
        no = jnp.zeros_like(need)

        def factor(J, mask):
            """(inverses, PD verdicts) of J; the Cholesky only on iterations where a checked sample
            (mask) holds a slot, and the inverse after it (_after: never two LAPACK kernels at once)."""
            pd = jax.lax.cond(jnp.any(mask), lambda: self._is_pd(J), lambda: jnp.zeros(J.shape[0], bool))
            return self._inv(_after(J, pd) if self.linalg == "lapack" else J), pd

        def relinearise():
            if n_slots >= B:
                J = self._jac_batched(s["q"], u)
                inv, pd = factor(J, check)
                return jnp.where(need[:, None, None], inv, s["Kinv"]), need, pd
            # first come, first served (longest wait first, then largest residual), so none starves;
            # slots beyond the needy are not written
            prio = s["wait"].astype(jnp.float32) + s["rmax"] / (1.0 + s["rmax"])
            _, idx = jax.lax.top_k(jnp.where(need, prio, -1.0), n_slots)
            J = self._jac_batched(s["q"][idx], u[idx])
            take = need[idx]
            inv, pd = factor(J, take & check[idx])
            Kinv = s["Kinv"].at[idx].set(jnp.where(take[:, None, None], inv, s["Kinv"][idx]))
            return Kinv, no.at[idx].set(take), no.at[idx].set(pd & take)

        Kinv, served, pd = jax.lax.cond(jnp.any(need), relinearise, lambda: (s["Kinv"], no, no))
        checked = served & check
        dx = -jnp.einsum("bij,bj->bi", Kinv, s["r"])
        smax = jnp.max(jnp.abs(dx), axis=-1)
        cap = jnp.minimum(1.0, self.max_step / jnp.maximum(smax, 1e-30)) * s["scale"]
        dx = jnp.where(jnp.isfinite(dx), dx, 0.0) * cap[:, None]
        q_new = jax.vmap(self.integrate)(s["q"], dx)
        r_new = jax.vmap(self.residual)(q_new, u)
        n_old = jnp.linalg.norm(s["r"], axis=-1)
        n_new = jnp.linalg.norm(r_new, axis=-1)
        finite = jnp.all(jnp.isfinite(r_new), axis=-1)
        ok = active & (n_new < n_old) & finite
        sel = lambda a, b: jnp.where(ok.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
        if self.broyden:  # the secant (dx, dr) was measured at q, also when the step is refused
            Kinv = broyden_inverse_update(Kinv, dx, r_new - s["r"], active & finite)
        q, r = sel(q_new, s["q"]), sel(r_new, s["r"])
        # Re-linearise after a failed step or a contraction slower than refresh_ratio.
        waiting = need & ~served  # its chord step with the old stiffness may still help; a failed
        stale = active & (newton | ~ok | (n_new > self.refresh_ratio * n_old) | waiting)
        # one does not halve its step: that waits for the fresh stiffness
        scale = jnp.where(active & ~ok, jnp.where(waiting, s["scale"], 0.5 * s["scale"]), 1.0)
        return dict(q=q, r=r, rmax=jnp.max(jnp.abs(r), axis=-1), Kinv=Kinv, stale=stale, scale=scale,
                    it=s["it"] + active.astype(jnp.int32),
                    wait=jnp.where(waiting, s["wait"] + 1, 0),
                    chk=s["chk"] | checked, stable=jnp.where(checked, pd, s["stable"])), jnp.any(need)

    def _result(self, q, rmax, it, stable):
        """Equilibrium of final states q [B, nq]; stable [B]: the loop's stability verdict at q."""
        nodes, cyl = jax.vmap(self.nodes)(q)
        return Equilibrium(tip=tip_of(nodes), nodes=nodes, cylinder_length=cyl,
                           converged=(rmax < self.tol) & stable, residual=rmax, iterations=it,
                           clearance=strut_clearance(nodes, self.strut_radius, xp=jnp),
                           contact_force=jax.vmap(self.contact_force)(q))

    def contact_force(self, qpos: jax.Array) -> jax.Array:
        """Largest strut-strut contact force [] N at qpos [nq] (the closed-form contact law; 0 without contact)."""
        if not self.contact:
            return jnp.zeros((), qpos.dtype)
        pos, quat, _ = self.statics.frames(qpos)
        return jnp.max(self.statics.contact_force(self.statics.gaps(pos, quat)), initial=0.0)

    def _solve_batch(self, const: _Const, u: jax.Array):
        B = u.shape[0]
        n_slots = self._n_slots(B)
        k_max = self.max_iter + -(-B // n_slots) + 1  # a guard only: the checks after the last step

        def masks(s):  # (stepping, waiting for the stability check)
            c = s["c"]
            return (c["rmax"] >= self.tol) & (s["k"] < self.max_iter), self._unchecked(c)

        def cond(s):
            active, check = masks(s)
            return (s["k"] < k_max) & (jnp.any(active) | jnp.any(check))

        def body(s):
            active, check = masks(s)
            c, asked = self._iterate(s["c"], u, active, n_slots, check)
            return dict(c=c, nj=s["nj"] + asked.astype(jnp.int32), k=s["k"] + 1)

        s = jax.lax.while_loop(cond, body, dict(c=self._start(const, u), nj=jnp.int32(0), k=jnp.int32(0)))
        c = s["c"]
        return self._result(c["q"], c["rmax"], c["it"], c["stable"]), c["q"], s["nj"][None]

    def solve_stream(self, const: _Const, U: jax.Array, pool: int):
        """Pure streamed settle of U [N, 40] MPa through ``pool`` slots (N >= pool); traceable.

        A work queue: the slots iterate together; a sample leaves its slot when it has converged or
        spent ``max_iter`` iterations, and up to ceil(pool / 8) empty slots per iteration take the
        next inputs (inverse stiffness K0 + u.Kc as in the batch path). So a batch no longer runs
        as long as its slowest sample: each iteration's residuals and Jacobians go to samples that
        still need them. Per sample the iteration is the batch path's (same budget, tolerance,
        stability check); which samples share an iteration differs, so with ``relin_frac < 1`` the
        Jacobian queue differs too. Returns (Equilibrium [N], qpos [N, nq], iterations with a
        re-linearisation [1]).
        """
        with jax.default_matmul_precision("highest"):
            return self._solve_stream(const, U, pool)

    def _solve_stream(self, const: _Const, U: jax.Array, pool: int):
        N, B = U.shape[0], int(pool)
        if N < B:
            raise ValueError(f"stream of {N} inputs is shorter than its pool of {B}")
        n_slots, n_fill = self._n_slots(B), max(1, -(-B // 8))
        q_ref = const.qpos_ref
        out = dict(q=jnp.broadcast_to(q_ref, (N,) + q_ref.shape), rmax=jnp.full(N, jnp.inf, jnp.float32),
                   it=jnp.zeros(N, jnp.int32), stable=jnp.zeros(N, bool))
        state = dict(c=self._start(const, U[:B]), idx=jnp.arange(B, dtype=jnp.int32),
                     nxt=jnp.int32(B), out=out, nj=jnp.int32(0), k=jnp.int32(0))
        # a guard only: every input needs <= max_iter iterations plus <= ceil(B / n_fill) waiting for a slot
        # and <= ceil(B / n_slots) waiting for its stability check
        k_max = (self.max_iter + -(-B // n_fill) + -(-B // n_slots) + 1) * -(-N // B)

        def write(out, c, mask, idx):
            w = jnp.where(mask, idx, N)  # out-of-range rows are dropped
            return {k: out[k].at[w].set(c[k], mode="drop") for k in out}

        def cond(s):
            return (s["k"] < k_max) & (jnp.any(s["idx"] < N) | (s["nxt"] < N))

        def body(s):
            c, idx = s["c"], s["idx"]
            live = idx < N
            u = U[jnp.minimum(idx, N - 1)]
            active = live & (c["rmax"] >= self.tol)  # a slot that spent max_iter was emptied last iteration
            c, asked = self._iterate(c, u, active, n_slots, live & self._unchecked(c))
            conv = c["rmax"] < self.tol
            done = live & ((conv & c["chk"]) | (~conv & (c["it"] >= self.max_iter)))
            out = write(s["out"], c, done, idx)
            idx = jnp.where(done, N, idx)
            # refill: the first n_fill empty slots (top_k keeps index order among ties) take the next inputs
            empty = idx >= N
            _, p = jax.lax.top_k(empty.astype(jnp.float32), n_fill)
            new = s["nxt"] + jnp.arange(n_fill, dtype=jnp.int32)
            take = empty[p] & (new < N)
            newc = jnp.minimum(new, N - 1)

            def fill():
                fresh = self._start(const, U[newc])
                put = lambda a, b: a.at[p].set(jnp.where(take.reshape((-1,) + (1,) * (a.ndim - 1)), b, a[p]))
                return {k: put(c[k], fresh[k]) for k in c}

            c = jax.lax.cond(jnp.any(take), fill, lambda: c)
            idx = idx.at[p].set(jnp.where(take, new, idx[p]))
            return dict(c=c, idx=idx, nxt=s["nxt"] + jnp.sum(take, dtype=jnp.int32), out=out,
                        nj=s["nj"] + asked.astype(jnp.int32), k=s["k"] + 1)

        s = jax.lax.while_loop(cond, body, state)
        out = write(s["out"], s["c"], s["idx"] < N, s["idx"])  # only if the guard stopped the loop
        return self._result(out["q"], out["rmax"], out["it"], out["stable"]), out["q"], s["nj"][None]

    def replicate(self, tree):
        """Place a pytree replicated on the settler's mesh, as a compiled round that traces
        :meth:`measure_fn` returns it (so the round's next call sees the same input shardings and
        does not compile again)."""
        return jax.device_put(tree, NamedSharding(self.mesh, P()))

    def measure_fn(self):
        """A pure, traceable robot: ``f(u [S, 40] MPa) -> (tip [S, 3] m, converged [S])``.

        Sharded over the settler's devices (S must be a multiple of their count); no input checks
        (traced callers keep u inside the control box themselves). Active learning traces it into
        its compiled round.
        """
        n = len(self.devices)

        def f(u):
            if u.shape[0] % n:
                raise ValueError(f"batch {u.shape[0]} is not a multiple of the {n} devices")
            eq, _, _ = self._solve_sharded(u.astype(jnp.float32))
            return eq.tip, eq.converged

        return f

    # ----------------------------------------------------------------------------- public API
    def streams(self, padded_batch: int) -> bool:
        """Whether a call with this padded batch goes through the work queue (more than ``pool`` per device)."""
        return self.pool is not None and padded_batch // len(self.devices) > self.pool

    def padded_size(self, B: int) -> int:
        """The batch a call of B inputs is padded to (B at most the largest of ``batch_sizes``)."""
        if self.batch_sizes is not None:
            return next(b for b in self.batch_sizes if b >= B)
        n = len(self.devices)
        return -(-max(int(2 ** np.ceil(np.log2(max(B, 1)))), n) // n) * n

    def settle(self, u, clip: bool = False, return_qpos: bool = False):
        """Settle pressures u: [B, 40] MPa from the reference pose. Returns :class:`Equilibrium` (numpy);
        with ``return_qpos`` also the equilibrium qpos [B, nq].

        Validates u (shape, NaN, range; see :func:`validate_pressures`) before anything is compiled.
        Batches above the largest of ``batch_sizes`` are settled that many at a time.
        """
        u = validate_pressures(u, self.ctrl_lo, self.ctrl_hi, clip=clip)
        cap = self.batch_sizes[-1] if self.batch_sizes is not None else u.shape[0]
        parts = [self._settle_part(u[i:i + cap]) for i in range(0, u.shape[0], cap)]
        self.last_jacobians = sum(p[2] for p in parts)  # re-linearisations per device in the last call
        eq = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *(p[0] for p in parts))
        eq = eq.replace(tip=eq.tip.astype(float), nodes=eq.nodes.astype(float),
                        cylinder_length=eq.cylinder_length.astype(float), residual=eq.residual.astype(float))
        if return_qpos:
            return eq, np.concatenate([p[1] for p in parts]).astype(float)
        return eq

    def _settle_part(self, u: np.ndarray):
        """One compiled call on validated u [B, 40]: (Equilibrium, qpos [B, nq], Jacobians per device)."""
        B = u.shape[0]
        # Padding rows are mid-range pressures; a stream of odd batch sizes compiles a few shapes.
        pad = self.padded_size(B) - B
        if pad:
            u = np.concatenate([u, np.broadcast_to(self.u_mid, (pad, u.shape[1]))])
        uj = jax.device_put(jnp.asarray(u, jnp.float32), self._in_sharding)
        eq, q, nj = (self._stream if self.streams(u.shape[0]) else self._solve)(uj)
        eq = jax.tree_util.tree_map(lambda a: np.asarray(a)[:B], eq)
        return eq, np.asarray(q)[:B], np.asarray(nj)
