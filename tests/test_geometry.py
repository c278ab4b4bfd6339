import numpy as np

from tensegrax import formfind
from tensegrax import geometry as geo


def test_topology_counts_and_degrees(topo):
    assert topo.struts.shape == (20, 2) and topo.cylinders.shape == (40, 2) and topo.cables.shape == (40, 2)
    strut_deg = np.bincount(topo.struts.ravel(), minlength=40)
    tens_deg = np.bincount(np.concatenate([topo.cylinders.ravel(), topo.cables.ravel()]), minlength=40)
    assert np.all(strut_deg == 1)  # class 1: no two struts share a node
    assert np.all(tens_deg == 4)
    # cylinders of layer k join nodes of stage k only
    for c, (a, b) in enumerate(topo.cylinders):
        assert topo.node_stage[a] == topo.node_stage[b] == c // 8


def test_form_finding_is_an_exact_equilibrium(params, topo, formfound):
    ff = formfound
    assert ff.residual_force < 1e-8
    assert ff.residual_length < 1e-9
    L = np.linalg.norm(ff.nodes[topo.struts[:, 1]] - ff.nodes[topo.struts[:, 0]], axis=1)
    np.testing.assert_allclose(L, np.repeat(params.strut_lengths, 4), atol=1e-9)
    assert ff.cable_tension.min() >= params.min_cable_tension * 0.99
    assert ff.strut_compression.min() > 0
    # recompute the net force independently of the solver
    pr = formfind._Problem(params, topo)
    f = pr.net_force(ff.nodes, ff.cable_tension, ff.strut_compression)
    radial = np.sum(f[:4] * pr.base_dir, axis=1)
    assert np.abs(f[4:]).max() < 1e-8 and np.abs(radial).max() < 1e-8
    assert 1.15 < ff.nodes[:, 2].max() < 1.40


def test_analytic_jacobian_matches_finite_differences(params, topo):
    pr = formfind._Problem(params, topo)
    rng = np.random.default_rng(0)
    v = pr.pack(pr.target + 0.01 * rng.normal(size=(40, 3)), rng.uniform(10, 50, 40), rng.uniform(50, 100, 20))
    np.testing.assert_allclose(pr.hard_jac(v), formfind._jac(pr.hard, v), atol=1e-5)
    np.testing.assert_allclose(pr.soft_jac(v), formfind._jac(pr.soft, v), atol=1e-5)


def test_reference_is_prestress_stable(params, topo, formfound):
    ev = formfind.tangent_stiffness(params, topo, formfound)
    assert ev[0] > 0.1, ev[:4]


def test_pure_constant_force_cylinders_would_sway(params, topo, formfound):
    """Documents why the cylinders carry a lumped air stiffness (docs/model.md, Stability)."""
    import dataclasses

    p0 = dataclasses.replace(params, cylinder_stiffness=0.0)
    assert formfind.tangent_stiffness(p0, topo, formfound)[0] < 0


def test_mass_budget(params):
    assert abs(geo.total_mass(params) - 3.9) <= 0.3
