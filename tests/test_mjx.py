"""MJX settle: MJX's own residual, its Jacobian, agreement with C MuJoCo, compile-once, sharding."""
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from tensegrax import robot
from tensegrax.sim import make_settler, resolve_backend
from tensegrax.sim import mjx_chunks
from tensegrax.sim.mjx import MjxSettler


@pytest.fixture(scope="session")
def mjx_settler():
    from tensegrax.sim.mjx import MjxSettler

    return MjxSettler()


@pytest.fixture(scope="session")
def agree_inputs():
    return robot.sample_uniform(np.random.default_rng(64), 64)


@pytest.fixture(scope="session")
def mjx_batch(mjx_settler, agree_inputs):
    return mjx_settler.settle(agree_inputs, return_qpos=True)


@pytest.fixture(scope="session")
def mjx_free():
    """The contact-free model's MJX settler: residuals and Jacobians at perturbed poses, where the stiff
    strut contacts of the committed asset would swamp float32 comparisons (the contact law has its own)."""
    from tensegrax import assets
    from tensegrax.sim.mjx import MjxSettler

    return MjxSettler(xml=assets.without_strut_contact(assets.model_xml()))


@pytest.fixture(scope="session")
def mjx_jacobian(mjx_settler):
    """The coloured Jacobian through MJX's pipeline, jitted once for [nq], [40] inputs."""
    return jax.jit(lambda q, u: mjx_settler.jacobian(q, u, "mjx"))


def _perturbed(s, B=8, seed=0):
    rng = np.random.default_rng(seed)
    q = jnp.broadcast_to(s.const.qpos_ref, (B,) + s.const.qpos_ref.shape)
    q = jax.vmap(s.integrate)(q, jnp.asarray(0.01 * rng.normal(size=(B, s.layout.nk)), jnp.float32))
    u = jnp.asarray(robot.sample_uniform(rng, B), jnp.float32)
    return q, u


@pytest.mark.slow
def test_residual_is_mjx_inverse_and_matches_c(mjx_free, free_settler):
    s, settler = mjx_free, free_settler
    q, u = _perturbed(s)
    lean = jax.jit(jax.vmap(s.residual_full))(q, u)
    full = jax.jit(jax.vmap(s.residual_reference))(q, u)
    np.testing.assert_allclose(np.asarray(lean), np.asarray(full), rtol=0, atol=1e-3)
    d = mujoco.MjData(settler.model)
    for i in range(2):
        d.qpos[:] = np.asarray(q[i], float)
        d.ctrl[:] = np.asarray(u[i], float)
        rc = settler.residual(d)
        scale = np.abs(rc).max()
        assert np.abs(np.asarray(lean[i]) - rc).max() < 1e-4 * scale  # float32 vs float64


def test_nodes_in_closed_form_are_mjx_kinematics_and_c_mujocos_sites(mjx_settler, settler):
    """The settle's node positions and cylinder lengths (the closed form's kinematics) are MJX's kinematics and
    tendons to float32 round-off, and C MuJoCo's sites, at bent states."""
    s = mjx_settler
    rng = np.random.default_rng(11)
    q = jax.vmap(s.integrate)(jnp.broadcast_to(s.const.qpos_ref, (4,) + s.const.qpos_ref.shape),
                              jnp.asarray(0.2 * rng.normal(size=(4, s.layout.nk)), jnp.float32))
    x, cyl = jax.jit(jax.vmap(s.nodes))(q)
    xr, cylr = jax.jit(jax.vmap(s.nodes_reference))(q)
    np.testing.assert_allclose(np.asarray(x), np.asarray(xr), rtol=0, atol=2e-6)
    np.testing.assert_allclose(np.asarray(cyl), np.asarray(cylr), rtol=0, atol=2e-6)
    assert np.abs(np.asarray(x) - np.asarray(x[0])).max() > 0.05  # the states differ: a real comparison
    d = mujoco.MjData(settler.model)
    d.qpos[:] = np.asarray(q[1], float)
    mujoco.mj_kinematics(settler.model, d)
    np.testing.assert_allclose(np.asarray(x[1]), d.site_xpos[settler.site_ids], rtol=0, atol=2e-6)


def test_exp_map_matches_mj_integratepos(mjx_settler, settler):
    s = mjx_settler
    rng = np.random.default_rng(3)
    dx = rng.normal(size=s.layout.nk) * 0.2
    q1 = np.asarray(s.integrate(s.const.qpos_ref, jnp.asarray(dx, jnp.float32)), float)
    q2 = settler.qpos_ref.copy()
    v = np.zeros(settler.model.nv)
    v[s.layout.keep] = dx
    mujoco.mj_integratePos(settler.model, q2, v, 1.0)
    np.testing.assert_allclose(q1, q2, atol=1e-6)


@pytest.mark.slow
def test_coloured_jacobian(mjx_settler, mjx_jacobian, settler):
    s = mjx_settler
    u = robot.sample_uniform(np.random.default_rng(5), 1)[0]
    uj = jnp.asarray(u, jnp.float32)
    K = np.asarray(mjx_jacobian(s.const.qpos_ref, uj), float)
    # the colouring recovers exactly what plain forward mode gives
    f = lambda dx: s.residual(s.integrate(s.const.qpos_ref, dx), uj)
    J = np.asarray(jax.jit(jax.jacfwd(f))(jnp.zeros(s.layout.nk)), float)
    np.testing.assert_allclose(K, 0.5 * (J + J.T), rtol=1e-5, atol=1e-6 * np.abs(J).max())
    # the structural pattern holds every nonzero of C MuJoCo's Jacobian, and the colours are fewer
    Kc = settler._K0 + np.tensordot(u, settler._Kc, axes=1)
    assert not np.any((np.abs(Kc) > 1e-9 * np.abs(Kc).max()) & ~s.layout.pattern)
    assert s.layout.ncolor < s.layout.nk
    # float32 forward mode vs float64 finite differences: measured 1.6 % of the largest entry
    # (MJX in float64 agrees with the C value to 1e-9; the gap is float32 cancellation in stiff cables)
    assert np.abs(K - Kc).max() < 0.03 * np.abs(Kc).max()


@pytest.mark.slow
def test_closed_form_statics_match_mjx_including_end_stops(mjx_free):
    """The closed-form rest force (tensegrax.sim.statics) and its Jacobian equal MJX's at perturbed
    poses, some of them pushed into the cylinders' end stops (the soft-limit term); contact-free model."""
    s, cf = mjx_free, mjx_free.statics
    mjx_jacobian = jax.jit(lambda q, u: s.jacobian(q, u, "mjx"))
    q, u = _perturbed(s, B=8, seed=11)
    q2, _ = _perturbed(s, B=8, seed=12)
    q2 = jax.vmap(s.integrate)(q2, 4.0 * jnp.asarray(np.random.default_rng(13).normal(size=(8, s.layout.nk)) * 0.01,
                                                      jnp.float32))  # ~5 cm / 0.05 rad: into the stops
    q = jnp.concatenate([q, q2])
    u = jnp.concatenate([u, u])
    lo, hi = np.asarray(cf.range).T
    L = np.asarray(jax.vmap(cf.lengths)(q))
    into = ((L < lo) | (L > hi)) & np.asarray(cf.limited)
    assert into[:8].sum() < into[8:].sum() and into[8:].any(axis=1).all()  # the stops are exercised
    r_mjx = np.asarray(jax.jit(jax.vmap(s.residual))(q, u), float)
    r_cf = np.asarray(jax.jit(jax.vmap(cf.residual))(q, u), float)
    scale = np.abs(r_mjx).max(axis=1, keepdims=True)
    assert np.all(np.abs(r_cf - r_mjx) < 1e-4 * scale)  # float32 round-off of two orders of evaluation
    x_mjx = np.asarray(jax.vmap(lambda a: s.nodes(a)[0])(q))
    np.testing.assert_allclose(np.asarray(jax.vmap(cf.sites)(q))[:, s.site_ids], x_mjx, atol=1e-6)
    cf_jac = jax.jit(lambda a, b: s.jacobian(a, b, "closed_form"))
    for i in (6, 9):  # one state off the stops, one in them
        K, Kcf = (np.asarray(f(q[i], u[i]), float) for f in (mjx_jacobian, cf_jac))
        assert np.linalg.norm(Kcf - K) < 1e-5 * np.linalg.norm(K)


@pytest.mark.slow  # 13-15 s on 2 cores: the everyday tier keeps under 5 minutes
def test_chunked_jacobians_equal_one_vmap_and_trace_once(mjx_settler, monkeypatch):
    """In chunks (7 samples, jac_chunk 3: three chunks of 3, padded by 2 rows) the batched Jacobians
    equal one vmap, and the Jacobian is traced once (no remainder copy)."""
    s = mjx_settler
    q, u = _perturbed(s, B=7, seed=21)
    whole = np.asarray(jax.jit(jax.vmap(s.jacobian))(q, u))
    traced, jac = [], s.jacobian
    monkeypatch.setattr(s, "jacobian", lambda *a: traced.append(1) or jac(*a))
    monkeypatch.setattr(s, "jac_chunk", 3)
    chunked = np.asarray(jax.jit(s._jac_batched)(q, u))
    assert len(traced) == 1 and chunked.shape == whole.shape
    np.testing.assert_allclose(chunked, whole, rtol=0, atol=1e-5 * np.abs(whole).max())


