import mujoco
import numpy as np
import pytest

from tensegrax import geometry as geo
from tensegrax import robot
from tensegrax.sim.common import PENETRATION_TOL, STRUT_PAIRS, segment_distance


def _tilt_deg(tip):
    return np.degrees(np.arctan2(np.linalg.norm(tip[:, :2], axis=1), tip[:, 2]))


def test_stands_at_mid_pressure(settler):
    lo, hi = robot.paper_bounds()
    eq = settler.settle((lo + hi) / 2)
    assert eq.converged[0]
    assert 1.15 <= eq.tip[0, 2] <= 1.40
    m = settler.model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    assert np.all(d.ten_length[40:] > m.tendon_lengthspring[40:, 1])  # all cables taut
    L = eq.cylinder_length[0]
    assert np.all(L > m.tendon_range[:40, 0] + 1e-3) and np.all(L < m.tendon_range[:40, 1] - 1e-3)


def test_segment_distance_is_exact():
    """Closed-form segment distance: known cases, and never above a dense sampling of the two segments."""
    e = np.eye(3)
    # crossing perpendicular segments 0.1 apart; parallel overlapping; end point to interior
    assert np.isclose(segment_distance(-e[0], e[0], -e[1] + 0.1 * e[2], e[1] + 0.1 * e[2]), 0.1)
    assert np.isclose(segment_distance(0 * e[0], e[0], 0.2 * e[1], e[0] + 0.2 * e[1]), 0.2)
    assert np.isclose(segment_distance(0 * e[0], e[0], 2 * e[0] + e[1], 3 * e[0] + e[1]), np.sqrt(2))
    P = np.random.default_rng(1).normal(size=(4, 150, 3))
    t = np.linspace(0, 1, 301)[:, None]
    a, b = P[0][:, None] + t * (P[1] - P[0])[:, None], P[2][:, None] + t * (P[3] - P[2])[:, None]
    sampled = np.linalg.norm(a[:, :, None] - b[:, None], axis=-1).min(axis=(1, 2))
    d = segment_distance(*P)
    assert np.all(d <= sampled + 1e-12) and np.all(sampled - d < 5e-3)


def test_struts_clear_each_other_at_mid_pressure(settler, random_batch):
    """The design pose keeps every non-adjacent strut pair apart; random inputs mostly do (the model has no
    strut contact, so the clearance is reported, not enforced: docs/model.md, "Strut clearance")."""
    lo, hi = robot.paper_bounds()
    eq = settler.settle((lo + hi) / 2)
    nd = eq.nodes[0]
    S = geo.build_topology().struts[STRUT_PAIRS]
    gaps = [segment_distance(nd[a0], nd[a1], nd[b0], nd[b1]) for (a0, a1), (b0, b1) in S]
    assert np.isclose(eq.clearance[0], min(gaps) - 2 * settler.strut_radius)
    assert eq.clearance[0] > 0.003
    _, eqr = random_batch
    assert np.median(eqr.clearance) > 0


def test_random_inputs_converge_within_stroke(settler, random_batch):
    u, eq = random_batch
    assert eq.converged.mean() >= 0.995
    r = settler.model.tendon_range[:40]
    beyond = np.maximum(eq.cylinder_length - r[:, 1], r[:, 0] - eq.cylinder_length)
    assert beyond.max() <= 1e-3
    assert np.all(eq.residual[eq.converged] < settler.tol)


def test_tip_cloud_is_a_cap_near_the_axis(settler, random_batch, coordinated):
    _, eq = random_batch
    eqc = settler.settle(coordinated)
    assert eqc.converged.all()
    tilt_c = _tilt_deg(eqc.tip)
    assert tilt_c.min() >= 25.0
    tilt_r = _tilt_deg(eq.tip[eq.converged])
    assert np.median(tilt_r) <= tilt_c.max() / 3


def test_redundancy_same_tip_different_posture(random_batch):
    _, eq = random_batch
    tip, mid = eq.tip[eq.converged], eq.nodes[eq.converged][:, 16:24]  # stage-2 nodes
    d = np.linalg.norm(tip[:, None] - tip[None], axis=-1)
    i, j = np.nonzero(np.triu(d < 0.005, 1))
    assert len(i) > 0
    posture = np.linalg.norm(mid[i] - mid[j], axis=-1).max(axis=1)
    assert posture.max() >= 0.020


