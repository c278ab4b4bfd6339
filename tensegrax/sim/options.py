"""The MJX settle's options (:class:`MjxOptions`): how :class:`~tensegrax.sim.mjx.MjxSettler` solves, each field
documented with what it was measured to cost or gain; :meth:`MjxOptions.resolved` fills in the defaults that
depend on the model and the devices."""
from __future__ import annotations

import dataclasses

from ..checks import check_int, check_number

JACOBIAN_MODES = ("chord", "newton")
LINALG_MODES = ("auto", "lapack", "jax")
FACTOR_MODES = ("lu", "inverse", "cholesky", "direction")  # what a sample keeps of its stiffness between Jacobians
CHECK_MODES = ("state", "step")  # where the stability verdict of a converged sample is taken
STIFFNESS_MODES = ("mjx", "closed_form", "assembled")  # how Jacobians are taken
RESIDUAL_MODES = ("mjx", "closed_form")  # which residual the iterations step on


@dataclasses.dataclass(frozen=True)
class MjxOptions:
    """How :class:`~tensegrax.sim.mjx.MjxSettler` solves; None fields take defaults that depend on the model
    (contact) and the devices (:meth:`resolved`).

    jacobian_mode: "chord" (default: a sample keeps its stiffness until a step fails or contracts slower
      than ``refresh_ratio``) or "newton" (a fresh Jacobian every iteration).
    refresh_ratio: a chord step whose residual norm falls by less than this factor asks for a fresh Jacobian.
    check_stability: a converged sample counts only with a positive-definite tangent stiffness (default True).
    check_at: where that stiffness is taken. "state" (default): a fresh Jacobian at the returned state (one
      more Jacobian slot a sample, after its last step). "step": a sample whose converging step was taken
      with a Jacobian of the same iteration (every step in "newton" mode) takes that Jacobian's verdict,
      the stiffness one step before the returned state, as C MuJoCo's settle does; the others as "state".
      With ``factor="cholesky"`` the verdict comes with the factorisation; otherwise every served Jacobian
      also gets a Cholesky.
    colored: Jacobians by one forward-mode pass a colour of the structural sparsity (default) or a full jacfwd.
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
    max_halvings: a sample stops (unconverged) when its step along the Newton direction of the stiffness
      at its state has been halved this many times in a row without lowering the residual norm.
      Default 20: the step is then at most ``max_step`` x 2^-20 = 5e-8 m or rad, below float32's
      resolution of positions near 1 m, so q no longer moves and further halvings, one loop iteration
      each, only keep the batch waiting (a few such samples a batch, stuck where the closed-form
      stiffness and MJX's contact rows disagree, ran to ``max_iter``). Converging samples were seen
      with up to 15 halvings in a row (CPU, 3 x 256 random inputs). None: never stop early.
      A step refused with the stiffness taken at q asks for no new Jacobian either: q has not moved,
      so the Jacobian would be the same.
    halve_ahead: step lengths a sample tries in one iteration while it halves a refused step along the
      stiffness taken at its state (:mod:`tensegrax.sim.mjx_step`): 1 (default) one, the serial halvings; m > 1
      its scale s, s / 2, ..., s / 2^(m-1) at once, taking the largest that lowers the residual norm (the step
      the serial halvings reach, in one loop iteration instead of up to m), at m - 1 more residuals of the
      halving samples. ``iterations`` counts loop iterations, so m halvings tried at once count one. One H200,
      the fastest settler with ``shifts``, 65,536 inputs: 1.10x at m = 4 (5.0 against 6.4 iterations mean);
      m = 8 no better (BENCHMARKS).
    jac_chunk: samples per Jacobian evaluation (sequential chunks above it; only the samples that ask
      are evaluated). None (default): with the assembled or the closed-form Jacobian (XLA's temporaries
      per sample on CPU, jax 0.10.2, chunks of 64: 0.21 and 0.91 MB) 512 on an accelerator (measured
      with the closed form on one H100, B = 8,192 with contact: 3,425 converged eq/s at 512, 3,394 at
      256, 3,034 at 1,024, 859 at 8,192, where one straggler's Jacobian costs the batch's) and 64 on
      CPU (closed form: per sample 1.65 ms in chunks of 64 vs 2.85 ms in one vmap of 1,024);
      through MJX 1,024 (10.3 MB per sample by XLA's memory analysis, ~13.4 MB seen: 4,096 samples
      at once asked for 55 GB on CPU; 1,024 bounds it at ~14 GB on an 80 GB GPU).
    res_chunk: samples per residual evaluation. Each iteration evaluates MJX's residual only for the
      samples still stepping, gathered and evaluated in equal chunks of at most ``res_chunk``, as many
      chunks as there are such samples (:mod:`tensegrax.sim.mjx_chunks`), so a batch's tail of a few
      stragglers, or a draining pool, does not pay for the whole batch. A batch of at most
      ``res_chunk`` is one vmap over all of it, as without the gather. None (default): 64 on CPU,
      2,048 on an accelerator (one H100, B = 8,192 with contact: 8,321-9,029 converged eq/s at 2,048,
      8,760 at 1,024, 8,578 at 512, 7,265 at 4,096, 4,322 at 8,192, every residual each iteration).
    tail_chunks: a tail of at most 1/32 of a chunk's rows (Jacobians or residuals) is evaluated as one
      small chunk of that many rows, so the last stragglers do not pay for a whole chunk each iteration.
      It costs a second compile of the Jacobian and the residual per batch shape. None (default): True
      on an accelerator (one H100, B = 8,192: 8,046 -> 9,963 converged eq/s, 32,768: 11,374 -> 12,160;
      first call 14.5 -> 25.5 s), False on CPU (2 cores, B = 256: 1.10-1.21x a settle, first call
      23.9 -> 39.6 s, so it pays only after dozens of settles of one shape).
    relin_frac: Jacobian slots per iteration as a fraction of the local batch. 1.0: every sample
      that needs a re-linearisation gets one (the Jacobians of the askers only, in chunks of
      ``jac_chunk``). Below 1: at most ceil(relin_frac * B) of the samples that ask are re-linearised
      per iteration (longest wait first, then largest residual); the others take chord steps with
      their old stiffness and wait their turn. A sample's iterates then depend on its batch-mates
      (the queue): other batchings give the same equilibria within the tolerance, not the same bits.
      Default 0.375, measured on CPU: 4,096 random inputs in 476 s vs 1,539 s at 1.0, 99.88 % vs
      99.98 % converged (BENCHMARKS.md). With contact 1.0: the touching bends change their active
      contacts as they move and need fresh stiffness (CPU, 8 bends + 8 others: 71-103 iterations and all
      converged at 1.0; 100-150 and one stalled at 0.375).
    broyden: False (default): a sample's stiffness (``factor``) is kept until its next Jacobian slot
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
    stiffness: the Jacobians (the chord steps' stiffness and the stability check). "assembled"
      (default): the Hessian of :class:`~tensegrax.sim.statics.ClosedFormStatics`' energy element by
      element (:mod:`tensegrax.sim.stiffness`), equal to "closed_form" to float64 round-off and as close
      to it in float32 as "closed_form" to its own float64 value (tested); on CPU 443 against
      1,357 us a sample in chunks of 64, a settle of 256 random inputs with contact 1.84x faster
      (BENCHMARKS). "closed_form": 40 coloured forward-mode passes of that rest force, equal to MJX's
      derivatives within float32 round-off (tested) and 9-15x cheaper per sample on CPU; a settle of
      256 random inputs ran 5.3x faster than with "mjx" at the same iteration count (BENCHMARKS).
      "mjx": the same derivatives through MJX's pipeline. Residuals are MJX's either way. Keep
      "mjx" for checks: in float32 through MJX's pipeline the two softest (sway) eigenvalues lose
      their sign (at the reference pose under mid pressures -0.14 N/m, where C MuJoCo's float64
      finite differences give +0.34 and the closed form +0.30 / +0.33), so its stability check
      flags the standing tower as unstable.
    step_residual: the residual the iterations step on and accept steps by. "mjx" (default): MJX's.
      "closed_form": the closed-form rest force (5.9x cheaper per sample than MJX's on CPU); MJX's
      residual then decides once at the end: every sample's is evaluated at its result, and those at
      or above ``tol`` (7 % of 128 inputs on CPU: the two residuals differ by ~0.01-0.02 N of float32
      round-off with contact) iterate on MJX's residual until it is below ``tol`` (a streamed call
      takes the worst quarter of its batch that far; any beyond it are reported unconverged). Measured
      on CPU it can cost more than it saves: a sample the closed form's steps do not settle spends
      both budgets (docs/model.md), so it is off by default. One H100, Newton mode from learned starts with
      ``factor="direction"`` and ``compact=32``: 1.17x, 1.31x with ``restart=30`` (BENCHMARKS).
    factor: what a sample keeps of its stiffness K between Jacobians, each chord step solving K dx = -r
      with it. "lu": LU factors and pivots (``jax.scipy.linalg.lu_factor``), one triangular solve pair a
      step (not with ``broyden``, whose update acts on K^-1, nor ``linalg="jax"``); "inverse": K^-1
      (``jnp.linalg.inv`` or Gauss-Jordan), one matrix-vector product a step. None (default): "inverse".
      A sample takes a Jacobian in nearly every iteration. On the 2-core box, where the factorisation
      dominates, "lu" settles 256 / 1,024 random inputs with contact 1.29x / 1.38x faster; on one H200 it
      is ~3 % slower (the factorisation 0.42 against 0.94 us a sample, but the two triangular solves of
      every step cost more than that saves; BENCHMARKS). The two converge as often, but their float32 round-off
      differs, so a straggler near a contact's kink may settle with one and not the other.
      "cholesky": the Cholesky factor of K where K is positive definite, which is also the stability
      verdict (:attr:`check_at`), and K^-1 where it is not (a state away from a stable equilibrium), one
      triangular solve pair or matrix-vector product a step (not with ``broyden`` nor ``linalg="jax"``);
      slower on one H100 (21,734 against 27,400 eq/s, BENCHMARKS): each step's solve transposes the factors.
      "direction" (``jacobian_mode="newton"`` with every asker served, ``relin_frac`` 1.0): no stiffness
      at all, only the Newton step K^-1 r solved when K is taken (Cholesky, and LU for a chunk where some K
      is not positive definite; the Cholesky is also the stability verdict). Every step of a sample is
      either that one, the stiffness taken at its state this iteration, or the same step halved after a
      refusal (which leaves q and r where they were), so nothing else is needed: no inverse, no [B, n, n]
      state and no matrix-vector product over it each iteration (one H100: 1.09x with ``compact``).
    lu_gather: with ``factor="direction"``, the LU solves of a Jacobian chunk's rows whose stiffness is not
      positive definite. True: at most an eighth of the chunk's rows gathered into a batch of that many (the
      whole chunk when more are); False: the whole chunk by LU whenever one row needs it. None (default): True
      on CPU (2-core box, 512 inputs: 1.06x), False on an accelerator (one H200, 65,536 inputs: 60,999
      against 56,698 converged eq/s with it, 0.93x: cuSOLVER's batched LU of 92 x 92 matrices costs its
      panel steps, not its rows, and the gather adds a conditional a chunk; BENCHMARKS).
    shifts: with ``factor="direction"``, the step of a sample whose stiffness K is not positive definite. None
      (default): Newton's, K^-1 r by LU (:attr:`lu_gather`). A tuple of ascending tau_k > 0: the shifted step
      (K + tau d I)^-1 r, d = max |diag K|, with the smallest tau_k that makes the shifted K positive definite
      (one batched Cholesky of every rung; LU for a row none does). The verdict stays K's own. A learned start
      lies a few millimetres from its equilibrium but in an indefinite region (2-core box, 128 random inputs:
      95 % of starts have a negative eigenvalue, median -1.2, where the equilibria's softest is +0.34), and
      Newton's step there heads for the saddle of its quadratic model; the shifted one descends the energy.
      With (1e-5, 1e-3, 1e-1): 1.30x from learned starts on that box (8.1 -> 7.1 iterations mean), 1.03x on one
      H200 (65,536 inputs; 2-3 of them unconverged against none), and 1.10x more there with ``halve_ahead=4``
      (BENCHMARKS).
    shift_rows: with ``shifts``, None (default): a chunk of Jacobians with an indefinite row factorises every
      rung for all its rows; a fraction f in (0, 1]: for only its indefinite rows, gathered into a batch of
      f of the chunk's rows when at most that many are (:func:`tensegrax.sim.newton.shifted`). One H200, the
      fastest settler, 65,536 inputs from learned starts: 0.85x at 0.25 (56,064 against 65,820 converged eq/s):
      the early iterations' chunks are mostly indefinite (2-core box, 8,192 inputs: 0.75x the rung rows), and
      the gather adds a conditional a chunk (BENCHMARKS); 2-core box, 1,024 inputs: 1.12x at 0.25.
    compact: None (default) or an int C: once at most B // C samples of a batch loop of B (not a race, not
      the work queue) are still busy (stepping or waiting for their stability check), they are gathered into
      a batch of B // C rows that iterates on alone (residuals in chunks of a quarter of it), and put back
      when it is done. A batch loop otherwise runs its state of B rows (stiffness factors, residuals, masks)
      through every iteration until its slowest sample is done. It traces the loop's body a second time.
      One H200, Newton mode from learned starts, 32,768 inputs: with ``check_at="step"`` 1.30x faster at
      32 (34,014 against 26,256 converged eq/s), first call 89 against 61 s (BENCHMARKS).
    race_starts: a settle from given starts (``settle(qpos0=...)``, one batch, not a streamed call) runs every
      sample that starts away from the reference pose twice in one loop, from its start and from the
      reference pose, and the first copy to settle answers (:mod:`tensegrax.sim.mjx_passes`), so a start that
      does not settle costs no second settle and a batch of starts is never slower in loop iterations than
      the same batch from the reference pose. False: the start only. None (default): True.
    restart: None (default) or an int R: a sample settled from a given start (not the reference pose) that is
      still stepping after R iterations, or has stalled (``max_halvings``), starts again from the reference
      pose with the rest of its budget (``iterations`` counts both). A learned start that puts two struts
      into each other can leave a sample stalled on a residual plateau of tens of newtons, where the
      reference pose settles it in 8-30 iterations (2-core box, 1,024 random inputs: 8 such of 1,024, all
      8 settled from the reference pose). It replaces the race: with ``race_starts`` None it turns the race
      off, and refuses ``race_starts=True``. In a batch loop and the work queue alike. One H100, 32,768 random
      inputs from learned starts in Newton mode: at 30 every input converged (99.77 % without), 1.05x; at 20
      slower, restarting samples that were converging (BENCHMARKS).
    linalg: "lapack" (``jnp.linalg``: LAPACK on CPU, cuSOLVER on GPU), "jax" (plain-JAX Gauss-Jordan
      inverse and pivot-sign PD test) or "auto": "jax" when sharding over several CPU devices,
      where the LAPACK custom call hangs inside ``shard_map``, else "lapack".
    """

    tol: float | None = None
    max_iter: int = 150
    max_step: float = 0.05
    max_halvings: int | None = 20
    jacobian_mode: str = "chord"
    refresh_ratio: float = 0.5
    check_stability: bool = True
    check_at: str = "state"
    colored: bool = True
    jac_chunk: int | None = None
    res_chunk: int | None = None
    tail_chunks: bool | None = None
    relin_frac: float | None = None
    pool: int | None = None
    linalg: str = "auto"
    factor: str | None = None
    broyden: bool = False
    batch_sizes: tuple[int, ...] | None = None
    stiffness: str = "assembled"
    step_residual: str = "mjx"
    race_starts: bool | None = None
    compact: int | None = None
    restart: int | None = None
    lu_gather: bool | None = None
    halve_ahead: int = 1
    shifts: tuple[float, ...] | None = None
    shift_rows: float | None = None

    def __post_init__(self):
        for name, modes in (("stiffness", STIFFNESS_MODES), ("step_residual", RESIDUAL_MODES), ("linalg", LINALG_MODES),
                            ("jacobian_mode", JACOBIAN_MODES), ("check_at", CHECK_MODES)):
            if getattr(self, name) not in modes:
                raise ValueError(f"{name} must be one of {modes}; got {getattr(self, name)!r}")
        for name in ("jac_chunk", "res_chunk", "pool", "max_halvings"):
            check_int(name, getattr(self, name), none_ok=True)
        check_int("compact", self.compact, least=2, none_ok=True)
        check_int("restart", self.restart, least=1, none_ok=True)
        check_int("halve_ahead", self.halve_ahead)
        check_int("max_iter", self.max_iter)
        if self.factor is not None and self.factor not in FACTOR_MODES:
            raise ValueError(f"factor must be None or one of {FACTOR_MODES}; got {self.factor!r}")
        if self.factor in ("lu", "cholesky", "direction") and (self.broyden or self.linalg == "jax"):
            raise ValueError(f"factor={self.factor!r} needs the LAPACK path without Broyden updates (linalg 'auto' or "
                             "'lapack', broyden False); use factor='inverse' or None")
        for name in ("tail_chunks", "race_starts", "lu_gather"):
            if getattr(self, name) is not None and not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True, False or None; got {getattr(self, name)!r}")
        if self.restart is not None and self.race_starts:
            raise ValueError("restart replaces the race of starts against the reference pose; leave race_starts None "
                             "or False with restart")
        if self.shifts is not None:
            t = self.shifts
            if (not isinstance(t, (tuple, list)) or not t or any(isinstance(v, bool) or not isinstance(v, (int, float))
                                                                 or not 0 < v < float("inf") for v in t)
                    or any(b <= a for a, b in zip(t, t[1:]))):
                raise ValueError(f"shifts must be None or ascending positive numbers; got {t!r}")
            object.__setattr__(self, "shifts", tuple(float(v) for v in t))
        if self.shift_rows is not None:
            check_number("shift_rows", self.shift_rows, above=0)
            if self.shift_rows > 1 or self.shifts is None:
                raise ValueError(f"shift_rows must be None or a fraction in (0, 1] of a chunk's rows, with shifts; got "
                                 f"{self.shift_rows!r} with shifts={self.shifts!r}")
        check_number("max_step", self.max_step, above=0)
        if self.tol is not None:
            check_number("tol", self.tol, above=0)
        if not 0 < self.refresh_ratio <= 1:
            raise ValueError(f"refresh_ratio must be in (0, 1]; got {self.refresh_ratio!r}")
        if self.relin_frac is not None and not 0.0 < self.relin_frac <= 1.0:
            raise ValueError(f"relin_frac must be in (0, 1]; got {self.relin_frac}")

    def resolved(self, contact: bool, platform: str, n_devices: int) -> "MjxOptions":
        """The options with every default filled in for a model (``contact``) on ``n_devices`` of ``platform``;
        batch sizes checked against the device count, sorted and deduplicated."""
        sizes = self.batch_sizes
        if sizes is not None:
            if not sizes or any(isinstance(b, bool) or int(b) != b or b < 1 or b % n_devices for b in sizes):
                raise ValueError(f"batch_sizes must be None or positive integers that are multiples of the "
                                 f"{n_devices} devices; got {sizes!r}")
            sizes = tuple(sorted({int(b) for b in sizes}))
        on_cpu = platform == "cpu"  # measured (BENCHMARKS): small vmaps are faster per sample on a CPU's caches
        jac_chunk = self.jac_chunk or (1024 if self.stiffness == "mjx" else 64 if on_cpu else 512)
        res_chunk = self.res_chunk or (64 if on_cpu else 2048)
        linalg = self.linalg if self.linalg != "auto" else "jax" if on_cpu and n_devices > 1 else "lapack"
        if self.factor in ("lu", "cholesky", "direction") and linalg == "jax":
            raise ValueError(f"factor={self.factor!r} needs LAPACK, and linalg 'auto' means 'jax' on {n_devices} CPU "
                             "devices; use factor='inverse' or None")
        relin = float(self.relin_frac if self.relin_frac is not None else 1.0 if contact else 0.375)
        if self.factor == "direction" and (self.jacobian_mode != "newton" or relin != 1.0):
            raise ValueError(f"factor='direction' needs jacobian_mode='newton' and relin_frac 1.0 (every step on a "
                             f"fresh stiffness); got {self.jacobian_mode!r} and {relin:g}")
        if self.shifts is not None and self.factor != "direction":
            raise ValueError(f"shifts shape the steps of factor='direction'; got factor={self.factor!r}")
        return dataclasses.replace(
            self, tol=float(self.tol if self.tol is not None else 3e-2 if contact else 1e-2),
            relin_frac=relin,
            jac_chunk=int(jac_chunk), res_chunk=int(res_chunk), linalg=linalg, batch_sizes=sizes,
            factor=self.factor or "inverse",
            tail_chunks=not on_cpu if self.tail_chunks is None else self.tail_chunks,
            lu_gather=on_cpu if self.lu_gather is None else self.lu_gather,
            race_starts=self.restart is None if self.race_starts is None else self.race_starts,
            pool=None if self.pool is None else int(self.pool))