@pytest.mark.slow  # ~60 s on 2 cores: three compiles of a chunk's Jacobians
def test_only_the_samples_that_ask_get_jacobians_in_as_many_chunks_as_they_need(mjx_settler, monkeypatch):
    """7 samples of which 4 ask, jac_chunk 3: two chunks run (not the batch's three), each asker gets its
    own Jacobian (the factor here returns it as is: the stiffness' inverse is too ill-conditioned to compare
    in float32) and the others keep theirs; with 2 slots the two longest waiting are
    served in one chunk; with no asker no chunk runs."""
    s, B, nk = mjx_settler, 7, mjx_settler.layout.nk
    q, u = _perturbed(s, B=B, seed=22)
    monkeypatch.setattr(s, "jac_chunk", 3)
    need = jnp.asarray([1, 0, 1, 1, 0, 0, 1], bool)
    st = dict(q=q, rmax=jnp.full(B, 0.5), wait=jnp.asarray([0, 0, 5, 1, 0, 0, 3], jnp.int32),
              Kf=jnp.zeros((B, nk, nk), jnp.float32))
    rows = []  # rows served by each chunk that ran

    def factor(J, mask, at):
        jax.debug.callback(lambda m: rows.append(int(m.sum())), mask)
        return J, mask

    def run(n_slots, need):
        rows.clear()
        f = jax.jit(lambda st, u, need: mjx_chunks.relinearise(s, st, u, need, jnp.ones(B, bool), n_slots, factor))
        Kf, served, pd = (np.asarray(a) for a in f(st, u, need))
        jax.effects_barrier()
        return Kf, served, pd, list(rows)

    Kf, served, pd, ran = run(B, need)
    assert ran == [3, 1] and np.array_equal(served, np.asarray(need)) and np.array_equal(pd, served)
    want = np.asarray(jax.jit(jax.vmap(s.jacobian))(q, u))
    for i in range(B):
        if served[i]:
            np.testing.assert_allclose(Kf[i], want[i], rtol=0, atol=1e-5 * np.abs(want[i]).max())
        else:
            assert not Kf[i].any()
    _, served, _, ran = run(2, need)
    assert ran == [2] and np.flatnonzero(served).tolist() == [2, 6]  # waits 5 and 3
    _, served, _, ran = run(B, jnp.zeros(B, bool))
    assert ran == [] and not served.any()


@pytest.mark.slow
def test_closed_form_stiffness_settles_the_same_equilibria(agree_inputs, mjx_batch, settler):
    """stiffness="closed_form": the residuals (and so every verdict) stay MJX's, only the Jacobians
    change; the equilibria agree with C MuJoCo and with the MJX-Jacobian settle."""
    u = agree_inputs[:16]
    s = MjxSettler(stiffness="closed_form")
    eq = s.settle(u)
    ec = settler.settle(u)
    assert eq.converged.all() and ec.converged.sum() >= 15  # (C: a grazing contact may stall, see above)
    assert_agrees_with_c(eq, ec)
    assert np.all(eq.residual < s.tol)
    ref = mjx_batch[0]
    assert np.linalg.norm(eq.tip - ref.tip[:16], axis=-1).max() < 5e-4
    with pytest.raises(ValueError, match="stiffness"):
        MjxSettler(stiffness="analytic")


def test_closed_form_statics_refuse_models_they_do_not_describe():
    from tensegrax import assets
    from tensegrax.sim.statics import ClosedFormStatics

    m = mujoco.MjModel.from_xml_string(assets.model_xml())
    with pytest.raises(ValueError, match="contact"):
        ClosedFormStatics(m, None, 92)
    free = assets.without_strut_contact(assets.model_xml())
    xml = free.replace('type="ball" damping', 'type="ball" stiffness="1" damping', 1)
    with pytest.raises(ValueError, match="joint springs"):
        ClosedFormStatics(mujoco.MjModel.from_xml_string(xml), None, 92)
    xml = free.replace('<spatial name="cab00"', '<spatial name="cab00" frictionloss="1"', 1)
    with pytest.raises(ValueError, match="friction loss"):
        ClosedFormStatics(mujoco.MjModel.from_xml_string(xml), None, 92)
    # the default settler refuses that model at construction; with MJX's own Jacobians it is accepted
    with pytest.raises(ValueError, match="friction loss"):
        MjxSettler(xml=xml)
    assert MjxSettler(xml=xml, stiffness="mjx").stiffness == "mjx"


def test_c_reference_jacobian_is_affine_in_pressure(settler):
    u = robot.sample_uniform(np.random.default_rng(6), 1)[0]
    d = mujoco.MjData(settler.model)
    d.qpos[:] = settler.qpos_ref
    d.ctrl[:] = u
    settler.residual(d)
    K = np.zeros((settler.model.nv,) * 2)
    mujoco.mjd_inverseFD(settler.model, d, 1e-7, True, K, None, None, None, None, None, None)
    A = K[np.ix_(settler.keep, settler.keep)]
    Ka = settler._K0 + np.tensordot(u, settler._Kc, axes=1)
    assert np.abs(0.5 * (A + A.T) - Ka).max() < 1e-3 * np.abs(Ka).max()


def test_start_residual_is_mjx_residual_at_reference_pose(mjx_settler):
    # the precomputed affine residual stands in for MJX's own at the start pose, also for
    # pressures outside the control range (both clamp ctrl)
    s = mjx_settler
    u = np.concatenate([robot.sample_uniform(np.random.default_rng(7), 6),
                        np.random.default_rng(8).uniform(-0.3, 0.9, (2, 40))]).astype(np.float32)
    q = jnp.broadcast_to(s.const.qpos_ref, (len(u),) + s.const.qpos_ref.shape)
    traced = np.asarray(jax.jit(jax.vmap(s.residual))(q, jnp.asarray(u)), float)
    pre = np.asarray(s.start_residual(s.const, jnp.asarray(u)), float)
    assert np.abs(traced).max() > 1.0  # the start pose is not an equilibrium of these inputs
    assert np.abs(pre - traced).max() < 1e-4 * np.abs(traced).max()  # float32 MJX vs float64 C


def test_after_keeps_the_value_and_a_dependency_xla_cannot_drop():
    # the settle chains its two batched LAPACK kernels (Cholesky, then LU) with _after, because two
    # running at once can deadlock XLA's CPU thread pool; the chain must survive XLA's optimiser
    import re

    from tensegrax.sim.newton import after as _after

    x = jnp.asarray(np.random.default_rng(9).normal(size=(3, 4, 4)), jnp.float32)
    dep = jnp.asarray([True, False, True])
    np.testing.assert_array_equal(np.asarray(jax.jit(_after)(x, dep)), np.asarray(x))
    hlo = jax.jit(_after).lower(x, dep).compile().as_text()
    name = re.search(r"(%\S+) = pred\[3\]\S* parameter\(1\)", hlo).group(1)
    assert re.search(re.escape(name) + r"[,)]", hlo), "the dependency on dep was optimised away"


def assert_agrees_with_c(eq, ec, rows=slice(None)):
    """The issue's agreement bounds on ``rows``: tips within 1 mm, nodes within 2 mm of C MuJoCo."""
    assert np.linalg.norm(eq.tip - ec.tip, axis=-1)[rows].max() < 1e-3
    assert np.linalg.norm(eq.nodes - ec.nodes, axis=-1)[rows].max() < 2e-3


def test_agrees_with_c_mujoco_on_64_random_inputs(mjx_batch, mjx_settler, settler, agree_inputs):
    eq, _ = mjx_batch
    ec = settler.settle(agree_inputs)
    # C's float64 Newton (tol 1e-6 N) stalls at ~1e-3 N on one of these inputs, where two struts graze
    # (the contact law's kink at zero gap: no force on one side, stiff on the other); MJX's float32
    # tolerance (3e-2 N with contact) accepts it, and the two tips agree there too
    assert eq.converged.all() and ec.converged.sum() >= 63 and np.all(ec.residual < 3e-2)
    assert_agrees_with_c(eq, ec)
    assert mjx_settler.tol == 3e-2 and np.all(eq.residual < mjx_settler.tol)
    assert np.abs(eq.clearance - ec.clearance).max() < 2e-3  # a function of the nodes, computed by each backend


@pytest.mark.slow  # ~20 s on 2 cores: two compiles of the loop on the closed-form residual
@pytest.mark.parametrize("halvings", [3, 7, None])
def test_a_sample_whose_newton_direction_does_not_descend_stops_after_max_halvings(mjx_settler, monkeypatch, halvings):
    """Two samples from the reference pose, the second with its stiffness negated (an ascent
    direction, still taken at its q): every step of it is refused and halved, none asks for a Jacobian
    (q has not moved), and after ``max_halvings`` refusals it stops unconverged while the first settles.
    With max_halvings None it keeps halving."""
    s = mjx_settler
    monkeypatch.setattr(s, "max_halvings", halvings)
    monkeypatch.setattr(s, "max_iter", 40)
    u = jnp.asarray(robot.sample_uniform(np.random.default_rng(5), 2), jnp.float32)
    c = s._start(s.const, u)
    c["Kf"] = c["Kf"].at[1].multiply(-1.0)  # the default factor, the inverse
    seen = []  # per loop iteration: (sample 1 asks for a Jacobian, its step scale)

    def watched(st, u, active, n_slots, check, resid, res_chunk=None, it=s._iterate):
        out, asked = it(st, u, active, n_slots, check, resid, res_chunk)
        jax.debug.callback(lambda a, sc: seen.append((bool(a), float(sc))), out["stale"][1], out["scale"][1])
        return out, asked

    monkeypatch.setattr(s, "_iterate", watched)
    with jax.default_matmul_precision("highest"):
        c, _ = jax.jit(lambda u, c: s._loop(u, c, s.statics.residual))(u, c)
    jax.effects_barrier()
    rmax, it = np.asarray(c["rmax"]), np.asarray(c["it"])
    assert rmax[0] < s.tol
    if halvings is not None:
        assert rmax[1] >= s.tol and it[1] == halvings and bool(s._stalled(c)[1])
        assert seen[:halvings] == [(False, 2.0 ** -k) for k in range(1, halvings + 1)]  # no Jacobian asked
    else:  # it halves on (here until a step of ~1e-6 of the cap is let through by the residual's float32
        # round-off and the sample, having moved, asks for a fresh stiffness and settles)
        assert it[1] > 10 and not bool(s._stalled(c)[1])
        assert seen[:10] == [(False, 2.0 ** -k) for k in range(1, 11)]


