"""Refined inverse kinematics: from the small preset's model to the simulator's tips within a millimetre."""
import json
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from tensegrax import cli, evaluate, ik, robot
from tensegrax import geometry as geo
from tensegrax.sim.implicit import ImplicitEquilibrium
from tensegrax.sim.mujoco_c import MujocoSettler

LO, HI = robot.paper_bounds()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The small preset's model 0 (600 random equilibria, 100 epochs): an active-learn folder of no rounds."""
    out = tmp_path_factory.mktemp("ik") / "al"
    assert cli.main(["active-learn", "--preset", "small", "--rounds", "0", "--backend", "mujoco", "--quiet",
                     "--out", str(out)]) == 0
    return out


def _reachable(settler, n_random: int, n_bend: int, seed: int = 0):
    """Tips of settled random inputs and of coordinated bends (evaluate's reference-set kinds)."""
    rng = np.random.default_rng(seed)
    mid = settler.settle(0.5 * (LO + HI)[None])
    az = evaluate.cylinder_azimuths(mid.nodes[0], geo.build_topology().cylinders)
    u = np.vstack([robot.sample_uniform(rng, n_random) if n_random else np.zeros((0, 40)),
                   evaluate.coordinated_pressures(rng.uniform(0, 2 * np.pi, n_bend), rng.uniform(0.3, 1.0, n_bend),
                                                  (LO, HI), az)])
    eq = settler.settle(u)
    return eq.tip[eq.converged]


@pytest.mark.slow
def test_refined_ik_reaches_reachable_targets_within_a_millimetre(run):
    s = MujocoSettler(nthread=2)
    targets = _reachable(s, 35, 15)
    cfg, params, u_data = ik.load_model(run)
    import jax

    u0 = np.asarray(evaluate.vae_inverse_fn(cfg, params, u_data, n_samples=4)(targets, jax.random.PRNGKey(0)))
    res = ik.refine(ImplicitEquilibrium(s), targets, u0, (LO, HI))
    assert np.nanmedian(res["error_mm_start"]) > 10  # the VAE alone is centimetres off
    best = np.nanmin(res["error_mm"], axis=1)
    assert np.mean(best < 1.0) >= 0.99, np.sort(best)[-5:]
    assert np.all((res["u"] >= LO - 1e-9) & (res["u"] <= HI + 1e-9))  # inside the valve box
    # the reported tips are the simulator's: re-settling the returned pressures gives them back. From the
    # reference pose a bend with struts pressing hard on each other can take 139 Newton iterations (measured,
    # 2026-12-20: one of these 50, with 26.6 N of contact force, did not converge within the default 60 and
    # converged in 139 to the refined tip, within 1e-6 mm), so the re-settle gets a budget of 150
    eq = MujocoSettler(nthread=2, max_iter=150).settle(res["u"][:, 0])
    assert eq.converged.all()
    np.testing.assert_allclose(eq.tip, res["tip"][:, 0], atol=1e-5)


@pytest.mark.slow
def test_refined_postures_differ_at_the_same_tip(run):
    """Fig. 6's claim made exact: several postures, mid-bodies >= 20 mm apart, tips within 1 mm."""
    s = MujocoSettler(nthread=2)
    targets = _reachable(s, 0, 3, seed=1)
    cfg, params, u_data = ik.load_model(run)
    import jax

    u0 = np.asarray(evaluate.vae_inverse_fn(cfg, params, u_data, n_samples=8)(targets, jax.random.PRNGKey(1)))
    res = ik.refine(ImplicitEquilibrium(s), targets, u0, (LO, HI), ik.RefineConfig(spread=0.05, iterations=25))
    mid = ik._mid_body(res["nodes"])
    spreads = []
    for t in range(len(targets)):
        good = res["error_mm"][t] <= 1.0
        assert good.sum() >= 2
        spreads.append(ik.posture_spread(res["nodes"][t:t + 1, good], mid)[0])
    assert sum(x >= 20.0 for x in spreads) >= 2, spreads  # measured 19, 62 and 48 mm (three bends)


