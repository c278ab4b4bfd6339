"""Warm starts (tensegrax.sim.warm, SimRobot(warm_start=...)): the same equilibria in fewer iterations."""
import numpy as np
import pytest

from tensegrax import robot
from tensegrax.sim.warm import WARM_DISTANCE, WARM_RADIUS, WarmStarts, use_warm


def test_nearest_returns_the_kept_pose_of_the_closest_pressure_and_forgets_the_oldest():
    lo, hi = np.zeros(3), np.array([1.0, 2.0, 4.0])
    w = WarmStarts(lo, hi, nq=2, capacity=3)
    assert len(w) == 0 and w.nearest(np.ones((1, 3))) is None
    u = np.array([[0.1, 0.2, 0.4], [0.9, 1.8, 3.6], [0.5, 1.0, 2.0]])
    w.add(u, np.arange(6.0).reshape(3, 2), np.arange(9.0).reshape(3, 3))
    q, tip, d = w.nearest(u[[2, 0]] + [0.01, 0.0, 0.0])
    np.testing.assert_array_equal(q, [[4.0, 5.0], [0.0, 1.0]])
    np.testing.assert_array_equal(tip, [[6.0, 7.0, 8.0], [0.0, 1.0, 2.0]])
    np.testing.assert_allclose(d, 0.01, rtol=1e-5)  # in the box's unit cube
    # distances are in the unit cube: 0.3 along the 4-wide axis is nearer than 0.2 along the 1-wide one
    w2 = WarmStarts(lo, hi, nq=1)
    w2.add(np.array([[0.2, 0.0, 0.0], [0.0, 0.0, 0.3]]), np.array([[1.0], [2.0]]), np.zeros((2, 3)))
    assert w2.nearest(np.zeros((1, 3)))[0][0, 0] == 2.0
    w.add(np.array([[1.0, 2.0, 4.0], [0.0, 0.0, 0.0]]), np.array([[6.0, 7.0], [8.0, 9.0]]), np.zeros((2, 3)))
    assert len(w) == 3  # over capacity: the oldest row went
    q, _, d = w.nearest(np.array([[0.1, 0.2, 0.4], [0.5, 1.0, 2.0]]))
    assert q[0, 0] == 8.0 and d[0] > 0  # the first row was overwritten: its nearest is now [0, 0, 0]
    np.testing.assert_array_equal(q[1], [4.0, 5.0])


def test_starts_are_the_neighbours_pose_only_where_it_is_near_and_its_tip_off_the_axis():
    w = WarmStarts(np.zeros(2), np.ones(2), nq=2)
    q_ref = np.array([-1.0, -1.0])
    q0, warm = w.starts(np.full((2, 2), 0.5), q_ref)
    assert not warm.any() and (q0 == q_ref).all()  # nothing kept yet
    off, on = [WARM_RADIUS + 0.01, 0.0, 1.0], [0.0, WARM_RADIUS - 0.01, 1.0]
    w.add(np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([[1.0, 1.0], [2.0, 2.0]]), np.array([off, on]))
    q0, warm = w.starts(np.array([[0.1, 0.0], [0.9, 1.0]]), q_ref)
    np.testing.assert_array_equal(warm, [True, False])  # the second neighbour's tip is near the axis
    np.testing.assert_array_equal(q0, [[1.0, 1.0], q_ref])
    np.testing.assert_array_equal(use_warm(np.array([off, off]), np.array([WARM_DISTANCE - 0.1, WARM_DISTANCE])),
                                  [True, False])  # too far in pressure space


@pytest.mark.parametrize("kw", [dict(lo=np.ones(3), hi=np.ones(3)), dict(lo=np.zeros(3), hi=np.ones(2)),
                                dict(capacity=0), dict(capacity=True), dict(capacity=2.5)])
def test_bad_warm_start_stores_are_refused(kw):
    args = dict(lo=np.zeros(3), hi=np.ones(3), nq=2, capacity=4) | kw
    with pytest.raises(ValueError):
        WarmStarts(**args)
    w = WarmStarts(np.zeros(3), np.ones(3), 2)
    for u, q, tip in ((np.zeros((2, 3)), np.zeros((3, 2)), np.zeros((2, 3))),
                      (np.zeros((2, 3)), np.zeros((2, 2)), np.zeros((2, 2))),
                      (np.zeros((2, 4)), np.zeros((2, 2)), np.zeros((2, 3)))):
        with pytest.raises(ValueError, match="must be"):
            w.add(u, q, tip)