@pytest.mark.slow  # ~45 s on 2 cores: one more settle compile
def test_residuals_of_only_the_stepping_samples_settle_the_same_equilibria(mjx_batch, settler, agree_inputs):
    """res_chunk 16 on 64 inputs: each iteration evaluates MJX's residual for the samples still stepping
    only, in up to four chunks (the default, 64, is one vmap over the batch here). The equilibria are the
    one-vmap settle's within float32 round-off of where the iterates stop, and agree with C MuJoCo.

    Not all 64 need converge: MJX's contact residual differs by up to ~2e-4 of its size between vmaps of
    16 and 64 rows (XLA vectorises them differently; 2e-6 without contact), and one straggler here
    (input 43) then takes another path and sticks at ~1.8 N (the one-vmap settle converges it).
    Each settle stops somewhere within the contact tolerance (3e-2 N), so the tips are compared at the
    issue's 1 mm, as in the tail-chunk test below (measured with the assembled stiffness: 0.54 mm at
    most, 1e-6-1e-4 m for most; 0.5 mm was the bound while the Jacobians were forward mode)."""
    s = MjxSettler(res_chunk=16)
    eq = s.settle(agree_inputs)
    ref, _ = mjx_batch
    ok = eq.converged
    assert s.res_chunk == 16 and ok.sum() >= 63 and np.all(eq.residual[ok] < s.tol)
    assert np.linalg.norm(eq.tip - ref.tip, axis=-1)[ok].max() < 1e-3
    assert_agrees_with_c(eq, settler.settle(agree_inputs), rows=ok)


@pytest.mark.slow  # ~60 s on 2 cores: a settle compile with two chunk shapes
def test_a_tail_chunk_settles_the_same_equilibria(mjx_batch, settler, agree_inputs):
    """tail_chunks (off by default on CPU) with res_chunk 32 on 64 inputs: the last stragglers' Jacobians
    (chunks of 64) and residuals (chunks of 32) come in chunks of 2 and 1 rows. Both settles stop within
    the contact tolerance (3e-2 N), each up to ~0.6 mm from C MuJoCo's tips on these inputs, so their tips
    are compared at the issue's 1 mm (measured: 0.51 mm at most, 2e-6-4e-5 m for most), and agree with C."""
    s = MjxSettler(tail_chunks=True, res_chunk=32)
    eq = s.settle(agree_inputs)
    ref, _ = mjx_batch
    ok = eq.converged
    assert s.tail_chunks and ok.sum() >= 63 and np.all(eq.residual[ok] < s.tol)
    assert np.linalg.norm(eq.tip - ref.tip, axis=-1)[ok].max() < 1e-3
    assert_agrees_with_c(eq, settler.settle(agree_inputs), rows=ok)


@pytest.mark.slow  # 13-15 s on 2 cores: the everyday tier keeps under 5 minutes
def test_settles_the_periphery_bends_active_learning_acquires(mjx_settler, settler, coordinated, agree_inputs):
    """The one-sided bends need more chord iterations than random inputs (the budget of 40 that once
    was the default settled none of them) and reach C MuJoCo's equilibria. Padded with random inputs
    to the 64-row shape the session has compiled."""
    u = np.concatenate([coordinated, agree_inputs[:56]])
    eq, ec = mjx_settler.settle(u), settler.settle(coordinated)
    assert eq.converged.all() and eq.iterations[:8].min() > 40
    assert_agrees_with_c(jax.tree.map(lambda a: a[:8], eq), ec)


@pytest.mark.slow  # three compiles of the settle (~35 s)
def test_a_new_settler_reads_its_traced_program_back(tmp_path, agree_inputs, mjx_batch):
    """Where XLA's persistent cache is in use the settle's traced program is kept (jaxcache.Stored): a second
    settler, as in a new process, traces nothing, and both give the traced program's equilibria, bit for bit."""
    from tensegrax import jaxcache

    u = agree_inputs[:8]
    traced = MjxSettler().settle(u)
    jaxcache.keep_programs(tmp_path)
    try:
        clock = jaxcache.CompileClock()
        first = MjxSettler().settle(u)
        assert clock.lap()["trace"] > 0.5 and len(list(tmp_path.iterdir())) == 1
        again = MjxSettler().settle(u)
        assert clock.lap()["trace"] < 0.2
    finally:
        jaxcache.keep_programs(None)
    for eq in (first, again):
        for f in ("tip", "nodes", "converged", "iterations", "residual"):
            np.testing.assert_array_equal(getattr(eq, f), getattr(traced, f))
    np.testing.assert_array_equal(traced.converged, mjx_batch[0].converged[:8])


@pytest.mark.slow  # ~10 s of compiles: the everyday tier keeps under 5 minutes (test_al_step_compiles_once_across_rounds stays in it)
def test_compiles_once_per_batch_shape(mjx_settler, mjx_batch):
    before = mjx_settler._solve._cache_size()
    assert before >= 1
    u = robot.sample_uniform(np.random.default_rng(65), 64)
    eq = mjx_settler.settle(u)
    assert mjx_settler._solve._cache_size() == before
    assert eq.converged.mean() >= 0.95
    # a batch of 50 pads to the compiled 64: still no new compilation
    mjx_settler.settle(u[:50])
    assert mjx_settler._solve._cache_size() == before


@pytest.mark.slow  # ~30 s on 2 cores: a settle compile
def test_precompile_compiles_the_program_a_settle_runs(agree_inputs, mjx_batch, compiles):
    """``precompile(B)`` compiles what a settle of B inputs runs, without settling: the settle then compiles
    nothing and gives the equilibria of a settle that compiled its own program."""
    s = MjxSettler()  # programs of its own: nothing compiled yet
    s.precompile(3)
    assert compiles == ["jit(<lambda>)"] and s._solve._cache_size() == 0  # the settle's program, compiled, not called
    compiles.clear()
    eq = s.settle(agree_inputs[:3])
    assert "jit(<lambda>)" not in compiles  # (the inputs' float32 conversion may compile on its first use)
    ref = mjx_batch[0]
    assert eq.converged.all() and np.linalg.norm(eq.tip - ref.tip[:3], axis=-1).max() < 1e-3
    compiles.clear()
    s.precompile(3, starts=True)  # a warm-starting robot's program: settles from given starts
    assert compiles == ["jit(<lambda>)"] and s._solve_from._cache_size() == 0
    compiles.clear()
    eq = s.settle(agree_inputs[:3], qpos0=mjx_batch[1][:3])
    assert "jit(<lambda>)" not in compiles
    # starts on the device (as predict_starts gives them) run the same program to the same equilibria; bad
    # ones are refused like numpy starts
    q0 = jnp.asarray(mjx_batch[1][:3], jnp.float32)
    eq2 = s.settle(agree_inputs[:3], qpos0=q0)
    assert "jit(<lambda>)" not in compiles and s._solve_from._cache_size() <= 1
    np.testing.assert_array_equal(eq2.tip, eq.tip)
    np.testing.assert_array_equal(eq2.iterations, eq.iterations)
    for bad in (q0.at[1, 2].set(jnp.nan), q0[:2], q0.astype(jnp.complex64)):
        with pytest.raises(ValueError, match="qpos0 must be finite"):
            s.settle(agree_inputs[:3], qpos0=bad)
    with pytest.raises(ValueError, match="qpos0 must be finite"):
        s.settle(agree_inputs[:3], qpos0=np.full((3, q0.shape[1]), "x"))


def _flipped(s, B: int) -> np.ndarray:
    """B starts [B, nq] with every ball joint turned half a turn about x and every slide at its upper limit: no
    settle from there converges (the cylinders' pulls are ~1e5 N off balance, and the step cap is 0.05 rad)."""
    m, q = s.model, np.array(s.qpos_ref)
    for j in range(m.njnt):
        a = m.jnt_qposadr[j]
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL:
            q[a:a + 4] = [0.0, 1.0, 0.0, 0.0]
        else:
            q[a] = m.jnt_range[j, 1] if m.jnt_limited[j] else q[a] + 0.1
    return np.broadcast_to(q, (B, m.nq)).copy()


@pytest.mark.slow  # ~50 s on 2 cores: two settle-from-starts programs
def test_starts_settle_the_same_equilibria_and_one_that_cannot_is_raced_by_the_reference_pose(
        mjx_settler, mjx_batch, agree_inputs):
    """From given starts (MjxOptions.race_starts, the default): a sample started at its own equilibrium settles
    at once, one started at the reference pose as without starts, and one whose start does not settle (alone,
    race_starts=False, it does not) is answered by its twin from the reference pose in the same call and loop.
    All within 1 mm of the settle without starts."""
    eq0, q_eq = mjx_batch[0], mjx_batch[1]
    u = agree_inputs[:8]
    q0 = np.concatenate([q_eq[:2], np.broadcast_to(mjx_settler.qpos_ref, (2, q_eq.shape[1])), _flipped(mjx_settler, 4)])
    assert mjx_settler.race_starts and mjx_settler.races(8)
    eq = mjx_settler.settle(u, qpos0=q0)
    assert eq.converged.all() and eq0.converged[:8].all()
    np.testing.assert_allclose(eq.tip, eq0.tip[:8], atol=1e-3)
    assert np.all(eq.iterations[:2] <= 2)  # its own equilibrium: the stability check, at most a step
    assert np.all(eq.iterations[4:] < mjx_settler.max_iter)  # the reference pose's copy answered
    alone = MjxSettler(race_starts=False)
    assert not alone.races(8)
    eq1 = alone.settle(u, qpos0=q0)
    assert not eq1.converged[4:].any() and eq1.converged[:4].all()
    np.testing.assert_allclose(eq1.tip[:4], eq0.tip[:4], atol=1e-3)