def test_newton_matches_damped_dynamics(settler):
    """The static solve and plain damped time stepping reach the same equilibrium."""
    m = settler.model
    u = robot.sample_uniform(np.random.default_rng(7), 2)
    eq = settler.settle(u)
    d = mujoco.MjData(m)
    for k in range(2):
        mujoco.mj_resetDataKeyframe(m, d, 0)
        d.ctrl[:] = u[k]
        for _ in range(30000):
            mujoco.mj_step(m, d)
        tip = d.site_xpos[settler.site_ids[36:]].mean(axis=0)
        assert np.linalg.norm(tip - eq.tip[k]) < 1e-3
        assert np.abs(d.site_xpos[settler.site_ids] - eq.nodes[k]).max() < 2e-3


def test_dynamics_hold_a_newton_equilibrium(settler):
    u = robot.sample_uniform(np.random.default_rng(3), 1)
    eq, q = settler.settle(u, return_qpos=True)
    m = settler.model
    d = mujoco.MjData(m)
    d.qpos[:] = q[0]
    d.ctrl[:] = u[0]
    for _ in range(400):
        mujoco.mj_step(m, d)
    assert np.abs(d.site_xpos[settler.site_ids] - eq.nodes[0]).max() < 1e-5


def test_strut_interference_counts_interpenetrating_equilibria(settler, free_settler, coordinated):
    """The coordinated bends of the periphery press struts into each other: the contact-free model lets
    them pass through (2 of a 6 + 2 mix interpenetrate), the committed asset holds them at the soft
    contact's depth (none interpenetrate, both bends touch); the mid pose touches in neither."""
    from tensegrax import evaluate

    lo, hi = robot.paper_bounds()
    u = np.concatenate([np.repeat(((lo + hi) / 2)[None], 6, 0), coordinated[:2]])
    eq = free_settler.settle(u)
    assert np.all(eq.clearance[:6] > 0) and np.all(eq.clearance[6:] < -PENETRATION_TOL)
    assert np.all(eq.contact_force == 0)
    r = evaluate.strut_interference(free_settler, u, np.random.default_rng(0), n=64)
    assert r["sampled"] == 8 and r["n"] == 8 and r["fraction"] == 2 / 8 and r["touching"] == 0
    assert np.isclose(r["clearance_p50_mm"], 1e3 * eq.clearance[0])
    r = evaluate.strut_interference(settler, u, np.random.default_rng(0), n=64)
    assert r["n"] == 8 and r["fraction"] == 0 and r["touching"] == 2 / 8 and r["contact_force_max_n"] > 1


def test_strut_contact_keeps_struts_apart_and_leaves_clear_poses_alone(settler, free_settler, coordinated):
    """With contact (the committed asset) the coordinated bends converge with the struts touching, not
    passing through each other; the mid pose (clear by 5 mm) does not change."""
    assert settler.contact and not free_settler.contact  # what reproduce's results.json records
    lo, hi = robot.paper_bounds()
    u = np.concatenate([((lo + hi) / 2)[None], coordinated[:3]])
    free, touch = free_settler.settle(u), settler.settle(u)
    assert touch.converged.all()
    assert np.all(free.clearance[1:] < -0.003) and np.all(touch.clearance > -0.001)
    assert np.linalg.norm(touch.tip[0] - free.tip[0]) < 1e-5
    assert touch.contact_force[0] == 0 and np.all(touch.contact_force[1:] > 1)
    shift = np.linalg.norm(touch.tip[1:] - free.tip[1:], axis=1)
    assert np.all(shift > 1e-3)  # contact forces move the bent tip


def test_plain_dynamics_keep_struts_apart(settler, coordinated):
    """MuJoCo's own time stepping of the committed asset (not the project's settle), from keyframe 0, for
    random paper-range inputs and one-sided bends: at rest no two struts (any of the 190 pairs that share
    no node, not only the 30 contact candidates) overlap by more than 0.5 mm."""
    m = settler.model
    u = np.concatenate([robot.sample_uniform(np.random.default_rng(11), 4), coordinated[::2]])
    d = mujoco.MjData(m)
    for ui in u:
        mujoco.mj_resetDataKeyframe(m, d, 0)
        d.ctrl[:] = ui
        for _ in range(60):  # up to 60 x 1,000 steps of 0.5 ms, until at rest
            mujoco.mj_step(m, d, nstep=1000)
            if np.abs(d.qvel).max() < 1e-4:
                break
        assert np.abs(d.qvel).max() < 1e-4, "not at rest"
        x = d.site_xpos[settler.site_ids]
        ends = geo.build_topology().struts[STRUT_PAIRS]
        gap = segment_distance(x[ends[:, 0, 0]], x[ends[:, 0, 1]], x[ends[:, 1, 0]], x[ends[:, 1, 1]]) - 2 * settler.strut_radius
        assert gap.min() > -PENETRATION_TOL, f"struts overlap by {-1e3 * gap.min():.2f} mm"


