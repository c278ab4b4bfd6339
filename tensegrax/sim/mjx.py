"""MJX settle: batched static equilibria as one jit-compiled, vmapped, device-sharded Newton solve.

The same root as the C backend (:mod:`tensegrax.sim.mujoco_c`): the generalised force needed to hold the
tower at rest, ``r(q, u) = qfrc_inverse(q, v=0, a=0) - qfrc_actuator(q, u)``, evaluated by MJX itself
(kinematics, tendons, tendon springs, gravity via RNE, the soft end-stop constraints through MJX's inverse
constraint model, cylinder pulls through the actuator model, and the strut contacts of the committed
asset: MJX's capsule collision of its explicit pairs and their frictionless contact rows). Why Newton and
not damped time stepping: measured on the C backend, time stepping needs 10-20k steps of 0.5 ms (1 ms is
unstable with the cable stiffness) because the sway modes are ~10^5 times softer than the cables; Newton
needs ~10.

* Coordinates: Newton works in the tangent space of qpos without the 20 strut-spin dofs (no stiffness):
  slides move additively, ball joints by a right-multiplied exponential map (the body-frame convention of
  ``mj_integratePos``), written here with a series-safe sinc so ``jax.jacfwd`` through it is exact at zero.
* Jacobian: the Hessian of the tower's closed-form energy (:mod:`tensegrax.sim.statics`, read from the same
  MjModel; a test holds its rest force and Jacobian to MJX's), assembled element by element
  (:mod:`tensegrax.sim.stiffness`: 5 forward-mode passes of the struts' point kinematics and a 3 x 3 or
  12 x 12 block a tendon or contact pair). It equals the 40 coloured forward-mode passes of the closed
  form's rest force (``stiffness="closed_form"``) to float64 round-off at 3.1x less CPU time a sample,
  and those were 9-15x cheaper than the same passes through MJX's pipeline (``stiffness="mjx"``).
  Every residual, step acceptance and convergence verdict is MJX's own; the Jacobian only shapes the
  steps and decides stability. The first Jacobian of every sample is affine in the pressures
  at the reference pose, ``K0 + sum_c u_c K_c``, precomputed once, and so is the residual there
  (``r0 + sum_c u_c R_c``, u clamped to the control range as MuJoCo clamps ctrl); afterwards a chord
  scheme re-linearises only when a step fails or converges slowly. Only the samples that ask get a
  Jacobian: they are gathered (longest wait first) and evaluated in chunks of ``jac_chunk``, as many
  chunks as there are askers (a ``lax.while_loop``), so an iteration where one straggler asks pays for one
  chunk, not for the batch. ``relin_frac`` < 1 caps the askers served per iteration (Jacobian slots); the
  rest keep stepping with their old stiffness until a slot is free.
* Starts: the reference pose, or per sample a given pose (``settle(qpos0=...)``, a warm start from a nearby
  equilibrium, :mod:`tensegrax.sim.warm`), which begins with MJX's residual there and a Jacobian slot; by
  default each such sample races a twin from the reference pose in the same loop (:mod:`tensegrax.sim.mjx_passes`).
* Loop: one ``lax.while_loop`` over the local batch that stops when every sample has converged or the
  iteration budget is spent; converged samples are frozen (masks, fixed shapes). Opt-in (``pool=P``): a
  work queue of P slots per device that take the next inputs as samples finish, so a large batch does not
  run as long as its slowest member (:meth:`MjxSettler.solve_stream`); or (``compact=C``) the batch loop's last
  B // C busy samples gathered into a batch of their own (:meth:`MjxSettler._loop`).
* Globalisation: per-sample max-norm step cap and step halving when the residual does not decrease.
* Convergence: max |r| < ``tol`` (float32 floor measured at ~5e-3 N at a float64 solution, hence the
  default 1e-2 N) AND a positive-definite tangent stiffness at the returned state (Cholesky of a fresh
  Jacobian), so unstable equilibria are flagged, never returned as good. That Jacobian is taken inside the
  loop: a converged sample waits for a Jacobian slot like a stale one and is checked there, so the program
  traces the Jacobian once (a separate check after the loop was a second copy of the 40 JVPs: ~30 % of the
  settle's lowering and compile time). With ``check_at="step"`` a sample converging on a step taken with
  that iteration's Jacobian takes that Jacobian's verdict instead, as C MuJoCo does.
* Devices: the batch axis is split over all local devices with ``jax.shard_map``; each device runs its own
  loop (no cross-device synchronisation per iteration). Batches are padded to a multiple of the device
  count with mid-range pressures and the padding is dropped from the result.
"""
from __future__ import annotations