@pytest.mark.slow  # ~80 s on 2 cores: a settle-from-starts program for the batch loop and one for the work queue
def test_starts_that_do_not_settle_restart_from_the_reference_pose(mjx_batch, agree_inputs):
    """restart=10 (no race): the starts of the race test above that do not settle restart from the reference
    pose after 10 iterations, in a batch loop and in the work queue (pool=4 of 8), and settle within 1 mm of
    the settle without starts, their iterations counting both; a start at its own equilibrium does not restart."""
    eq0, q_eq = mjx_batch
    u = agree_inputs[:8]
    q0 = np.concatenate([q_eq[:2], np.broadcast_to(q_eq[0], (2, q_eq.shape[1])), _flipped(MjxSettler(), 4)])
    for s in (MjxSettler(restart=10), MjxSettler(restart=10, pool=4)):
        assert not s.race_starts and not s.races(8) and s.streams(8) == (s.pool is not None)
        eq = s.settle(u, qpos0=q0)
        assert eq.converged.all(), eq.iterations
        np.testing.assert_allclose(eq.tip, eq0.tip[:8], atol=1e-3)
        assert np.all(eq.iterations[:2] <= 2) and np.all(eq.iterations[4:] > 10)


def test_restart_moves_only_busy_warm_samples_back_to_the_reference_pose(agree_inputs):
    """mjx_passes.restart with restart=3 on 5 samples: warm and stepping at 3 iterations (restarts), warm at
    2 (not yet), warm and converged (stays), warm and stalled at 1 (restarts), started at the reference pose
    at 3 (stays); a restarted sample is at the reference pose with its residual there, asks for a Jacobian,
    takes full steps and is no longer warm; ``it`` runs on. Without ``restart`` nothing moves."""
    from tensegrax.sim import mjx_passes

    s = MjxSettler(restart=3)
    u = jnp.asarray(agree_inputs[:5], jnp.float32)
    c0 = s._start(s.const, u)
    q = c0["q"].at[:, 0].add(0.01)
    c = {**c0, "q": q, "rmax": jnp.asarray([1.0, 1.0, 0.0, 1.0, 1.0]), "it": jnp.asarray([3, 2, 3, 1, 3]),
         "warm": jnp.asarray([True, True, True, True, False]), "fresh": jnp.asarray([False, False, False, True, False]),
         "stale": jnp.zeros(5, bool), "scale": jnp.asarray([0.5, 1.0, 1.0, 2.0 ** -s.max_halvings, 1.0])}
    out = mjx_passes.restart(s, s.const, c, u)
    go = np.array([True, False, False, True, False])
    np.testing.assert_array_equal(np.asarray(out["q"])[go], np.asarray(c0["q"])[go])
    np.testing.assert_array_equal(np.asarray(out["q"])[~go], np.asarray(q)[~go])
    np.testing.assert_array_equal(np.asarray(out["r"])[go], np.asarray(c0["r"])[go])
    np.testing.assert_array_equal(np.asarray(out["stale"]), go)
    np.testing.assert_array_equal(np.asarray(out["warm"]), [False, True, True, False, False])
    np.testing.assert_array_equal(np.asarray(out["scale"]), [1.0, 1.0, 1.0, 1.0, 1.0])
    np.testing.assert_array_equal(np.asarray(out["it"]), [3, 2, 3, 1, 3])
    assert not np.asarray(out["fresh"]).any()
    plain = MjxSettler()
    assert mjx_passes.restart(plain, plain.const, c, u) is c


def test_halvings_tried_at_once_take_the_step_the_serial_halvings_reach(agree_inputs):
    """mjx_step.trial with halve_ahead=4 on a residual that falls only between 0.1 and 0.2 of the full step
    along one slide: a sample halving (scale 1/2, stiffness at q) tries 1/2, 1/4, 1/8, 1/16 and takes 1/8, the first
    the serial halvings accept; one halving where nothing short enough is accepted shrinks by 2^-4; one on its
    first try (scale 1) tries the full step only and shrinks by 1/2; a frozen one accepts nothing. With
    halve_ahead=1 the halving sample is refused at 1/2 and shrinks by 1/2."""
    from tensegrax.sim import mjx_step

    s = MjxSettler(factor="direction", jacobian_mode="newton", halve_ahead=4)
    B, nk = 4, s.layout.nk
    k = int(np.nonzero(np.isin(s.layout.keep, s.layout.slide_v))[0][0])  # a slide's place in the reduced tangent
    L = 0.5 * s.max_step  # the full step's length: below the cap
    r0 = jnp.zeros(nk).at[0].set(1.0)
    q_ref = s.const.qpos_ref

    def resid(q, u):  # the residual norm falls (1 -> 0.5) only between 0.1 L and 0.2 L from the reference pose
        moved = jnp.linalg.norm(q - q_ref)
        return r0 * jnp.where((moved > 0.1 * L) & (moved < 0.2 * L), 0.5, 2.0)

    c = s._start(s.const, jnp.asarray(agree_inputs[:B], jnp.float32))
    c = {**c, "r": jnp.broadcast_to(r0, (B, nk)), "fresh": jnp.asarray([True, True, False, True]),
         "scale": jnp.asarray([0.5, 2.0 ** -6, 1.0, 0.5])}
    Kf = jnp.zeros((B, nk)).at[:, k].set(-L)  # factor "direction": the kept Newton step is -Kf, +L along the slide
    active = jnp.asarray([True, True, True, False])
    u = jnp.asarray(agree_inputs[:B], jnp.float32)
    q_new, r_new, dx, ok, shrink, n_old, n_new, finite = mjx_step.trial(s, c, u, active, Kf, resid)
    np.testing.assert_array_equal(np.asarray(ok), [True, False, False, False])
    np.testing.assert_allclose(float(dx[0, k]), L / 8, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(q_new[0]), np.asarray(s.integrate(q_ref, dx[0])), atol=0)
    np.testing.assert_array_equal(np.asarray(r_new[0]), 0.5 * np.asarray(r0))
    np.testing.assert_allclose(float(dx[2, k]), L, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(shrink), [2.0 ** -4, 2.0 ** -4, 0.5, 0.5])
    # the norms of the state and of the tried candidate (the accepted one's for sample 0, the first otherwise)
    np.testing.assert_array_equal(np.asarray(n_old), [1.0] * B)
    np.testing.assert_array_equal(np.asarray(n_new[:3]), [0.5, 2.0, 2.0])
    assert np.asarray(finite[:3]).all()
    one = MjxSettler(factor="direction", jacobian_mode="newton")
    _, _, dx1, ok1, shrink1, _, n1, _ = mjx_step.trial(one, c, u, active, Kf, resid)
    assert float(n1[0]) == 2.0
    assert not np.asarray(ok1)[0] and float(dx1[0, k]) == pytest.approx(L / 2) and float(shrink1[0]) == 0.5
    with pytest.raises(ValueError, match="halve_ahead must be an integer >= 1"):
        MjxSettler(halve_ahead=0)


@pytest.mark.parametrize("kw, match", [({"restart": 0}, "restart must be an integer >= 1 or None"),
                                       ({"restart": 2.5}, "restart must be an integer"),
                                       ({"restart": 5, "race_starts": True}, "restart replaces the race")])
def test_bad_restart_raises_at_construction_and_restart_and_lu_gather_resolve(kw, match):
    from tensegrax.sim.options import MjxOptions

    with pytest.raises(ValueError, match=match):
        MjxOptions(**kw)
    assert MjxOptions(restart=5).resolved(True, "gpu", 1).race_starts is False
    assert MjxOptions().resolved(True, "gpu", 1).race_starts is True
    assert MjxOptions().resolved(True, "cpu", 1).lu_gather and not MjxOptions().resolved(True, "gpu", 1).lu_gather


def test_bad_inputs_raise_before_compiling(mjx_settler):
    n = mjx_settler._solve._cache_size()
    u = np.full((3, 40), 0.3)
    u[1, 7] = np.nan
    with pytest.raises(ValueError, match=r"\(1, 7\)"):
        mjx_settler.settle(u)
    with pytest.raises(ValueError, match="shape"):
        mjx_settler.settle(np.zeros((2, 39)))
    with pytest.raises(ValueError, match="outside"):
        mjx_settler.settle(np.full((2, 40), 0.9))
    assert mjx_settler._solve._cache_size() == n


@pytest.mark.slow
def test_streamed_settle_keeps_input_order_agrees_with_c_and_compiles_once(agree_inputs, settler):
    """A work queue of 16 slots over 64 inputs: each result belongs to its own input (checked against
    C MuJoCo per input), within the agreement bounds; batches above the pool stream, smaller ones do not."""
    s = MjxSettler(pool=16)
    eq = s.settle(agree_inputs)
    ec = settler.settle(agree_inputs)
    both = eq.converged & ec.converged
    assert both.mean() >= 62 / 64
    assert_agrees_with_c(eq, ec, both)
    assert np.all(eq.residual[eq.converged] < s.tol) and eq.iterations.max() <= s.max_iter
    assert np.all(eq.iterations[~eq.converged] == s.max_iter)  # flagged only after the whole budget
    n = s._stream._cache_size()
    eq2 = s.settle(agree_inputs[::-1])  # same shape, inputs permuted: no compile, results follow the inputs
    assert s._stream._cache_size() == n
    ok = eq.converged & eq2.converged[::-1]
    assert np.abs(eq2.tip[::-1] - eq.tip)[ok].max() < 1e-3
    assert s.streams(64) and s.streams(32) and not s.streams(16)  # batches that fit the pool: one loop
    assert s._solve._cache_size() == 0