def test_warm_starts_find_the_same_equilibria_in_fewer_iterations(coordinated):
    """One-sided bends (what active learning asks for) and their neighbours: from the neighbours' kept poses
    the settle finds the cold start's equilibria in well under half the iterations. Near the axis the
    reference pose stays the start."""
    lo, hi = robot.paper_bounds()
    bends = coordinated[:4]
    near = np.clip(bends + np.random.default_rng(0).normal(0.0, 0.02, bends.shape), lo, hi)
    cold = robot.SimRobot("mujoco", warm_start=False, nthread=2)
    warm = robot.SimRobot("mujoco", nthread=2)
    assert cold.warm is None and len(warm.warm) == 0
    first = warm.settle(bends)  # nothing kept yet: from the reference pose, and kept
    assert first.converged.all() and len(warm.warm) == 4
    ec, ew = cold.settle(near), warm.settle(near)
    assert ec.converged.all() and ew.converged.all() and len(warm.warm) == 8
    np.testing.assert_allclose(ew.tip, ec.tip, atol=1e-6)
    np.testing.assert_allclose(ew.nodes, ec.nodes, atol=1e-6)
    assert ew.iterations.sum() < 0.5 * ec.iterations.sum(), (ew.iterations, ec.iterations)
    m = warm.measure(near[:2])  # measure goes through the same path
    np.testing.assert_allclose(m.y, ec.tip[:2], atol=1e-6)
    calls = []
    inner = warm.settler.settle
    warm.settler.settle = lambda u, **kw: calls.append(kw["qpos0"]) or inner(u, **kw)
    lo_, hi_ = robot.paper_bounds()
    mid = 0.5 * (lo_ + hi_)
    warm.settle(mid[None])  # upright: its nearest kept pose is a bend, the reference pose is the better start
    np.testing.assert_array_equal(calls[-1][0], warm.settler.qpos_ref)


def test_a_sample_the_warm_start_leaves_unconverged_is_settled_from_the_reference_pose(coordinated):
    warm = robot.SimRobot("mujoco", nthread=2)
    inner, calls = warm.settler, []

    class FailsWarm:  # the settler, but every warm-started sample comes back unconverged
        ctrl_lo, ctrl_hi, qpos_ref = inner.ctrl_lo, inner.ctrl_hi, inner.qpos_ref

        def settle(self, u, qpos0=None, return_qpos=False):
            warm = qpos0 is not None and not np.array_equal(qpos0, np.broadcast_to(inner.qpos_ref, qpos0.shape))
            calls.append(warm)
            eq, q = inner.settle(u, qpos0=qpos0, return_qpos=True)
            if warm:
                eq = eq.replace(converged=np.zeros(len(u), bool))
            return eq, q

    lo, hi = robot.paper_bounds()
    near = np.clip(coordinated[:2] + 0.02, lo, hi)
    warm.settle(coordinated[:2])
    warm.settler = FailsWarm()
    eq = warm.settle(near)
    cold = inner.settle(near)
    assert calls == [True, False] and eq.converged.all()
    np.testing.assert_allclose(eq.tip, cold.tip, atol=1e-9)
    assert np.all(eq.iterations > cold.iterations)  # both attempts are counted


def test_a_settler_that_races_its_starts_settles_once(coordinated):
    """A settler whose settle from starts has raced each start against the reference pose (MJX's
    ``race_starts``) is not asked again for a start it left unconverged: the reference pose had its turn."""
    warm = robot.SimRobot("mujoco", nthread=2)
    inner, calls = warm.settler, []

    class Races:  # C MuJoCo as a racing settler whose warm-started rows come back unconverged
        ctrl_lo, ctrl_hi, qpos_ref = inner.ctrl_lo, inner.ctrl_hi, inner.qpos_ref

        def races(self, n):
            return True

        def settle(self, u, qpos0=None, return_qpos=False):
            calls.append(qpos0)
            eq, q = inner.settle(u, qpos0=qpos0, return_qpos=True)
            return eq.replace(converged=np.zeros(len(u), bool)), q

    lo, hi = robot.paper_bounds()
    warm.settle(coordinated[:2])
    warm.settler = Races()
    eq = warm.settle(np.clip(coordinated[:2] + 0.02, lo, hi))
    assert len(calls) == 1 and not np.array_equal(calls[0][0], inner.qpos_ref)  # warm-started, not retried
    assert not eq.converged.any()