def test_strut_contact_rejects_other_models():
    from tensegrax import assets

    with pytest.raises(ValueError, match="not the tensegrity asset"):
        assets.without_strut_contact("<mujoco/>")


@pytest.mark.parametrize("kw", [{"max_iter": 0}, {"max_iter": 2.5}, {"max_iter": True}, {"tol": 0.0},
                                {"tol": float("nan")}, {"tol": "1e-3"}, {"max_step": -0.1}, {"max_step": True},
                                {"max_step": float("inf")}])
def test_bad_settle_options_raise_at_construction(kw):
    """Both backends' settles refuse the same bad options, each naming the option."""
    from tensegrax.sim.mujoco_c import MujocoSettler
    from tensegrax.sim.options import MjxOptions

    name = next(iter(kw))
    with pytest.raises(ValueError, match=name):
        MujocoSettler(**kw)
    with pytest.raises(ValueError, match=name):
        MjxOptions(**kw)


def test_bad_c_jacobian_is_refused():
    from tensegrax.sim.mujoco_c import MujocoSettler

    for bad in ("colored", "", None, 1):
        with pytest.raises(ValueError, match="jacobian must be one of"):
            MujocoSettler(jacobian=bad)
    assert MujocoSettler(nthread=2).jacobian == "coloured" and MujocoSettler(nthread=8).jacobian == "mujoco"


def test_coloured_jacobian_is_mjd_inverse_fds(settler):
    """The coloured forward differences (41 force evaluations) give mjd_inverseFD's matrix (113) to round-off,
    at the start pose and at equilibria with and without strut contact, and the same settles."""
    from tensegrax.sim.mujoco_c import MujocoSettler

    a, b = MujocoSettler(nthread=1, jacobian="mujoco"), MujocoSettler(nthread=1, jacobian="coloured")
    u = robot.sample_uniform(np.random.default_rng(7), 24)
    eq, q = a.settle(u, return_qpos=True)
    touching = eq.contact_force > 0
    assert touching.any() and (~touching).any()
    d, K = mujoco.MjData(a.model), np.zeros((a.model.nv, a.model.nv))
    for i in range(len(u)):
        for qq in (q[i], a.qpos_ref):
            d.qpos[:], d.ctrl[:] = qq, u[i]
            a.residual(d)
            A, B = a.tangent_stiffness(d, K), b.tangent_stiffness(d, K)
            assert np.abs(A - B).max() <= 1e-12 * np.abs(A).max()
            assert np.array_equal(d.qpos, qq)  # d is left at its own qpos
    eb = b.settle(u)
    assert np.array_equal(eb.iterations, eq.iterations) and np.array_equal(eb.converged, eq.converged)
    assert np.abs(eb.tip - eq.tip).max() < 1e-9


def test_stiffness_pattern_covers_the_pairs_mujoco_collides():
    """The C backend's contact candidates hold every pair MJX's collision filter (MuJoCo's rules) keeps; a
    model colliding by contype/conaffinity gets its pairs from those bits."""
    from tensegrax import assets
    from tensegrax.sim.common import candidate_contact_pairs
    from tensegrax.sim.mjx_physics import contact_pairs

    m = mujoco.MjModel.from_xml_string(assets.model_xml())
    cand = {tuple(sorted(p)) for p in candidate_contact_pairs(m).tolist()}
    assert {tuple(sorted(p)) for p in contact_pairs(m).tolist()} <= cand and len(cand) == 30
    free = mujoco.MjModel.from_xml_string(assets.without_strut_contact(assets.model_xml()))
    assert len(candidate_contact_pairs(free)) == len(contact_pairs(free)) == 0
    xml = """<mujoco><worldbody><body><freejoint/><geom size=".1"/></body><body pos="1 0 0"><freejoint/>
             <geom size=".1"/></body><body pos="2 0 0"><freejoint/><geom size=".1" contype="2" conaffinity="2"/>
             </body></worldbody></mujoco>"""
    two = mujoco.MjModel.from_xml_string(xml)
    assert {tuple(p) for p in candidate_contact_pairs(two).tolist()} == {(0, 1)}
    assert {tuple(p) for p in contact_pairs(two).tolist()} <= {(0, 1)}