def test_broyden_update_meets_the_secant_condition():
    from tensegrax.sim.newton import broyden_inverse_update

    rng = np.random.default_rng(5)
    B, n = 6, 92
    A = np.eye(n) * 50 + rng.normal(size=(B, n, n))  # true Jacobians
    H = np.linalg.inv(A + 3 * rng.normal(size=(B, n, n)))  # stale inverses
    dx = rng.normal(size=(B, n)) * 1e-3
    dr = np.einsum("bij,bj->bi", A, dx)
    mask = np.array([True] * 5 + [False])
    H2 = np.asarray(broyden_inverse_update(*(jnp.asarray(a, jnp.float32) for a in (H, dx, dr)), jnp.asarray(mask)))
    np.testing.assert_allclose(np.einsum("bij,bj->bi", H2, dr)[:5], dx[:5], rtol=2e-3, atol=1e-7)  # H2 dr = dx
    np.testing.assert_array_equal(H2[5], H[5].astype(np.float32))  # masked row untouched
    # rank one: the change of H is an outer product
    assert np.linalg.svd(H2[0] - H[0], compute_uv=False)[1] < 1e-4 * np.abs(H2[0] - H[0]).max() * n
    # a zero step changes nothing (vanishing denominator)
    H3 = np.asarray(broyden_inverse_update(jnp.asarray(H, jnp.float32), jnp.zeros((B, n)), jnp.zeros((B, n)),
                                           jnp.ones(B, bool)))
    assert np.all(np.isfinite(H3)) and np.array_equal(H3, H.astype(np.float32))


@pytest.mark.slow
def test_broyden_settle_agrees_with_c(agree_inputs, settler):
    """Broyden updates between Jacobians (a quarter of the batch re-linearised per iteration): the
    same equilibria as C MuJoCo within the agreement bounds."""
    u = agree_inputs[:16]
    sb = MjxSettler(broyden=True, relin_frac=0.25)
    eb = sb.settle(u)
    ec = settler.settle(u)
    assert eb.converged.all() and ec.converged.all()
    assert_agrees_with_c(eb, ec)
    assert np.all(eb.residual < sb.tol)


@pytest.mark.slow
def test_unstable_verdicts_flag_equilibria_without_moving_them(agree_inputs, settler):
    """The stability check runs inside the loop, at each sample's final state: with a check that
    rejects every stiffness, the same equilibria come back (residual below tol, tips within the C
    agreement bound) and all are flagged as not converged."""
    s = MjxSettler()
    s._is_pd = lambda A: jnp.zeros(A.shape[0], bool)  # traced into this instance's settle only
    u = agree_inputs[:8]
    eq, ec = s.settle(u), settler.settle(u)
    assert not eq.converged.any()
    assert np.all(eq.residual < s.tol) and ec.converged.all()
    assert_agrees_with_c(eq, ec)


@pytest.mark.slow
def test_split_and_padded_batches_compile_one_shape(agree_inputs, mjx_batch):
    """batch_sizes (16,) over 40 inputs: three calls of the one padded shape (a single compile), the
    results in input order and equal to the one-call settle within the tolerance's reach: the issue's 1 mm,
    as in the chunk tests (measured with the assembled stiffness: 0.54 mm at most, under 2e-5 m for most;
    0.5 mm was the bound while the Jacobians were forward mode)."""
    s = MjxSettler(batch_sizes=(16,))
    assert [s.padded_size(b) for b in (1, 5, 16)] == [16, 16, 16]
    eq, q = s.settle(agree_inputs[:40], return_qpos=True)
    assert s._solve._cache_size() == 1
    assert eq.tip.shape == (40, 3) and q.shape == (40, s.model.nq) and s.last_jacobians.shape == (1,)
    ref = mjx_batch[0]
    both = eq.converged & ref.converged[:40]
    assert both.mean() >= 38 / 40
    assert np.linalg.norm(eq.tip - ref.tip[:40], axis=-1)[both].max() < 1e-3
    s.settle(agree_inputs[:3])  # a small call pads up to the one size: no new shape
    assert s._solve._cache_size() == 1
    menu = MjxSettler(batch_sizes=(256, 8, 256))
    assert menu.batch_sizes == (8, 256)
    assert [menu.padded_size(b) for b in (1, 8, 9, 256)] == [8, 8, 256, 256]
    assert [MjxSettler().padded_size(b) for b in (1, 5, 33)] == [1, 8, 64]


@pytest.mark.parametrize("sizes", [(), (0,), (16, 2.5), ("8",), (-8,), (True,)])
def test_bad_batch_sizes_raise_at_construction(sizes):
    with pytest.raises(ValueError, match="batch_sizes"):
        MjxSettler(batch_sizes=sizes)


@pytest.mark.parametrize("pool", [0, -3, 2.5, "8"])
def test_bad_pool_raises_at_construction(pool):
    with pytest.raises((ValueError, TypeError), match="pool"):
        MjxSettler(pool=pool)


@pytest.mark.parametrize("name", ["jac_chunk", "res_chunk"])
@pytest.mark.parametrize("chunk", [0, -8, 2.5, "8", True])
def test_bad_chunk_raises_at_construction(name, chunk):
    with pytest.raises(ValueError, match=name):
        MjxSettler(**{name: chunk})


@pytest.mark.parametrize("compact", [1, 0, -4, 2.5, "8", True])
def test_bad_compact_raises_at_construction(compact):
    from tensegrax.sim.options import MjxOptions

    with pytest.raises(ValueError, match="compact must be an integer >= 2 or None"):
        MjxOptions(compact=compact)


@pytest.mark.slow  # a settler of its own (~50 s of compiles on 2 cores: the loop's body traced for two shapes)
def test_a_compacted_tail_settles_the_same_equilibria(mjx_batch, settler, agree_inputs, monkeypatch):
    """compact=4 on 64 inputs: the batch loop runs on all 64 rows until at most 16 are busy, then on a gathered
    batch of 16 (the loop traced for both shapes); the equilibria are the default settler's (the same samples
    converged; at least the 48 done before the tail bit for bit, the tail's within 0.5 mm: measured 0.19 mm,
    float32 round-off of another batch shape along the soft sway modes) and C MuJoCo's."""
    from tensegrax.sim import mjx_passes

    s = MjxSettler(compact=4)
    shapes, run = [], mjx_passes.run

    def watched(solver, u, *a, **kw):
        shapes.append(u.shape[0])  # at trace time: each loop's batch
        return run(solver, u, *a, **kw)

    monkeypatch.setattr(mjx_passes, "run", watched)
    eq = s.settle(agree_inputs)
    assert shapes == [64, 16]
    eq0, _ = mjx_batch
    assert eq.converged.all() and np.array_equal(eq.converged, eq0.converged) and np.all(eq.residual < s.tol)
    d = np.linalg.norm(eq.tip - eq0.tip, axis=-1)
    assert np.sum(d == 0.0) >= 48 and d.max() < 5e-4
    assert_agrees_with_c(eq, settler.settle(agree_inputs))


@pytest.mark.parametrize("name", ["tail_chunks", "race_starts", "lu_gather"])
@pytest.mark.parametrize("flag", [1, 0, "yes", 1.0])
def test_bad_flags_raise_at_construction(name, flag):
    with pytest.raises(ValueError, match=name):
        MjxSettler(**{name: flag})


def test_chunks_follow_the_stiffness_and_the_platform():
    # the closed form's Jacobian needs ~20x less working memory per sample than MJX's (BENCHMARKS)
    cpu = jax.default_backend() == "cpu"  # CPU caches favour small vmaps
    assert MjxSettler().jac_chunk == (64 if cpu else 512) and MjxSettler(stiffness="mjx").jac_chunk == 1024
    assert MjxSettler().res_chunk == (64 if cpu else 2048)
    assert MjxSettler().tail_chunks is (not cpu) and MjxSettler(tail_chunks=True).tail_chunks is True
    assert MjxSettler(jac_chunk=64, res_chunk=8).jac_chunk == 64 and MjxSettler(res_chunk=8).res_chunk == 8


@pytest.mark.parametrize("frac", [0.0, -0.5, 1.5, float("nan")])
def test_bad_relin_frac_raises_at_construction(frac):
    with pytest.raises(ValueError, match="relin_frac"):
        MjxSettler(relin_frac=frac)


@pytest.fixture(scope="module")
def contact_case(coordinated):
    """The contact variant of the asset: its MJX settler and C MuJoCo's equilibria of the mid pose
    and three one-sided bends (struts touching in the bends)."""
    from tensegrax import assets
    from tensegrax.sim.mujoco_c import MujocoSettler

    xml = assets.model_xml()
    lo, hi = robot.paper_bounds()
    u = np.concatenate([((lo + hi) / 2)[None], coordinated[:3]])
    ec, qc = MujocoSettler(xml=xml, nthread=2).settle(u, return_qpos=True)
    assert ec.converged.all() and np.all(ec.clearance[1:] < 0)  # touching (MuJoCo's soft contact)
    return MjxSettler(xml=xml), u, ec, qc


