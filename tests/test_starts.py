"""Learned starts (tensegrax.sim.starts): the quadratic map recovers a quadratic pose, one sign per rotation,
clear errors, one program; on MJX the settle from them returns the cold settle's equilibria."""
import numpy as np
import pytest

from tensegrax import robot
from tensegrax.sim import starts

NU, NQ = 6, 9  # three slides, then one ball joint's quaternion at 3..6, two more slides
BALL = np.array([[3, 4, 5, 6]])
REF = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])


def _quadratic_poses(u):
    """Poses whose slides are a quadratic of u and whose quaternion is the normalised quadratic (1, a, b, c)."""
    x = u - 0.5
    s = np.stack([x[:, 0] + 0.3 * x[:, 1] * x[:, 2], x[:, 3] ** 2 - 0.1 * x[:, 4], 0.2 * x[:, 5] + x[:, 0] * x[:, 5],
                  0.5 * x[:, 2] - x[:, 1] ** 2, 0.7 * x[:, 4] * x[:, 3]], axis=1)
    quat = np.stack([np.ones(len(u)), 0.2 * x[:, 0], 0.1 * x[:, 1] * x[:, 2], -0.3 * x[:, 5]], axis=1)
    q = np.zeros((len(u), NQ))
    q[:, [0, 1, 2, 7, 8]] = s
    q[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    return q


def test_a_quadratic_pose_is_recovered_and_quaternion_signs_do_not_matter():
    rng = np.random.default_rng(0)
    u = rng.uniform(0.0, 1.0, (400, NU))
    q = _quadratic_poses(u)
    m = starts.fit_start_model(u, q, BALL, REF, ridge=1e-10)
    assert int(m.n_fit) == 400 and m.weights.shape == (1 + NU + NU * (NU + 1) // 2, NQ)
    ut = rng.uniform(0.05, 0.95, (50, NU))  # inside the fitted box (the range of u)
    p = np.asarray(starts.predict_starts(m, ut))
    qt = _quadratic_poses(ut)
    np.testing.assert_allclose(p[:, [0, 1, 2, 7, 8]], qt[:, [0, 1, 2, 7, 8]], atol=2e-5)  # exact up to float32
    np.testing.assert_allclose(np.linalg.norm(p[:, 3:7], axis=1), 1.0, atol=1e-6)
    assert np.max(np.abs(p[:, 3:7] - qt[:, 3:7])) < 5e-3  # a normalised quadratic is near, not equal, to a quadratic
    # q and -q are one rotation: half the rows flipped fit the same map
    flipped = q.copy()
    flipped[::2, 3:7] *= -1
    p2 = np.asarray(starts.predict_starts(starts.fit_start_model(u, flipped, BALL, REF, ridge=1e-10), ut))
    np.testing.assert_allclose(p2, p, atol=1e-5)
    # without the alignment the flipped rows average towards zero, and the prediction is wrong
    p3 = np.asarray(starts.predict_starts(starts.fit_start_model(u, flipped, np.zeros((0, 4), int), REF,
                                                                  ridge=1e-10), ut))
    assert np.max(np.abs(p3[:, 3:7] - qt[:, 3:7])) > 0.3


def test_inputs_are_clipped_to_the_fitted_box_and_one_program_serves_every_call():
    rng = np.random.default_rng(1)
    u = rng.uniform(0.2, 0.8, (300, NU))
    m = starts.fit_start_model(u, _quadratic_poses(u), BALL, REF)
    lo, hi = u.min(axis=0), u.max(axis=0)
    np.testing.assert_allclose(np.asarray(m.lo), lo, rtol=1e-6)
    out = np.asarray(starts.predict_starts(m, np.full((4, NU), 5.0)))  # far outside: the box's corner
    np.testing.assert_allclose(out, np.asarray(starts.predict_starts(m, np.broadcast_to(hi, (4, NU)))), atol=1e-6)
    before = starts.predict_starts._cache_size()
    for _ in range(3):
        starts.predict_starts(m, rng.uniform(0.2, 0.8, (4, NU)))
    starts.predict_starts(starts.fit_start_model(u[:280], _quadratic_poses(u[:280]), BALL, REF), u[:4])  # a refit
    assert starts.predict_starts._cache_size() == before


@pytest.mark.parametrize("case, match", [
    ("few", "at least 256"), ("nan", "must be finite"), ("rows", r"u \[N, nu\] and qpos"), ("flat", "hi > lo"),
    ("bounds", "bounds must be two arrays"), ("ridge", "ridge must be > 0"), ("ref", "qpos_ref must be"),
])
def test_bad_fits_are_refused_with_one_clear_error(case, match):
    rng = np.random.default_rng(2)
    u = rng.uniform(0.0, 1.0, (300, NU))
    q = _quadratic_poses(u)
    kw = dict(u=u, qpos=q, ball_q=BALL, qpos_ref=REF)
    if case == "few":
        kw.update(u=u[:100], qpos=q[:100])
    elif case == "nan":
        q = q.copy()
        q[7, 2] = np.nan
        kw.update(qpos=q)
    elif case == "rows":
        kw.update(qpos=q[:-1])
    elif case == "flat":
        u = u.copy()
        u[:, 3] = 0.4
        kw.update(u=u)
    elif case == "bounds":
        kw.update(bounds=(np.zeros(NU), np.ones(NU + 1)))
    elif case == "ridge":
        kw.update(ridge=0.0)
    elif case == "ref":
        kw.update(qpos_ref=REF[:-1])
    with pytest.raises(ValueError, match=match):
        starts.fit_start_model(**kw)


@pytest.mark.slow  # 768 MJX settles and their programs (~1-2 min on 2 cores)
def test_mjx_settles_from_learned_starts_to_the_cold_equilibria(settler):
    """Fitted on 704 cold MJX equilibria (too few for a speed-up: BENCHMARKS' 4,096 gave one), the starts lie
    centimetres from the answers, and the settle from them, raced against the reference pose (the default),
    settles every input the cold settle does, to its equilibria and C MuJoCo's (the backends' 1 mm).
    Unraced, 54 of these 64 settled both ways: a coarse map's start can be worse than the reference pose."""
    from tensegrax.sim.mjx import MjxSettler

    s = MjxSettler()
    rng = np.random.default_rng(5)
    u = robot.sample_uniform(rng, 768)
    cold, q = s.settle(u, return_qpos=True)
    fit, test = slice(0, 704), slice(704, 768)
    ok = cold.converged[fit]
    m = starts.fit_for(s.model, u[fit][ok], q[fit][ok])
    q0 = np.asarray(starts.predict_starts(m, u[test]))
    slides = s.layout.slide_q
    err = np.abs(q0 - q[test])[:, slides].max(axis=1)
    ref_err = np.abs(s.qpos_ref - q[test])[:, slides].max(axis=1)
    assert np.median(err) < 0.5 * np.median(ref_err), (np.median(err), np.median(ref_err))
    warm = s.settle(u[test], qpos0=q0)
    assert (warm.converged | ~cold.converged[test]).all()
    both = warm.converged & cold.converged[test]
    np.testing.assert_allclose(warm.tip[both], cold.tip[test][both], atol=1e-3)
    ec = settler.settle(u[test])
    np.testing.assert_allclose(warm.tip[warm.converged & ec.converged], ec.tip[warm.converged & ec.converged], atol=1e-3)


def test_the_warm_start_store_fits_learned_starts_when_due_and_starts_the_other_rows_there(monkeypatch):
    from tensegrax.sim import warm as warmlib

    monkeypatch.setattr(warmlib, "LEARN_AFTER", 300)
    monkeypatch.setattr(warmlib, "LEARN_ROWS", 500)
    rng = np.random.default_rng(3)
    lo, hi = np.zeros(NU), np.ones(NU)
    w = warmlib.WarmStarts(lo, hi, NQ, capacity=1000, learn=(BALL, REF))
    on_axis = lambda n: np.zeros((n, 3))  # tips on the axis: the nearest-neighbour rule never fires  # noqa: E731
    u = rng.uniform(0.0, 1.0, (299, NU))
    w.add(u, _quadratic_poses(u), on_axis(299))
    q0, warm = w.starts(u[:5], REF)
    assert w.model is None and not warm.any() and (q0 == REF).all()  # 299 kept: not yet
    u2 = rng.uniform(0.0, 1.0, (1, NU))
    w.add(u2, _quadratic_poses(u2), on_axis(1))
    ut = rng.uniform(0.05, 0.95, (20, NU))
    q0, warm = w.starts(ut, REF)
    first = w.model
    assert warm.all() and int(first.n_fit) == 300
    np.testing.assert_allclose(q0[:, [0, 1, 2, 7, 8]], _quadratic_poses(ut)[:, [0, 1, 2, 7, 8]], atol=0.02)
    u3 = rng.uniform(0.0, 1.0, (299, NU))
    w.add(u3, _quadratic_poses(u3), on_axis(299))
    w.starts(ut, REF)
    assert w.model is first  # 299 added since a fit of 300: not due
    w.add(u3[:1], _quadratic_poses(u3[:1]), on_axis(1))
    w.starts(ut, REF)
    assert w.model is not first and int(w.model.n_fit) == 500  # the newest LEARN_ROWS
    # a row whose neighbour is near and bent keeps the neighbour's pose
    bent = np.array([[0.6, 0.0, 1.0]])
    w.add(ut[:1], np.full((1, NQ), 7.0), bent)
    q0, warm = w.starts(ut[:2] + 1e-3, REF)
    assert warm.all() and (q0[0] == 7.0).all() and not (q0[1] == 7.0).any()


def test_a_robot_with_learned_starts_needs_its_warm_start_store():
    with pytest.raises(ValueError, match="learned_starts are fitted on the warm starts"):
        robot.SimRobot("mujoco", warm_start=False, learned_starts=True, nthread=1)
    r = robot.SimRobot("mujoco", learned_starts=True, nthread=1)
    assert r.warm is not None and r.warm.learn[0].shape == (20, 4)  # a ball joint a strut


@pytest.mark.slow  # ~600 C MuJoCo settles on 2 threads
def test_a_robot_with_learned_starts_settles_the_same_equilibria(monkeypatch):
    """Fitted early (~510 equilibria, where the map is still coarse), the learned starts settle every input the
    cold robot settles, to its equilibria (within 0.05 mm: C MuJoCo's float64 Newton to its tolerance)."""
    from tensegrax.sim import warm as warmlib

    monkeypatch.setattr(warmlib, "LEARN_AFTER", 500)  # (of 512 inputs a few may not settle)
    r = robot.SimRobot("mujoco", warm_start=True, learned_starts=True, nthread=2)
    cold = robot.SimRobot("mujoco", warm_start=False, nthread=2)
    rng = np.random.default_rng(11)
    r.settle(robot.sample_uniform(rng, 512))
    u = robot.sample_uniform(rng, 48)
    eq, ec = r.settle(u), cold.settle(u)
    assert r.warm.model is not None and int(r.warm.model.n_fit) >= 500
    assert (eq.converged | ~ec.converged).all()
    both = eq.converged & ec.converged
    np.testing.assert_allclose(eq.tip[both], ec.tip[both], atol=5e-5)


def test_joint_addresses_cover_the_asset_once_and_address_its_quaternions():
    """The fit's quaternion addresses are the settle's (common.joint_addresses): every qpos and dof addressed once,
    unit quaternions at the ball joints' addresses of the reference pose."""
    import mujoco

    from tensegrax import assets
    from tensegrax.sim.common import joint_addresses

    m = mujoco.MjModel.from_xml_string(assets.model_xml())
    j = joint_addresses(m)
    assert np.array_equal(starts.ball_addresses(m), j["ball_q"]) and j["ball_q"].shape == (20, 4)
    assert np.array_equal(np.sort(np.concatenate([j["slide_q"], j["ball_q"].ravel()])), np.arange(m.nq))
    assert np.array_equal(np.sort(np.concatenate([j["slide_v"], j["ball_v"].ravel()])), np.arange(m.nv))
    assert np.array_equal(j["spin"], j["ball_v"][:, 2])
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    np.testing.assert_allclose(np.linalg.norm(d.qpos[j["ball_q"]], axis=1), 1.0, atol=1e-9)