import dataclasses
import hashlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from .. import assets
from ..jaxcache import Stored
from .common import Equilibrium, bad_starts, strut_clearance, tip_of, validate_pressures, validate_starts
from .mjx_chunks import chunks
from .mjx_physics import MjxPhysics
from .mjx_passes import loop, race, restart, verify
from .mjx_step import iterate
from .mjx_stream import work_queue
from .newton import Const, cholesky_verdict, factorise, is_pd_elimination, no_factor, solve_factor
from .options import MjxOptions

try:  # jax >= 0.7
    _shard_map = jax.shard_map
except AttributeError:  # pragma: no cover - older jax
    from jax.experimental.shard_map import shard_map as _shard_map


class MjxSettler(MjxPhysics):
    """Batched static equilibria with MJX (JAX backend), jit-compiled and sharded over local devices.

    Args:
      xml: MJCF text (default: the committed asset).
      options: :class:`~tensegrax.sim.options.MjxOptions` (tolerance, iteration budget, Jacobian slots,
        pool, linear algebra, batch shapes, stiffness; each documented there); keyword arguments of the
        same names replace single fields (``MjxSettler(pool=8192)``). ``self.options`` holds them resolved.
      devices: devices to shard the batch over (default: all local devices of the default backend).
    """

    def __init__(self, xml: str | None = None, options: MjxOptions | None = None, devices=None, **overrides):
        opts = dataclasses.replace(options or MjxOptions(), **overrides)  # validated here, before any model is built
        super().__init__(xml or assets.model_xml(), stiffness=opts.stiffness, colored=opts.colored)
        m = self.model
        self.devices = list(devices) if devices is not None else jax.local_devices()
        self.options = opts.resolved(self.contact, self.devices[0].platform, len(self.devices))
        for f in dataclasses.fields(self.options):  # the solver reads them as attributes (self.tol, ...)
            setattr(self, f.name, getattr(self.options, f.name))
        self.ctrl_lo = m.actuator_ctrlrange[:, 0].copy()
        self.ctrl_hi = m.actuator_ctrlrange[:, 1].copy()
        self.u_mid = 0.5 * (self.ctrl_lo + self.ctrl_hi)
        self.mesh = Mesh(np.array(self.devices), ("batch",))
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        # The reference Jacobians come from C MuJoCo's finite differences (same model, float64, same
        # tangent convention), which costs ~0.1 s instead of compiling a 41-way jacfwd.
        from .mujoco_c import MujocoSettler
        ref = MujocoSettler(xml=self.xml, nthread=1)
        assert np.array_equal(ref.keep, self.layout.keep)
        lin = {k: jnp.asarray(v, jnp.float32) for k, v in ref.reference_linearisation().items()}
        self.const = Const(qpos_ref=jnp.asarray(d.qpos, jnp.float32), **lin,
                           ctrl_lo=jnp.asarray(self.ctrl_lo, jnp.float32), ctrl_hi=jnp.asarray(self.ctrl_hi, jnp.float32))
        self.qpos_ref = d.qpos.copy()
        self._step_residual = self.residual if self.step_residual == "mjx" else self.statics.residual
        spec = P("batch")
        per_device = lambda f, n=1: _shard_map(f, mesh=self.mesh, in_specs=(spec,) * n, out_specs=spec,
                                               check_vma=False)
        self._solve_sharded = per_device(lambda u: self.solve_batch(self.const, u))
        self._solve = jax.jit(self._solve_sharded)
        # warm starts (settle's qpos0): programs of their own, compiled on first use
        self._solve_from = jax.jit(per_device(lambda u, q0: self.solve_batch(self.const, u, q0), 2))
        self._in_sharding = NamedSharding(self.mesh, spec)
        self._stored = {}  # (padded batch, starts, streamed): jaxcache.Stored
        if self.pool is not None:
            self._stream = jax.jit(per_device(lambda u: self.solve_stream(self.const, u, self.pool)))
            self._stream_from = jax.jit(per_device(lambda u, q0: self.solve_stream(self.const, u, self.pool, q0), 2))

    # ----------------------------------------------------------------------------- solver (pure)
    def solve_batch(self, const: Const, u: jax.Array, q0: jax.Array | None = None):
        """Pure batched settle of u [B, 40] MPa on the current device(s) from the reference pose, or from
        starts q0 [B, nq] (see :meth:`_start`); traceable (no checks).

        Returns (Equilibrium of jax arrays, qpos [B, nq], re-linearisation count [1]).
        Matrix products are traced at full float32 precision (no TF32 on GPUs).
        """
        with jax.default_matmul_precision("highest"):
            return self._solve_batch(const, u, q0)

    def _jac_batched(self, q, u, stiffness: str | None = None):
        """Jacobians [B, nk, nk], in sequential chunks of at most ``jac_chunk`` samples to bound memory
        (``stiffness``: as :meth:`jacobian`, default the settler's).

        The chunks are equal (B split into k = ceil(B / jac_chunk) chunks, padded by < k repeated rows),
        so the Jacobian is traced once: ``lax.map``'s ``batch_size`` traces a second copy for a remainder.
        """
        f = jax.vmap(lambda a, b: self.jacobian(a, b, stiffness))
        B = q.shape[0]
        if B <= self.jac_chunk:
            return f(q, u)
        k, c = chunks(B, self.jac_chunk)
        pad = lambda a: jnp.concatenate([a, a[:k * c - B]]).reshape((k, c) + a.shape[1:])
        J = jax.lax.map(lambda a: f(*a), (pad(q), pad(u)))
        return J.reshape((k * c,) + J.shape[2:])[:B]

    def _factor(self, A: jax.Array):
        """What the chord steps keep of stiffnesses A [B, n, n] (``factor``; :func:`newton.factorise`)."""
        return factorise(A, self.factor, self.linalg)

    def _chord(self, Kf, r: jax.Array) -> jax.Array:
        """K^-1 r [B, n] from the kept factorisations Kf of :meth:`_factor`."""
        return solve_factor(Kf, r, self.factor)

    def _is_pd(self, A: jax.Array) -> jax.Array:
        """Batched positive-definiteness [B] of symmetric A [B, n, n]."""
        if self.linalg == "lapack":
            return cholesky_verdict(A)[1]
        return jax.vmap(is_pd_elimination)(A)

    def _n_slots(self, B: int) -> int:
        return min(B, max(1, int(np.ceil(self.relin_frac * B))))

    @staticmethod
    def start_residual(const: Const, u: jax.Array) -> jax.Array:
        """Residual [B, nk] at the reference pose under u [B, 40] MPa: affine in the (clamped)
        pressures, from C MuJoCo's float64 r0 + u.Rc, so the settle traces no residual for it."""
        return const.r0 + jnp.clip(u, const.ctrl_lo, const.ctrl_hi) @ const.Rc

    def _start(self, const: Const, u: jax.Array, q0: jax.Array | None = None):
        """Solver state of a batch u [B, 40] MPa at the reference pose, or at starts q0 [B, nq]
        (:meth:`_start_at`). Pressures are clamped as MuJoCo clamps ctrl, so the residual and the first
        stiffness see the same uc."""
        B = u.shape[0]
        uc = jnp.clip(u, const.ctrl_lo, const.ctrl_hi)
        r = self.start_residual(const, uc)
        stale = jnp.full(B, self.jacobian_mode == "newton")
        # Kf: the kept stiffness factorisation (_factor); fresh: Kf is the stiffness at q (the reference
        # pose's is exact); chk: the stability at q is known (from the start when no check is asked for);
        # stable: its verdict
        c = dict(q=jnp.broadcast_to(const.qpos_ref, (B,) + const.qpos_ref.shape), r=r, rmax=jnp.max(jnp.abs(r), axis=-1),
                 Kf=no_factor(B, self.layout.nk, r.dtype, "direction") if self.factor == "direction" else
                 self._factor(const.K0 + jnp.einsum("bc,cij->bij", uc, const.Kc)), stale=stale, fresh=~stale,
                 scale=jnp.ones(B), it=jnp.zeros(B, jnp.int32), wait=jnp.zeros(B, jnp.int32),
                 chk=jnp.full(B, not self.check_stability), stable=jnp.full(B, not self.check_stability),
                 warm=jnp.zeros(B, bool))  # warm: started away from the reference pose, may restart there
        return c if q0 is None else self._start_at(c, const, u, q0)

    def _start_at(self, c, const: Const, u: jax.Array, q0: jax.Array):
        """Solver state c at the reference pose (:meth:`_start`) moved to starts q0 [B, nq]: a sample whose
        start is not the reference pose (a warm start) begins with MJX's residual there and asks for a
        Jacobian in its first iteration (it queues for a slot like any stale sample)."""
        warm = jnp.any(q0 != const.qpos_ref, axis=-1)
        q = jnp.where(warm[:, None], q0, c["q"])
        r = jnp.where(warm[:, None], jax.vmap(self._step_residual)(q, u), c["r"])
        stale = c["stale"] | warm
        return {**c, "q": q, "r": r, "rmax": jnp.max(jnp.abs(r), axis=-1), "stale": stale, "fresh": ~stale,
                "warm": warm & (self.restart is not None)}

    def _unchecked(self, c):
        """[B] converged samples of solver state c whose stability is not known yet."""
        return (c["rmax"] < self.tol) & ~c["chk"]

    def _settled(self, c):
        """[B] samples of solver state c that are done: converged with a positive-definite stiffness."""
        return (c["rmax"] < self.tol) & c["chk"] & c["stable"]

    def _stalled(self, c):
        """[B] samples of solver state c that have stalled: their step along the Newton direction of the
        stiffness at q was halved ``max_halvings`` times in a row without lowering the residual."""
        if self.max_halvings is None:
            return jnp.zeros_like(c["fresh"])
        return c["fresh"] & (c["scale"] <= 2.0 ** -self.max_halvings)

    def _stepping(self, c):
        """[B] samples of solver state c that take steps: not converged and not stalled."""
        return (c["rmax"] >= self.tol) & ~self._stalled(c)

    def _iterate(self, s, u, active, n_slots, check, resid, res_chunk=None):
        """One damped chord/Newton iteration of the samples with ``active`` [B] (:func:`mjx_step.iterate`);
        returns (new state, whether any sample asked for a Jacobian)."""
        return iterate(self, s, u, active, n_slots, check, resid, res_chunk)

    def _result(self, q, rmax, it, stable):
        """Equilibrium of final states q [B, nq]; stable [B]: the loop's stability verdict at q."""
        nodes, cyl = jax.vmap(self.nodes)(q)
        return Equilibrium(tip=tip_of(nodes), nodes=nodes, cylinder_length=cyl,
                           converged=(rmax < self.tol) & stable, residual=rmax, iterations=it,
                           clearance=strut_clearance(nodes, self.strut_radius, xp=jnp),
                           contact_force=jax.vmap(self.contact_force)(q))

    def _loop(self, u: jax.Array, c, resid, idle=None, after_step=None):
        """Iterate solver state c of pressures u [B] on ``resid`` until every sample has converged (and its
        stability is known) or spent ``max_iter``, compacting the tail with ``compact``
        (:func:`mjx_passes.loop`); returns (state, iterations with a re-linearisation). ``idle(c)`` [B]:
        samples that neither step nor take a stability check this iteration; ``after_step(c, u)``: applied
        after every iteration (:func:`mjx_passes.restart`)."""
        return loop(self, u, c, resid, idle, after_step)

    def _solve_batch(self, const: Const, u: jax.Array, q0: jax.Array | None):
        if q0 is not None and self.race_starts:
            c, nj = race(self, const, u, q0, self._step_residual)
        else:
            c, nj = self._loop(u, self._start(const, u, q0), self._step_residual,
                               after_step=lambda c, u: restart(self, const, c, u))
        out = {k: c[k] for k in ("q", "rmax", "it", "stable")}
        if self.step_residual == "closed_form":  # MJX's residual decides, for every sample of the batch
            out, nj2 = verify(self, u, out, c["Kf"], u.shape[0])
            nj = nj + nj2
        return self._result(out["q"], out["rmax"], out["it"], out["stable"]), out["q"], nj[None]

    def solve_stream(self, const: Const, U: jax.Array, pool: int, Q0: jax.Array | None = None):
        """Pure streamed settle of U [N, 40] MPa (from starts Q0 [N, nq] if given, as :meth:`solve_batch`)
        through ``pool`` slots (N >= pool; :mod:`tensegrax.sim.mjx_stream`); traceable.

        Per sample the iteration is the batch path's (same budget, tolerance, stability check); which
        samples share an iteration differs, so with ``relin_frac < 1`` the Jacobian queue differs too.
        Returns (Equilibrium [N], qpos [N, nq], iterations with a re-linearisation [1]).
        """
        with jax.default_matmul_precision("highest"):
            out, nj = work_queue(self, const, U, pool, Q0, self._step_residual)
            if self.step_residual == "closed_form":  # MJX decides; the worst quarter may iterate on
                out, nj2 = verify(self, U, out, None, -(-U.shape[0] // 4))
                nj = nj + nj2
            return self._result(out["q"], out["rmax"], out["it"], out["stable"]), out["q"], nj[None]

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

    def races(self, B: int) -> bool:
        """Whether a settle of B inputs from starts races them against the reference pose (``race_starts``;
        a streamed call does not)."""
        return bool(self.race_starts) and not self.streams(self.padded_size(min(int(B), self._cap(int(B)))))

    def padded_size(self, B: int) -> int:
        """The batch a call of B inputs is padded to (B at most the largest of ``batch_sizes``)."""
        if self.batch_sizes is not None:
            return next(b for b in self.batch_sizes if b >= B)
        n = len(self.devices)
        return -(-max(int(2 ** np.ceil(np.log2(max(B, 1)))), n) // n) * n

    def precompile(self, B: int, starts: bool = False) -> None:
        """Compile, without running, the program a :meth:`settle` of B inputs runs (its first part above the largest
        of ``batch_sizes``), with ``starts`` the one from given starts (``qpos0``), so that call starts at once."""
        n = self.padded_size(min(int(B), self._cap(int(B))))
        prog = self._program(n, starts)
        prog.lower(*prog.specs).compile()

    def _cap(self, B: int) -> int:
        """The most inputs one compiled call settles (a call of B above it goes in parts)."""
        return self.batch_sizes[-1] if self.batch_sizes is not None else B

    def _program(self, padded: int, starts: bool):
        """The jitted settle a call of ``padded`` inputs runs: streamed or one batch, from given starts or not;
        its traced program kept on disk where XLA's persistent cache is in use (:class:`jaxcache.Stored`)."""
        stream = self.streams(padded)
        key = (padded, starts, stream)
        if key not in self._stored:
            fn = (self._stream_from if starts else self._stream) if stream else self._solve_from if starts else self._solve
            spec = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32, sharding=self._in_sharding)
            specs = (spec(padded, self.model.nu),) + ((spec(padded, self.model.nq),) if starts else ())
            what = {"xml": hashlib.sha256(self.xml.encode()).hexdigest(), "options": repr(self.options),
                    "devices": [str(d) for d in self.devices], "starts": starts, "stream": stream}
            self._stored[key] = Stored(fn, specs, "mjx-settle", what)
        return self._stored[key]

    def settle(self, u, clip: bool = False, return_qpos: bool = False, qpos0=None):
        """Settle pressures u: [B, 40] MPa. Returns :class:`Equilibrium` (numpy); with ``return_qpos``
        also the equilibrium qpos [B, nq].

        qpos0: the start, [nq] for every sample or [B, nq] one a sample (a warm start from a nearby
        equilibrium; rows equal to the reference pose start there as without it); default the reference
        pose. A JAX array stays on its device (starts predicted there, :func:`tensegrax.sim.starts.predict_starts`,
        are not copied to the host and back). Calls with starts run programs of their own (one more compile each shape).

        Validates u (shape, NaN, range; see :func:`validate_pressures`) and the starts before anything is compiled.
        Batches above the largest of ``batch_sizes`` are settled that many at a time.
        """
        u = validate_pressures(u, self.ctrl_lo, self.ctrl_hi, clip=clip)
        q0 = None if qpos0 is None else self._starts(qpos0, len(u))
        cap = self._cap(u.shape[0])
        parts = [self._settle_part(u[i:i + cap], None if q0 is None else q0[i:i + cap], return_qpos)
                 for i in range(0, u.shape[0], cap)]
        self.last_jacobians = sum(p[2] for p in parts)  # re-linearisations per device in the last call
        eq = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *(p[0] for p in parts))
        eq = eq.replace(tip=eq.tip.astype(float), nodes=eq.nodes.astype(float),
                        cylinder_length=eq.cylinder_length.astype(float), residual=eq.residual.astype(float))
        if return_qpos:
            return eq, np.concatenate([p[1] for p in parts]).astype(float)
        return eq

    def _starts(self, qpos0, B: int):
        """Validated starts [B, nq] float32 (:func:`validate_starts`): a JAX array checked on its device."""
        nq = self.model.nq
        if not isinstance(qpos0, jax.Array):
            return validate_starts(qpos0, B, nq, np.float32)
        if qpos0.shape not in ((nq,), (B, nq)) or qpos0.dtype.kind not in "biuf" \
                or not bool(jnp.all(jnp.isfinite(qpos0))):
            raise bad_starts(qpos0.shape, B, nq)
        return jnp.broadcast_to(qpos0.astype(jnp.float32), (B, nq))

    def _settle_part(self, u: np.ndarray, q0, with_q: bool = True):
        """One compiled call on validated u [B, 40] (and starts q0 [B, nq], numpy or JAX): (Equilibrium,
        qpos [B, nq] or None without ``with_q``, Jacobians per device), fetched from the devices at once."""
        B = u.shape[0]
        # Padding rows are mid-range pressures from the reference pose; a stream of odd batch sizes
        # compiles a few shapes.
        pad = self.padded_size(B) - B
        if pad:
            u = np.concatenate([u, np.broadcast_to(self.u_mid, (pad, u.shape[1]))])
        put = lambda a: jax.device_put(a.astype(np.float32), self._in_sharding)
        if q0 is None:
            eq, q, nj = self._program(u.shape[0], False)(put(u))
        else:
            if pad:
                xp = jnp if isinstance(q0, jax.Array) else np
                q0 = xp.concatenate([q0, xp.broadcast_to(xp.asarray(self.qpos_ref, q0.dtype), (pad, q0.shape[1]))])
            eq, q, nj = self._program(u.shape[0], True)(put(u), put(q0))
        eq, q, nj = jax.device_get((eq, q if with_q else None, nj))  # the copies run together
        return jax.tree_util.tree_map(lambda a: a[:B], eq), None if q is None else q[:B], nj