@pytest.mark.slow
def test_closed_form_contact_law_matches_mjx(contact_case):
    """At C MuJoCo's equilibria with touching struts, the closed form's rest force (its contact law in
    place of MJX's collision and constraint rows) is as close to zero as MJX's own, against contact
    forces of tens of newtons, and its derivatives along random tangent directions equal MJX's there."""
    s, u, _, qc = contact_case
    assert s.contact and s.stiffness == "assembled" and s.tol == 3e-2 and s.relin_frac == 1.0
    # only struts of one stage may touch, and they already share cylinders: the colouring of the
    # contact-free model (40 passes, not one per tangent coordinate)
    assert s.layout.ncolor == 40 < s.layout.nk
    q, uu = jnp.asarray(qc, jnp.float32), jnp.asarray(u, jnp.float32)
    V = jnp.asarray(np.random.default_rng(3).normal(size=(3, s.layout.nk)), jnp.float32)

    @jax.jit
    @jax.vmap
    def case(q, u):
        pos, quat, _ = s.statics.frames(q)
        force = s.statics.contact_force(s.statics.gaps(pos, quat))
        x0 = jnp.zeros(s.layout.nk)
        dirs = lambda res: jax.vmap(lambda v: jax.jvp(lambda x: res(s.integrate(q, x), u), (x0,), (v,))[1])(V)  # noqa: E731
        return force, s.statics.residual(q, u), s.residual(q, u), dirs(s.statics.residual), dirs(s.residual)

    force, r_cf, r_mjx, d_cf, d_mjx = (np.asarray(a) for a in case(q, uu))
    assert force[0].max() == 0 and np.all(force[1:].max(axis=1) > 10.0)
    assert np.abs(r_mjx).max() < 3e-2 and np.abs(r_cf).max() < 6e-2  # float32 round-off of stiff contact
    err = np.linalg.norm(d_cf - d_mjx, axis=-1) / np.linalg.norm(d_mjx, axis=-1)
    assert err[1:].max() < 1e-3, err


@pytest.mark.slow
def test_settles_touching_struts_like_c_mujoco(contact_case, free_settler):
    """The MJX settle of the contact model reaches C MuJoCo's equilibria (the bends with their struts
    touching, not passing through each other), away from the contact-free ones."""
    s, u, ec, _ = contact_case
    eq = s.settle(u)
    assert eq.converged.all() and np.all(eq.residual < s.tol)
    assert_agrees_with_c(eq, ec)
    assert np.all(eq.clearance > -1e-3)
    free = free_settler.settle(u)
    assert np.all(free.clearance[1:] < -3e-3)
    assert np.all(np.linalg.norm(eq.tip[1:] - free.tip[1:], axis=1) > 1e-3)


def test_backend_choice():
    assert resolve_backend("auto") == ("mujoco" if jax.default_backend() == "cpu" else "mjx")
    with pytest.raises(ValueError, match="unknown backend"):
        make_settler("bullet")


def test_plain_jax_linalg_matches_lapack():
    from tensegrax.sim.newton import inv_gauss_jordan as _inv_gauss_jordan, is_pd_elimination as _is_pd_elimination

    rng = np.random.default_rng(3)
    A = rng.normal(size=(92, 92)).astype(np.float32)
    Ainv = np.asarray(_inv_gauss_jordan(jnp.asarray(A)))
    np.testing.assert_allclose(Ainv @ A, np.eye(92), atol=5e-4)
    P = np.eye(6, dtype=np.float32)[[3, 0, 5, 1, 4, 2]]  # zero diagonal: needs the row pivoting
    np.testing.assert_array_equal(np.asarray(_inv_gauss_jordan(jnp.asarray(P))), P.T)
    S = A @ A.T + np.eye(92, dtype=np.float32)
    assert bool(_is_pd_elimination(jnp.asarray(S)))
    S2 = S.copy()
    S2[40, 40] = -1.0  # one negative diagonal entry: indefinite
    assert np.linalg.eigvalsh(S2.astype(float)).min() < 0 and not bool(_is_pd_elimination(jnp.asarray(S2)))
    with pytest.raises(ValueError, match="linalg"):
        MjxSettler(linalg="cusolver")


_SHARDED = r"""
import json, sys, numpy as np, jax
from tensegrax import assets, robot
from tensegrax.sim import mjx_chunks
from tensegrax.sim.mjx import MjxSettler
assert len(jax.devices()) == 4, jax.devices()
u = np.load(sys.argv[1])
free = assets.without_strut_contact(assets.model_xml())
from tensegrax import jaxcache
jaxcache.keep_programs(sys.argv[3])  # the programs run exported (jaxcache.Stored)
s1, s = MjxSettler(xml=free, relin_frac=1.0), MjxSettler(xml=free)
e1, eq = s1.settle(u), s.settle(u)
assert len(list(__import__("pathlib").Path(sys.argv[3]).iterdir())) == 2
np.savez(sys.argv[2], tip1=e1.tip, nodes1=e1.nodes, converged1=e1.converged, tip=eq.tip, nodes=eq.nodes,
         converged=eq.converged, linalg=s.linalg)
"""


@pytest.mark.slow
def test_sharded_over_four_cpu_devices_equals_unsharded(mjx_free, agree_inputs, free_settler, tmp_path):
    """Sharding changes nothing but the vectorisation (the contact-free model: the bounds below are its
    tolerance's, 1e-2 N; with contact's 3e-2 a borderline sample may end on either side). The sharded
    settles run their exported programs (XLA's cache in use, jaxcache.Stored)."""
    settler = free_settler
    np.save(tmp_path / "u.npy", agree_inputs)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([sys.executable, "-c", _SHARDED, str(tmp_path / "u.npy"), str(tmp_path / "o.npz"),
                             str(tmp_path / "cache")], env=env)
    try:  # the one-device reference compiles here while the sharded run compiles there (compiles use a core each)
        e1 = MjxSettler(xml=mjx_free.xml, relin_frac=1.0).settle(agree_inputs)
        eq = mjx_free.settle(agree_inputs)
        assert proc.wait(timeout=1200) == 0
    finally:
        proc.kill()
    o = np.load(tmp_path / "o.npz")
    assert str(o["linalg"]) == "jax"  # LAPACK hangs inside shard_map on forced host devices
    # The same per-sample algorithm (every sample re-linearised when it asks): equal up to float32
    # vectorisation. Not bit-equal: per-device batches of 16 vectorise differently and use the
    # plain-JAX inverse, so the iterates stop at different points inside |r| < 1e-2 N; over the
    # ~100 N/m sway stiffness that is ~0.1 mm (measured 0.09 mm on 16 inputs).
    np.testing.assert_array_equal(o["converged1"], e1.converged)
    np.testing.assert_allclose(o["tip1"], e1.tip, atol=5e-4)
    np.testing.assert_allclose(o["nodes1"], e1.nodes, atol=5e-4)
    # With Jacobian slots (the default) a sample's iterates depend on its batch-mates (the queue),
    # so 4 x 16 and 1 x 64 take different paths to the same equilibria: same flags, and the
    # agreement bound with C MuJoCo (tips 1 mm, nodes 2 mm) holds for the sharded result too.
    np.testing.assert_array_equal(o["converged"], eq.converged)
    ec = settler.settle(agree_inputs)
    both = o["converged"] & ec.converged
    assert both.all()
    assert np.linalg.norm(o["tip"] - ec.tip, axis=-1)[both].max() < 1e-3
    assert np.linalg.norm(o["nodes"] - ec.nodes, axis=-1)[both].max() < 2e-3


@pytest.mark.gpu
@pytest.mark.skipif(jax.default_backend() == "cpu", reason="4,096 MJX equilibria take ~15 min on 2 CPU cores")
def test_converges_on_4096_random_inputs(mjx_settler):
    eq = mjx_settler.settle(robot.sample_uniform(np.random.default_rng(4096), 4096))
    assert eq.converged.mean() >= 0.995


def test_unpaired_mujoco_and_mjx_releases_name_both_versions(monkeypatch):
    """A field mujoco-mjx expects but mujoco lacks (mujoco 4.1 beside mujoco-mjx 3.17) says so."""
    import mujoco
    from mujoco import mjx

    from tensegrax.sim import mjx_physics as sim_mjx

    def put_model(m):
        raise AttributeError("'mujoco._structs.MjModel' object has no attribute 'geom_solmix'")

    monkeypatch.setattr(mjx, "put_model", put_model)
    with pytest.raises(RuntimeError, match=r"mujoco .* and mujoco-mjx .* do not pair .*geom_solmix"):
        sim_mjx.put_model(mujoco.MjModel.from_xml_string("<mujoco/>"))


def test_options_come_as_one_dataclass_with_keyword_overrides():
    """MjxSettler(options=MjxOptions(...), **field): the keywords replace fields; ``options`` holds them resolved
    for the model (the committed asset has contact: 3e-2 N, every sample re-linearised) and the devices."""
    from tensegrax.sim.options import MjxOptions

    s = MjxSettler(options=MjxOptions(pool=16, max_iter=80), max_iter=90)
    assert (s.options.pool, s.options.max_iter, s.max_iter) == (16, 90, 90)
    assert s.options.tol == s.tol == 3e-2 and s.options.relin_frac == 1.0
    assert s.options.jac_chunk == s.jac_chunk and s.options.linalg in ("lapack", "jax")
    with pytest.raises(TypeError, match="bogus"):
        MjxSettler(bogus=1)
    with pytest.raises(ValueError, match="max_iter"):
        MjxOptions(max_iter=0)
    with pytest.raises(ValueError, match="step_residual"):
        MjxOptions(step_residual="closed-form")