def test_a_settler_compiled_per_shape_retries_in_the_calls_own_shape(coordinated):
    """A settler that compiles a program per batch shape (MJX's ``padded_size``) settles the rows a warm start
    left unconverged again in the call's own shape and program: the whole batch from starts, those rows from
    the reference pose, the converged ones from their equilibria, the others as mid-range padding. Their
    equilibria are the cold settle's."""
    warm = robot.SimRobot("mujoco", nthread=2)
    inner, calls = warm.settler, []

    class PerShape:  # C MuJoCo as an MJX-like settler whose warm-started rows 1.. come back unconverged
        ctrl_lo, ctrl_hi, qpos_ref, u_mid = inner.ctrl_lo, inner.ctrl_hi, inner.qpos_ref, 0.5 * (inner.ctrl_lo + inner.ctrl_hi)

        def padded_size(self, B):
            return B

        def settle(self, u, qpos0=None, return_qpos=False):
            calls.append((np.array(u), np.array(qpos0)))
            eq, q = inner.settle(u, qpos0=qpos0, return_qpos=True)
            if len(calls) == 1:
                eq = eq.replace(converged=eq.converged & (np.arange(len(u)) == 0))
            return eq, q

    lo, hi = robot.paper_bounds()
    warm.settle(coordinated[:3])  # kept: the next inputs warm-start from them
    near = np.clip(coordinated[:3] + 0.02, lo, hi)
    u = np.concatenate([near, 0.5 * (lo + hi)[None]])  # row 3 upright: started cold, and its failure stays
    warm.settler = PerShape()
    eq = warm.settle(u)
    cold = inner.settle(near)
    assert len(calls) == 2 and all(len(c[0]) == 4 for c in calls)  # the retry in the call's shape
    u2, q2 = calls[1]
    np.testing.assert_array_equal(u2[:3], near)  # rows 1, 2 again; row 0 converged: from its equilibrium
    np.testing.assert_array_equal(u2[3], PerShape.u_mid)  # not warm-started: padding in the retry
    ref = np.broadcast_to(inner.qpos_ref, (3, len(inner.qpos_ref)))
    assert np.array_equal(q2[1:], ref) and not np.array_equal(q2[0], inner.qpos_ref)
    assert eq.converged[:3].all() and not eq.converged[3]
    np.testing.assert_allclose(eq.tip[:3], cold.tip, atol=1e-6)


def test_warm_starts_are_refused_for_a_settler_without_starts(monkeypatch):
    from tensegrax import sim

    class NoStarts:
        def settle(self, u, clip=False):
            raise AssertionError("not called")

    monkeypatch.setattr(sim, "make_settler", lambda backend, **kw: NoStarts())
    with pytest.raises(ValueError, match="warm_start needs"):
        robot.SimRobot("mujoco", warm_start=True)
    assert robot.SimRobot("mujoco").warm is None  # the default asks for none


def _near(bends, seed=0):
    lo, hi = robot.paper_bounds()
    return np.clip(bends + np.random.default_rng(seed).normal(0.0, 0.02, bends.shape), lo, hi)


@pytest.mark.slow  # four MJX programs of 8 and 16 rows (~40 s of compiles on 2 cores)
def test_mjx_settles_from_given_starts_to_the_same_equilibria_in_fewer_iterations(coordinated, settler):
    """Measured: 4-7 iterations warm against 64-122 cold; tips within 0.05 mm of C MuJoCo's warm, 0.17 mm
    cold (a float32 settle to 3e-2 N leaves the softest sway that much)."""
    from tensegrax.sim.mjx import MjxSettler

    s = MjxSettler()
    near = _near(coordinated)
    _, q_bends = s.settle(coordinated, return_qpos=True)
    cold = s.settle(near)
    warm = s.settle(near, qpos0=q_bends)
    ec = settler.settle(near)
    assert cold.converged.all() and warm.converged.all()
    for eq in (cold, warm):
        np.testing.assert_allclose(eq.tip, ec.tip, atol=5e-4)
    assert warm.iterations.sum() < 0.25 * cold.iterations.sum(), (warm.iterations, cold.iterations)
    # rows whose start is the reference pose begin as without starts; raced (race_starts, the default), a call
    # from starts runs twice the rows, and XLA's float32 round-off depends on the width (0.2 mm in the tips
    # measured), so it equals a settle of the doubled batch without starts
    ref = s.settle(near, qpos0=s.qpos_ref)
    cold2 = s.settle(np.concatenate([near, near]))
    np.testing.assert_array_equal(ref.iterations, cold2.iterations[:8])
    np.testing.assert_allclose(ref.tip, cold2.tip[:8], atol=1e-6)
    with pytest.raises(ValueError, match="qpos0 must be"):
        s.settle(near, qpos0=q_bends[:3])
    assert s._solve_from._cache_size() == 1


@pytest.mark.slow  # two streamed MJX programs (~30 s of compiles on 2 cores)
def test_mjx_robot_warm_starts_through_the_work_queue(coordinated):
    """SimRobot(warm_start=True) over MJX: batches above the pool stream, with starts too."""
    r = robot.SimRobot("mjx", warm_start=True, pool=4)
    assert r.settler.streams(8)
    first = r.settle(coordinated)  # nothing kept: every row from the reference pose
    near = _near(coordinated)
    eq = r.settle(near)
    assert first.converged.all() and eq.converged.all() and len(r.warm) == 16
    # both calls carried starts (the first all the reference pose): one program, and none without starts
    assert r.settler._stream_from._cache_size() == 1 and r.settler._stream._cache_size() == 0
    assert eq.iterations.sum() < 0.5 * first.iterations.sum(), (eq.iterations, first.iterations)
    ec = robot.SimRobot("mujoco", warm_start=False, nthread=2).settle(near)
    np.testing.assert_allclose(eq.tip, ec.tip, atol=1e-3)  # C MuJoCo's equilibria (the backends' 1 mm)