def test_gn_step_stays_in_the_box_and_lowers_the_linear_error():
    rng = np.random.default_rng(0)
    J = rng.normal(size=(64, 3, 40)) * 0.05
    u = rng.uniform(LO, HI, size=(64, 40))
    u[:8, :10] = LO[:10]  # some channels on a bound
    e = rng.normal(size=(64, 3)) * 0.01
    new = np.asarray(ik.gn_step(jnp.asarray(J, jnp.float32), jnp.asarray(e, jnp.float32), jnp.asarray(u, jnp.float32),
                                jnp.asarray(LO, jnp.float32), jnp.asarray(HI, jnp.float32), jnp.zeros((64, 40)),
                                0.1, jnp.full(64, 1e-6)))
    assert np.all((new >= LO - 1e-6) & (new <= HI + 1e-6))
    lin = np.linalg.norm(e - np.einsum("nic,nc->ni", J, new - u), axis=1)
    assert np.all(lin < np.linalg.norm(e, axis=1))


def test_gn_steps_of_a_shrinking_batch_compile_a_few_shapes_once():
    """refine's steps pad the active samples to a power of two (ik._gn_padded): each row's step is gn_step's on
    that row alone, and batches of 1-40 rows compile four shapes (8, 16, 32 and 64 rows), not forty."""
    rng = np.random.default_rng(1)
    J = rng.normal(size=(40, 3, 40)) * 0.05
    u = rng.uniform(LO, HI, size=(40, 40))
    e, pull, mu = rng.normal(size=(40, 3)) * 0.01, rng.normal(size=(40, 40)) * 1e-3, np.full(40, 1e-4)
    box = (jnp.asarray(LO, jnp.float32), jnp.asarray(HI, jnp.float32))
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    whole = np.asarray(ik.gn_step(f32(J), f32(e), f32(u), *box, f32(pull), 0.1, f32(mu)), float)
    before = ik.gn_step._cache_size()
    for n in range(1, 41):
        got = ik._gn_padded(J[:n], e[:n], u[:n], box, pull[:n], 0.1, mu[:n])
        assert got.shape == (n, 40)
        np.testing.assert_allclose(got, whole[:n], rtol=1e-5, atol=1e-6)
    assert ik.gn_step._cache_size() - before <= 4  # (fewer where other tests compiled some of them already)
    assert [ik._bucket(n) for n in (1, 8, 9, 16, 17, 128, 129)] == [8, 8, 16, 16, 32, 128, 256]


@pytest.mark.parametrize("bad", [dict(iterations=-1), dict(chunk=0), dict(tol_mm=float("nan")), dict(max_step=0.0),
                                 dict(spread=-1.0), dict(iterations=2.5), dict(halvings=True)])
def test_refine_config_refuses_bad_values(bad):
    with pytest.raises(ValueError, match="RefineConfig"):
        ik.RefineConfig(**bad)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "tensegrax.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("args, msg", [
    (["--model", "/nonexistent/run", "--target", "0", "0", "1"], "not an active-learn or reproduce folder"),
    (["--model", ".", "--target", "0", "0", "nan"], "finite"),
    (["--model", "."], "one of --target"),
    (["--model", ".", "--targets", "/nonexistent.csv"], "no such file"),
    (["--model", ".", "--target", "0", "0", "1", "--postures", "0"], "--postures"),
    (["--model", ".", "--target", "0", "0", "1", "--project", "-1"], "--project must be >= 0"),
])
def test_ik_cli_refuses_bad_input_in_one_line(tmp_path, args, msg):
    r = _cli("ik", *args)
    assert r.returncode != 0
    assert msg in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_ik_cli_refuses_a_file_of_the_wrong_shape(tmp_path):
    f = tmp_path / "t.csv"
    f.write_text("0.1,0.2\n0.3,0.4\n")
    before = f.read_bytes()
    r = _cli("ik", "--model", str(tmp_path), "--targets", str(f))
    assert r.returncode != 0 and "three coordinates" in r.stderr and "Traceback" not in r.stderr
    assert f.read_bytes() == before
    for name, text, msg in (("empty.txt", "", "holds no targets"), ("ragged.txt", "0 0 1.2\n0.1 0.1\n",
                            "the number of columns changed from 3 to 2 at row 2")):
        (tmp_path / name).write_text(text)  # numpy's warning on an empty file, its advice on usecols: left out
        r = _cli("ik", "--model", str(tmp_path), "--targets", str(tmp_path / name))
        err = r.stderr.strip()
        assert r.returncode != 0 and err.endswith(msg) and len(err.splitlines()) == 1, err