def test_the_kept_factor_is_the_inverse_unless_lu_or_cholesky_is_asked_for_where_lapack_serves():
    """factor None resolves to "inverse" (with or without Broyden or the plain-JAX linear algebra), "lu" and
    "cholesky" stay so on one device; either where it cannot serve (Broyden, plain JAX, "auto" on several CPU
    devices) is refused with a one-line reason, as is an unknown mode, and so is an unknown ``check_at``."""
    from tensegrax.sim.options import MjxOptions

    for kw in ({}, {"broyden": True}, {"linalg": "jax"}):
        assert MjxOptions(**kw).resolved(True, "gpu", 1).factor == "inverse"
    assert MjxOptions().resolved(True, "cpu", 4).factor == "inverse"
    for f in ("lu", "cholesky"):
        assert MjxOptions(factor=f).resolved(True, "cpu", 1).factor == f
        assert MjxOptions(factor=f).resolved(True, "gpu", 1).factor == f
        for kw in ({"broyden": True}, {"linalg": "jax"}):
            with pytest.raises(ValueError, match=f"factor='{f}' needs"):
                MjxOptions(factor=f, **kw)
        with pytest.raises(ValueError, match=f"factor='{f}' needs LAPACK"):
            MjxOptions(factor=f).resolved(True, "cpu", 4)
    with pytest.raises(ValueError, match="factor must be"):
        MjxOptions(factor="qr")
    assert MjxOptions().check_at == "state" and MjxOptions(check_at="step").check_at == "step"
    with pytest.raises(ValueError, match="check_at must be one of"):
        MjxOptions(check_at="end")


@pytest.mark.parametrize("factor", ["lu", "inverse", "cholesky"])
def test_a_chord_step_solves_with_the_kept_factor(mjx_settler, mjx_batch, agree_inputs, monkeypatch, factor):
    """_chord(_factor(K), r) solves K x = r for every kept form, on the tangent stiffnesses of 4 perturbed
    states: these are ill-conditioned (condition ~1e6-1e8), so the test is the normwise backward error
    |K x - r| / (|K| |x| + |r|) in float64, measured 0.3e-8-5e-8 for the forms (float32 eps 6e-8; a wrong
    solve is O(1)); and newton.no_factor has the factor's shapes and dtypes. For "cholesky" the states are
    4 stable equilibria instead, two of their stiffnesses negated (not positive definite): those rows are
    flagged and solved with the inverse."""
    from tensegrax.sim.newton import no_factor

    s, B = mjx_settler, 4
    monkeypatch.setattr(s, "factor", factor)
    q, u = _perturbed(s, B=B, seed=31)
    if factor == "cholesky":
        eq, qs = mjx_batch
        assert eq.converged[:B].all()
        q, u = jnp.asarray(qs[:B], jnp.float32), jnp.asarray(agree_inputs[:B], jnp.float32)
    K = jax.jit(jax.vmap(s.jacobian))(q, u)
    if factor == "cholesky":
        K = K * jnp.asarray([1.0, -1.0, 1.0, -1.0])[:, None, None]
        _, pd = jax.jit(s._factor)(K)
        assert np.asarray(pd).tolist() == [True, False, True, False]
    r = jax.random.normal(jax.random.PRNGKey(3), (B, K.shape[-1]))
    x = np.asarray(jax.jit(lambda K, r: s._chord(s._factor(K), r))(K, r), np.float64)
    K64, r64 = np.asarray(K, np.float64), np.asarray(r, np.float64)
    res = np.linalg.norm(np.einsum("bij,bj->bi", K64, x) - r64, axis=-1)
    eta = res / (np.linalg.norm(K64, 2, axis=(1, 2)) * np.linalg.norm(x, axis=-1) + np.linalg.norm(r64, axis=-1))
    assert np.all(eta < 1e-6), eta
    kf, none = s._factor(K), no_factor(B, K.shape[-1], K.dtype, factor)
    assert jax.tree.map(lambda a: (a.shape, a.dtype), kf) == jax.tree.map(lambda a: (a.shape, a.dtype), none)


def test_the_newton_direction_solves_by_cholesky_and_by_lu_where_not_positive_definite(mjx_settler, mjx_batch,
                                                                                       agree_inputs):
    """newton.newton_direction on the stiffnesses of 4 stable equilibria (positive definite: Cholesky) and of
    the same 4 with one or two negated (a chunk with indefinite rows: those by LU, one row gathered for it, two
    the whole chunk, or the whole chunk without ``gather``): every row solves K x = r to float32 backward
    error (as the kept factors' test), the verdicts say which rows are positive definite, the gathered LU
    solve is the whole chunk's; and factor "direction" needs Newton mode with every asker served."""
    from tensegrax.sim.newton import newton_direction
    from tensegrax.sim.options import MjxOptions

    s, B = mjx_settler, 4
    eq, qs = mjx_batch
    q, u = jnp.asarray(qs[:B], jnp.float32), jnp.asarray(agree_inputs[:B], jnp.float32)
    K = jax.jit(jax.vmap(s.jacobian))(q, u)
    r = jax.random.normal(jax.random.PRNGKey(4), (B, K.shape[-1]))
    solve = jax.jit(newton_direction, static_argnums=2)
    for sign, gather in (([1.0] * 4, True), ([1.0, -1.0, 1.0, 1.0], True), ([1.0, -1.0, 1.0, 1.0], False),
                         ([1.0, -1.0, 1.0, -1.0], True)):
        Ks = K * jnp.asarray(sign)[:, None, None]
        x, pd = solve(Ks, r, gather)
        assert np.asarray(pd).tolist() == [v > 0 for v in sign]
        np.testing.assert_allclose(np.asarray(x), np.asarray(solve(Ks, r, not gather)[0]), rtol=1e-4, atol=1e-6)
        K64, x64, r64 = (np.asarray(a, np.float64) for a in (Ks, x, r))
        res = np.linalg.norm(np.einsum("bij,bj->bi", K64, x64) - r64, axis=-1)
        eta = res / (np.linalg.norm(K64, 2, axis=(1, 2)) * np.linalg.norm(x64, axis=-1) + np.linalg.norm(r64, axis=-1))
        assert np.all(eta < 1e-6), eta
    assert MjxOptions(factor="direction", jacobian_mode="newton").resolved(True, "gpu", 1).factor == "direction"
    for kw in ({}, {"jacobian_mode": "newton", "relin_frac": 0.5}):
        with pytest.raises(ValueError, match="factor='direction' needs jacobian_mode='newton' and relin_frac 1.0"):
            MjxOptions(factor="direction", **kw).resolved(True, "gpu", 1)
    with pytest.raises(ValueError, match="factor='direction' needs"):
        MjxOptions(factor="direction", jacobian_mode="newton", broyden=True)


@pytest.mark.parametrize("gather, rows", [(True, None), (False, None), (True, 0.5), (False, 0.25)])
def test_shifted_steps_take_the_smallest_shift_that_makes_the_stiffness_positive_definite(gather, rows):
    """newton.newton_direction with shifts (1e-3, 1e-2, 1e-1) on symmetric 12 x 12 matrices of known spectra: a
    positive-definite row gets Newton's step; an indefinite row (A + tau d I)^-1 r for the smallest tau that makes
    it positive definite (d = max |diag A|: the second rung for one, the third for another); a row no rung makes
    positive definite Newton's step by LU. So with the rungs for all 8 rows, for the 3 indefinite ones gathered
    into 4 (shift_rows 0.5, one fill row), or for all again where 3 are more than the 2 gathered (0.25). The
    verdicts are A's own; the options refuse bad ladders and fractions."""
    from tensegrax.sim import newton
    from tensegrax.sim.options import MjxOptions

    rng = np.random.default_rng(3)
    n, shifts, B = 12, (1e-3, 1e-2, 1e-1), 8
    Q = np.linalg.qr(rng.normal(size=(B, n, n)))[0]
    lam = np.tile(np.linspace(1.0, 100.0, n), (B, 1))
    lam[1, 0], lam[4, 0], lam[6, 0] = -0.2, -5.0, -500.0  # indefinite: which rung mends it depends on d
    A = np.einsum("bij,bj,bkj->bik", Q, lam, Q)
    r = rng.normal(size=(B, n))
    ran, orig = [], newton.shifted_direction

    def rungs(A, r, x, pd, shifts):  # the rows of each call that runs
        jax.debug.callback(lambda p: ran.append(len(p)), pd)
        return orig(A, r, x, pd, shifts)

    solve = jax.jit(lambda A, r: newton.newton_direction(A, r, gather, shifts, rows))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(newton, "shifted_direction", rungs)
        x, pd = jax.block_until_ready(solve(jnp.asarray(A, jnp.float32), jnp.asarray(r, jnp.float32)))
    assert ran == [4 if rows == 0.5 else 8], ran  # gathered, or the whole chunk
    x = np.asarray(x, np.float64)
    assert np.asarray(pd).tolist() == [b not in (1, 4, 6) for b in range(B)]
    d = np.abs(np.diagonal(A, axis1=1, axis2=2)).max(axis=1)
    rung = [next((t for t in shifts if np.linalg.eigvalsh(A[b] + t * d[b] * np.eye(n))[0] > 0), None) if b in (1, 4, 6)
            else 0.0 for b in range(B)]
    assert rung[1] == 1e-2 and rung[4] == 1e-1 and rung[6] is None, (rung, d)  # the spectra chosen for that
    want = [np.linalg.solve(A[b] + (rung[b] or 0.0) * d[b] * np.eye(n), r[b]) for b in range(B)]
    np.testing.assert_allclose(x, np.stack(want), rtol=2e-3, atol=1e-5)
    for bad in ((), (1e-2, 1e-3), (0.0,), (-1.0,), (True,), "0.1"):
        with pytest.raises(ValueError, match="shifts must be None or ascending positive numbers"):
            MjxOptions(shifts=bad)
    for bad in (0.0, 1.5, float("nan"), "half"):
        with pytest.raises(ValueError, match="shift_rows must be"):
            MjxOptions(shifts=shifts, shift_rows=bad)
    with pytest.raises(ValueError, match="shift_rows must be None or a fraction"):
        MjxOptions(shift_rows=0.5)
    with pytest.raises(ValueError, match="shifts shape the steps of factor='direction'"):
        MjxOptions(shifts=(1e-3,)).resolved(True, "gpu", 1)
    assert MjxOptions(factor="direction", jacobian_mode="newton", shifts=[1, 2]).resolved(True, "cpu", 1).shifts == (1.0, 2.0)


