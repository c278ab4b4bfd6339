import re

import mujoco
import numpy as np

from tensegrax import assets


def test_asset_is_regenerated_identically():
    """The committed asset is what the generator makes here, up to the BLAS kernels' rounding (assets.xml_differences)."""
    gen, committed = assets.generate_xml(), assets.model_xml()
    assert assets.xml_differences(gen, committed) == [], "run `python scripts/build_model.py` and commit the asset"
    # the tolerance still sees a real change: 1 um on a strut's position, 1e-5 on a stiffness, a renamed body
    def bump(attr, change):
        m = re.search(attr + r'="(-?\d+\.\d+)', committed)  # its first number
        return committed[:m.start(1)] + repr(change(float(m.group(1)))) + committed[m.end(1):]

    assert assets.xml_differences(bump(r'<body name="strut\d\d" pos', lambda x: x + 1e-6), committed)
    assert assets.xml_differences(bump("stiffness", lambda x: x * (1 + 1e-5)), committed)
    assert assets.xml_differences(committed.replace('name="strut00"', 'name="strut0"'), committed)
    assert len(assets.xml_differences(committed, committed + "<x/>")) == 1


def test_model_facts(settler):
    m = settler.model
    struts = [b for b in range(m.nbody) if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b).startswith("strut")]
    assert len(struts) == 20
    assert m.nu == 40 and m.ntendon == 80
    assert abs(m.body_mass.sum() - 3.9) <= 0.3
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    x = d.site_xpos[settler.site_ids]
    from tensegrax import geometry as geo

    topo = geo.build_topology()
    L = np.linalg.norm(x[topo.struts[:, 1]] - x[topo.struts[:, 0]], axis=1)
    np.testing.assert_allclose(L[:4], 0.35, atol=1e-3)
    np.testing.assert_allclose(L[4:], 0.30, atol=1e-3)
    # actuators pull: force = -p * bore area
    area16, area10 = np.pi * 0.008**2, np.pi * 0.005**2
    np.testing.assert_allclose(m.actuator_gainprm[:24, 0], -area16 * 1e6, rtol=1e-6)
    np.testing.assert_allclose(m.actuator_gainprm[24:, 0], -area10 * 1e6, rtol=1e-6)
    # cables are tension-only (deadband from 0), cylinder stroke 45 mm
    np.testing.assert_array_equal(m.tendon_lengthspring[40:, 0], 0.0)
    np.testing.assert_allclose(np.diff(m.tendon_range[:40], axis=1), 0.045, atol=1e-9)
    # strut contact on: the six frictionless capsule pairs of each stage, nothing else collides
    assert not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert m.npair == 30 and np.all(m.pair_dim == 1) and not np.any(m.geom_contype | m.geom_conaffinity)
    pairs = {tuple(sorted((int(a), int(b)))) for a, b in zip(m.pair_geom1, m.pair_geom2)}
    assert pairs == {(m.geom(f"g{a:02d}").id, m.geom(f"g{b:02d}").id) for a, b in geo.contact_strut_pairs()}


def test_reference_pose_is_a_stable_equilibrium(settler):
    m = settler.model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    r = settler.residual(d)
    assert np.abs(r).max() < 1e-4
    K = np.zeros((m.nv, m.nv))
    assert settler._stable(d, K)
    # tangent stiffness: 20 spin null modes, everything else positive
    mujoco.mjd_inverseFD(m, d, 1e-7, True, K, None, None, None, None, None, None)
    ev = np.linalg.eigvalsh(0.5 * (K + K.T))
    assert np.sum(np.abs(ev) < 1e-3) == 20
    assert ev[20] > 0.05


def test_dynamics_hold_the_reference_pose(settler):
    m = settler.model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    x0 = d.site_xpos[settler.site_ids].copy()
    for _ in range(1000):
        mujoco.mj_step(m, d)
    assert np.abs(d.site_xpos[settler.site_ids] - x0).max() < 1e-6