@pytest.mark.slow
def test_ik_cli_json_gives_refined_solutions_best_first(run, tmp_path):
    s = MujocoSettler(nthread=2)
    targets = _reachable(s, 2, 0, seed=2)
    f = tmp_path / "targets.txt"
    np.savetxt(f, targets)
    r = _cli("ik", "--model", str(run), "--targets", str(f), "--postures", "3", "--refine", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert len(out) == 2
    for o, t in zip(out, targets):
        np.testing.assert_allclose(o["target"], t)
        errs = [x["error_mm"] for x in o["solutions"]]
        assert len(errs) == 3 and errs == sorted(errs) and errs[0] < 1.0
        best = o["solutions"][0]
        assert len(best["u"]) == 40
        assert np.linalg.norm(np.array(best["tip"]) - t) * 1e3 == pytest.approx(best["error_mm"], abs=1e-2)


class _OffsetRobot:
    """The simulator with its tips moved by a fixed offset: a robot that differs from the model."""

    def __init__(self, offset):
        self.inner = robot.SimRobot(backend="mujoco", nthread=2)
        self.bounds, self.offset, self.calls = self.inner.bounds, np.asarray(offset), 0

    def measure(self, u):
        self.calls += 1
        m = self.inner.measure(u)
        return robot.Measurement(y=m.y + self.offset, settled=m.settled, info={})


@pytest.mark.slow
def test_reach_corrects_a_robot_that_differs_from_the_model(run):
    s = MujocoSettler(nthread=2)
    target = _reachable(s, 1, 0, seed=3)[0]
    cfg, params, u_data = ik.load_model(run)
    import jax

    u0 = np.asarray(evaluate.vae_inverse_fn(cfg, params, u_data, n_samples=1)(target[None], jax.random.PRNGKey(0)))[0, 0]
    rob = _OffsetRobot([0.004, -0.003, 0.002])  # 5.4 mm off the simulator
    out = ik.reach(rob, ImplicitEquilibrium(s), target, u0, corrections=3, tol_mm=1.0)
    errs = [st["error_mm"] for st in out["steps"]]
    assert errs[0] > 10 and out["error_mm"] <= 1.0 and len(errs) <= 4, errs
    # the robot's own tip is on the target, so the simulator's is off by the robot's offset
    assert np.linalg.norm(s.settle(out["u"][None]).tip[0] + rob.offset - target) * 1e3 <= 1.0


@pytest.mark.slow
def test_reach_through_the_dds_emulator_within_2_mm(run):
    pytest.importorskip("cyclonedds")
    target = _reachable(MujocoSettler(nthread=2), 1, 0, seed=4)[0]
    dom = int(np.random.default_rng().integers(30, 200))
    r = _cli("reach", "--model", str(run), "--target", *map(str, target), "--robot", "emulator", "--closed-loop", "3",
             "--domain", str(dom), "--tol-mm", "2")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["robot"] == "emulator" and out["corrections"] <= 3 and out["reached"]
    assert out["errors_mm"][0] > 10 and out["error_mm"] <= 2.0, out["errors_mm"]
    assert all((lo - 1e-9 <= x <= hi + 1e-9) for x, lo, hi in zip(out["u"], LO, HI))


@pytest.mark.slow
def test_reach_says_when_the_target_is_not_reached(run):
    """A target 5 m up, beyond the 1.3 m tower: the best tip is still printed (stdout), and the miss is a
    one-line note and exit status 3, so a script does not take it for a reached target."""
    r = _cli("reach", "--model", str(run), "--target", "0", "0", "5", "--robot", "sim", "--closed-loop", "1")
    assert r.returncode == 3, r.stderr
    out = json.loads(r.stdout)
    assert not out["reached"] and out["error_mm"] > 3000 and out["corrections"] == 1
    err = r.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1 and "more than --tol-mm 1" in err, err


def test_reach_cli_refuses_bad_input(tmp_path):
    r = _cli("reach", "--model", str(tmp_path), "--target", "0", "0", "1", "--closed-loop", "-1")
    assert r.returncode != 0 and "--closed-loop" in r.stderr and "Traceback" not in r.stderr
    r = _cli("reach", "--model", str(tmp_path), "--target", "0", "0", "1")
    assert r.returncode != 0 and "not an active-learn or reproduce folder" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.slow  # ~10 s (the IFT Jacobians compile): the everyday tier keeps under 5 minutes
def test_refine_leaves_a_posture_whose_jacobian_is_not_finite_where_it_is():
    """A singular tangent stiffness gives dy/du of NaN: that posture takes no step (no NaN pressures reach the
    settle) while the others are refined as usual."""
    s = MujocoSettler(nthread=2)
    ie = ImplicitEquilibrium(s)
    u0 = np.stack([0.5 * (LO + HI), LO + 0.3 * (HI - LO)])[:, None]  # [T=2, K=1, 40]
    targets = s.settle(LO + 0.35 * (HI - LO)[None]).tip.repeat(2, 0)

    class NaNFirst:  # ie with the first posture's Jacobians not finite
        settler, predict = ie.settler, ie.predict

        def jacobians(self, q, u):
            out = [np.array(a, float) for a in ie.jacobians(q, u)]
            bad = np.all(np.isclose(u, u0[0, 0]), axis=1)
            for a in out:
                a[bad] = np.nan
            return tuple(out)

    res = ik.refine(NaNFirst(), targets, u0, (LO, HI), ik.RefineConfig(iterations=4, chunk=2))
    np.testing.assert_array_equal(res["u"][0, 0], u0[0, 0])  # not moved
    assert res["iterations"][0, 0] == 0 and res["iterations"][1, 0] > 0
    assert res["error_mm"][1, 0] < res["error_mm_start"][1, 0]


def test_the_cli_offers_the_models_ik_loads():
    from tensegrax import cli_ik

    assert cli_ik.MODELS == ik.MODELS
    assert cli_ik.PROJECT_STEPS == ik.PROJECT_STEPS


def test_refinement_settles_start_at_the_predicted_pose_on_every_backend_that_takes_starts():
    """Both backends take starts, so refinement settles a trial from its first-order predicted pose on MJX too
    (from the reference pose there a bend took 25 Newton iterations, from the prediction 1-3); a settler
    without ``qpos0`` settles from its own start."""
    from tensegrax.sim.common import takes_starts
    from tensegrax.sim.mjx import MjxSettler

    assert takes_starts(MujocoSettler) and takes_starts(MjxSettler)
    seen = []

    class Starts:
        def settle(self, u, return_qpos=False, qpos0=None):
            seen.append(qpos0)
            raise StopIteration

    class NoStarts:
        def settle(self, u, return_qpos=False):
            seen.append("none")
            raise StopIteration

    q0 = np.zeros((1, 3))
    for s in (Starts(), NoStarts()):
        with pytest.raises(StopIteration):
            ik._settle(s, np.zeros((1, 40)), q0)
    assert seen[0] is q0 and seen[1] == "none"


@pytest.mark.slow  # ~60 s on 2 cores: two MJX settle programs and the implicit Jacobians
def test_refinement_on_mjx_reaches_a_bend_settling_from_predicted_poses(coordinated):
    """Refinement on the MJX settle (one batch shape: two programs) reaches a one-sided bend's tip from
    perturbed pressures within 1 mm, its trial settles started at the predicted poses and done in a few
    Newton iterations (from the reference pose the same bends take 64-122)."""
    from tensegrax.sim.mjx import MjxSettler

    s = MjxSettler(batch_sizes=(4,))
    lo, hi = robot.paper_bounds()
    eq = s.settle(coordinated[:1])
    assert eq.converged.all()
    u0 = np.clip(coordinated[:1, None] + np.array([0.03, -0.03])[None, :, None], lo, hi)  # [1, 2, 40]
    its, inner = [], s.settle

    def spy(u, clip=False, return_qpos=False, qpos0=None):
        out = inner(u, clip=clip, return_qpos=return_qpos, qpos0=qpos0)
        if qpos0 is not None:
            its.append(out[0].iterations)
        return out

    s.settle = spy
    res = ik.refine(ImplicitEquilibrium(s), eq.tip, u0, (lo, hi))
    assert np.all(res["error_mm"] < 1.0), res["error_mm"]
    assert its and np.mean(np.concatenate(its)) < 10, its