def test_the_shift_ladder_solves_each_row_once():
    """newton.shifted_direction factorises all k rungs of B rows in one Cholesky but solves each row once, with
    its chosen rung's factor: every triangular solve it traces has B right-hand sides, none k B."""
    from tensegrax.sim import newton

    B, n, shifts = 6, 5, (1e-3, 1e-2, 1e-1)
    A = jnp.broadcast_to(jnp.eye(n), (B, n, n))
    jaxpr = jax.make_jaxpr(lambda A, r: newton.shifted_direction(A, r, r, jnp.zeros(B, bool), shifts))(A, jnp.ones((B, n)))

    def eqns(j):  # every equation, those of nested jaxprs (jit, vmap'd calls) included
        for e in j.eqns:
            yield e
            for v in e.params.values():
                for sub in v if isinstance(v, (tuple, list)) else (v,):
                    if hasattr(sub, "eqns") or hasattr(sub, "jaxpr"):
                        yield from eqns(getattr(sub, "jaxpr", sub))

    solves = [e for e in eqns(jaxpr.jaxpr) if e.primitive.name == "triangular_solve"]
    chol = [e for e in eqns(jaxpr.jaxpr) if e.primitive.name == "cholesky"]
    assert len(solves) == 2 and all(e.invars[1].aval.shape[0] == B for e in solves), [e.invars[1].aval for e in solves]
    assert len(chol) == 1 and chol[0].invars[0].aval.shape[0] == len(shifts) * B


@pytest.mark.slow  # a settler of its own (~50 s of compiles on 2 cores)
def test_newton_steps_kept_as_directions_with_a_compacted_tail_agree_with_c_mujoco(agree_inputs, settler):
    """factor="direction", check_at="step", compact=4, Newton mode:
    16 random inputs with contact settle within 1 mm of C MuJoCo's tips, MJX's residual below tol."""
    s = MjxSettler(jacobian_mode="newton", factor="direction", check_at="step", compact=4)
    u = agree_inputs[:16]
    eq, ec = s.settle(u), settler.settle(u)
    both = eq.converged & ec.converged
    assert eq.converged.sum() >= 15 and both.sum() >= 15 and np.all(eq.residual[eq.converged] < s.tol)
    assert np.linalg.norm(eq.tip - ec.tip, axis=-1)[both].max() < 1e-3


@pytest.mark.slow  # a settler of its own (~50 s of compiles on 2 cores)
def test_shifted_steps_through_indefinite_stiffness_settle_where_c_mujoco_does(agree_inputs, settler, monkeypatch):
    """factor="direction" with shifts (1e-5, 1e-3, 1e-1), Newton mode from the reference pose: some served
    Jacobians are indefinite and take shifted steps (counted through newton.shifted_direction), and all 16
    random inputs settle within 1 mm of C MuJoCo's tips, MJX's residual below tol."""
    from tensegrax.sim import newton

    seen, orig = [], newton.shifted_direction

    def counted(A, r, x, pd, shifts):
        jax.debug.callback(lambda p: seen.append(int((~p).sum())), pd)
        return orig(A, r, x, pd, shifts)

    monkeypatch.setattr(newton, "shifted_direction", counted)
    s = MjxSettler(jacobian_mode="newton", factor="direction", check_at="step", compact=4, shifts=(1e-5, 1e-3, 1e-1))
    u = agree_inputs[:16]
    eq, ec = s.settle(u), settler.settle(u)
    assert sum(seen) > 0, seen
    assert eq.converged.all() and np.all(eq.residual < s.tol)
    assert_agrees_with_c(eq, ec)


@pytest.mark.slow  # a settler of its own (~40 s of compiles on 2 cores)
def test_halvings_tried_at_once_settle_the_same_equilibria_in_fewer_iterations(agree_inputs, mjx_batch, settler):
    """halve_ahead=4 with the default (chord) settle of 16 random inputs: the same samples converge as with
    serial halvings, within 0.5 mm of those tips and 1 mm of C MuJoCo's, in fewer iterations in all (a
    sample reaches the step its serial halvings reach, up to 4 halvings an iteration) and no more for any."""
    s = MjxSettler(halve_ahead=4)
    u = agree_inputs[:16]
    eq, eq0 = s.settle(u), jax.tree.map(lambda a: a[:16], mjx_batch[0])
    assert eq.converged.all() and eq0.converged.all()
    assert np.linalg.norm(eq.tip - eq0.tip, axis=-1).max() < 5e-4
    assert np.all(eq.iterations <= eq0.iterations) and eq.iterations.sum() < eq0.iterations.sum()
    assert_agrees_with_c(eq, settler.settle(u))


@pytest.mark.slow  # a settler of its own (~40 s of compiles on 2 cores)
def test_a_settle_on_lu_factors_agrees_with_c_mujoco(agree_inputs, settler):
    """factor="lu": 16 random inputs with contact settle and their tips agree with C MuJoCo's within 1 mm.
    At least 15 must converge, not all: stragglers near a contact's kink settle with one float32 round-off
    and not another (measured: all 16 here; over 3,392 random inputs 5 unconverged with "lu", 3 with
    "inverse", 2 of them the same input)."""
    s = MjxSettler(factor="lu")
    u = agree_inputs[:16]
    eq, ec = s.settle(u), settler.settle(u)
    both = eq.converged & ec.converged
    assert s.factor == "lu" and eq.converged.sum() >= 15 and both.sum() >= 15
    assert np.linalg.norm(eq.tip - ec.tip, axis=-1)[both].max() < 1e-3


@pytest.mark.slow  # two settlers of their own (~80 s of compiles on 2 cores)
def test_newton_steps_on_cholesky_factors_take_their_stability_verdict_from_the_last_step(agree_inputs, settler):
    """factor="cholesky", check_at="step", Newton mode: 16 random inputs with contact settle within 1 mm of C
    MuJoCo's tips, every converged sample's verdict taken from the Jacobian of its converging step, so the loop
    ends without the check iteration "state" runs after the last step (fewer loop iterations with Jacobians,
    the same iterations a sample). With a stability test that rejects every stiffness (factor "inverse", whose
    verdicts come from ``_is_pd``), the same equilibria come back, all flagged not converged."""
    u = agree_inputs[:16]
    ec = settler.settle(u)
    s = MjxSettler(jacobian_mode="newton", factor="cholesky", check_at="step")
    eq = s.settle(u)
    both = eq.converged & ec.converged
    assert eq.converged.sum() >= 15 and both.sum() >= 15 and np.all(eq.residual[eq.converged] < s.tol)
    assert np.linalg.norm(eq.tip - ec.tip, axis=-1)[both].max() < 1e-3
    nj_step = int(np.sum(s.last_jacobians))
    t = MjxSettler(jacobian_mode="newton", factor="cholesky")
    et = t.settle(u)
    assert np.array_equal(et.iterations, eq.iterations) and np.array_equal(et.converged, eq.converged)
    assert nj_step < int(np.sum(t.last_jacobians))
    r = MjxSettler(jacobian_mode="newton", check_at="step")
    r._is_pd = lambda A: jnp.zeros(A.shape[0], bool)  # traced into this instance's settle only
    er = r.settle(u)
    assert not er.converged.any() and np.all(er.residual[eq.converged] < r.tol)
    assert np.linalg.norm(er.tip - ec.tip, axis=-1)[both].max() < 1e-3


@pytest.mark.slow  # two MJX programs (~2 min of compiles on 2 cores)
def test_steps_on_the_closed_form_residual_end_with_mjx_deciding(agree_inputs, coordinated, settler):
    """step_residual="closed_form": the iterations step on the closed-form rest force and MJX's residual
    decides at the end, in the batch path and the work queue: every converged sample has MJX's residual
    below tol (the reported residual is MJX's) and agrees with C MuJoCo within the backends' bounds."""
    u = np.r_[coordinated, agree_inputs[:56]]
    ec = settler.settle(u)
    for s in (MjxSettler(step_residual="closed_form"), MjxSettler(step_residual="closed_form", pool=16)):
        assert s.streams(64) == (s.pool is not None)
        eq, q = s.settle(u, return_qpos=True)
        r = jax.jit(jax.vmap(s.residual))(jnp.asarray(q, jnp.float32), jnp.asarray(u, jnp.float32))
        r = np.abs(np.asarray(r)).max(axis=1)
        assert eq.converged.mean() >= 62 / 64 and eq.converged[:8].all()
        # the reported residual is MJX's, evaluated inside the settle's program; evaluated again in a program
        # of its own it differs by up to ~3e-3 N (float32 round-off, magnified by the stiff contact rows)
        np.testing.assert_allclose(eq.residual, r, atol=5e-3)
        assert np.all(eq.residual[eq.converged] < s.tol) and np.all(r[eq.converged] < s.tol + 5e-3)
        assert_agrees_with_c(eq, ec, eq.converged & ec.converged)
