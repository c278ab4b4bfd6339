"""Evaluation metrics on cases with known answers, and the small-preset reproduce end to end."""
import dataclasses
import json

import jax
import numpy as np
import pytest

from tensegrax import cli, evaluate as ev, geometry as geo, pipeline, reproduction, robot, scratch, store


def _grid(n=10, voxel=ev.VOXEL):
    """Tips at the centres of an n x n x 2 block of voxels."""
    i, j, k = np.meshgrid(np.arange(n), np.arange(n), np.arange(2), indexing="ij")
    return (np.stack([i, j, k], -1).reshape(-1, 3) + 0.5) * voxel


def test_coverage_of_half_the_reference_set_is_one_half():
    ref = _grid()
    half = ref[ref[:, 0] < 5 * ev.VOXEL]  # 5 of 10 columns
    dup = np.concatenate([half, half + 0.1 * ev.VOXEL, [[np.nan, 0, 0]]])  # duplicates and NaN change nothing
    assert ev.coverage(dup, ref) == pytest.approx(0.5)
    assert ev.coverage(ref, ref) == 1.0 and ev.coverage(ref + 100.0, ref) == 0.0
    assert ev.occupied_voxels(dup) == len(half)
    with pytest.raises(ValueError, match="empty"):
        ev.coverage(half, ref[:0])


def test_voxel_keys_count_each_voxel_once_on_both_sides_of_every_axis():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(5000, 3)) * 0.5  # tips on both sides of the origin on every axis
    rows = np.unique(np.floor(y / ev.VOXEL).astype(np.int64), axis=0)  # the voxels, counted as rows
    assert ev.occupied_voxels(y) == len(rows)
    # voxels that differ in one index only are told apart, also across an axis' sign
    pair = np.array([[-0.5, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, -0.5, 0.0], [0.0, 0.0, -0.5]]) * ev.VOXEL
    assert ev.occupied_voxels(pair) == 4 and ev.coverage(pair[:2], pair) == 0.5
    with pytest.raises(ValueError, match="within"):
        ev.occupied_voxels([[1e5, 0.0, 0.0]])  # beyond the packed keys' range


def test_target_support_counts_tips_within_the_radius():
    rng = np.random.default_rng(1)
    targets = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 0.9], [0.0, -0.5, 0.9]])
    d = rng.normal(size=(3, 40, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    dist = np.linspace(0.001, 0.099, 40)  # 20 of 40 within 0.05 m of each target
    y = (targets[:, None] + d * dist[None, :, None]).reshape(-1, 3)
    y = np.concatenate([y, [[np.nan, 0.0, 1.0]], targets[:1] + [0.0, 0.0, 0.2]])  # NaN and far tips count 0
    np.testing.assert_array_equal(ev.target_support(y, targets, 0.05), [20, 20, 20])
    np.testing.assert_array_equal(ev.target_support(y, targets, 0.1), [40, 40, 40])
    np.testing.assert_array_equal(ev.target_support(y[:0], targets), [0, 0, 0])
    with pytest.raises(ValueError, match="radius"):
        ev.target_support(y, targets, 0.0)
    with pytest.raises(ValueError, match=r"\[K, 3\]"):
        ev.target_support(y, targets[:, :2])


def test_shell_is_the_periphery_in_every_azimuth():
    rng = np.random.default_rng(0)
    phi, r = rng.uniform(-np.pi, np.pi, 4000), np.sqrt(rng.uniform(0, 1, 4000)) * 0.5
    y = np.stack([r * np.cos(phi), r * np.sin(phi), np.ones_like(r)], 1)
    sh = ev.shell_points(y, frac=0.75)
    assert ev.radial(y[sh]).min() >= 0.75 * 0.45 and ev.radial(y[~sh]).max() < 0.5
    assert 0.3 < sh.mean() < 0.5  # area fraction of the ring 0.75..1: 1 - 0.5625
    only_centre = y[~sh]
    # the centre points reach only the shell voxels on the shell's inner boundary
    key = lambda a: {tuple(v) for v in np.floor(a / ev.VOXEL).astype(int)}
    boundary = len(key(y[sh]) & key(only_centre)) / len(key(y[sh]))
    assert ev.coverage(only_centre, y, ref_mask=sh) == pytest.approx(boundary) and boundary < 0.2
    assert ev.coverage(only_centre, y) == pytest.approx(len(key(only_centre)) / len(key(y)))


def test_ring_targets_are_reference_tips_in_rings_from_the_axis_to_the_rim():
    rng = np.random.default_rng(0)
    phi, r = rng.uniform(-np.pi, np.pi, 3000), rng.uniform(0, 0.6, 3000) ** 1.5
    y = np.stack([r * np.cos(phi), r * np.sin(phi), np.ones_like(r)], 1)
    ref = ev.ReferenceSet(y=y, u=np.zeros((3000, 40)), kind=np.zeros(3000, int))
    rings, t, k = ev.ring_targets(ref, np.random.default_rng(1), n_rings=6, per_ring=8)
    assert rings.shape == (6, 2) and rings[0, 0] == 0 and np.isclose(rings[-1, 1], r.max())
    assert np.all(np.bincount(k, minlength=6) == 8)
    assert all(any(np.array_equal(ti, yi) for yi in y) for ti in t)  # drawn from the reference set
    rt = ev.radial(t)
    assert np.all((rt >= rings[k, 0]) & (rt < rings[k, 1]))
    few = ev.ReferenceSet(y=y[:5], u=np.zeros((5, 40)), kind=np.zeros(5, int))  # rings with < 8 tips: all of them
    assert len(ev.ring_targets(few, np.random.default_rng(1), n_rings=6, per_ring=8)[1]) == 5


@pytest.fixture(scope="module")
def small_ref(settler):
    b = robot.paper_bounds()
    mid = settler.settle(0.5 * (b[0] + b[1])[None])
    az = ev.cylinder_azimuths(mid.nodes[0], geo.build_topology().cylinders)
    return ev.reference_set(settler, b, az, np.random.default_rng(1), n_random=48, n_azimuth=8, n_amp=2), az


def test_reference_set_reaches_beyond_random_samples(small_ref):
    ref, _ = small_ref
    r = ev.radial(ref.y)
    assert ref.kind.sum() == 32 and len(ref.y) == 80  # all converged
    assert r[ref.kind == 1].max() > 1.5 * r[ref.kind == 0].max()


def test_reference_in_chunks_resumes_after_a_kill_and_equals_one_settle(small_ref, settler, tmp_path):
    """reproduce's reference set (reproduction.build_reference) is measured in resumable chunks: a kill after
    two chunks keeps them, the rerun measures only the rest, and the result is evaluate.reference_set's."""

    class Counting(robot.SimRobot):  # the simulated robot, counting its calls; raises on call ``fail_at``
        def __init__(self, fail_at=None):
            self.settler, self.bounds, self.calls, self.fail_at = settler, robot.paper_bounds(), [], fail_at

        def measure(self, u):
            if len(self.calls) == self.fail_at:
                raise RuntimeError("killed")
            self.calls.append(len(u))
            return super().measure(u)

    _, az = small_ref
    preset = pipeline.get_preset("small", ref_random=48, ref_azimuths=8, ref_amplitudes=2, chunk=32)
    folder = tmp_path / "eval"
    first = Counting(fail_at=2)
    with pytest.raises(RuntimeError, match="killed"):
        reproduction.build_reference(first, preset, az, 3, folder, "key1", progress=False)
    assert first.calls == [32, 32] and not (folder / "reference.npz").exists()
    stale = folder / "reference_settles_key0.partial.npz"  # another key's chunks
    stale.write_bytes(b"")
    again = Counting()
    ref = reproduction.build_reference(again, preset, az, 3, folder, "key1", progress=False)
    assert again.calls == [16]  # 80 inputs: only the last chunk is measured again
    assert sorted(f.name for f in folder.iterdir()) == ["reference.npz"]  # chunks and the stale file gone
    one = ev.reference_set(settler, robot.paper_bounds(), az, np.random.default_rng(3 + 7), 48, 8, 2)
    for a, b in ((ref.y, one.y), (ref.u, one.u), (ref.kind, one.kind)):
        np.testing.assert_array_equal(a, b)
    back = store.load_reference(folder / "reference.npz", "key1")
    np.testing.assert_array_equal(back.y, one.y)


def test_perfect_inverse_model_has_no_ik_error(small_ref, settler):
    """An 'inverse model' that returns the pressures that reached each target, from the simulator itself."""
    ref, _ = small_ref
    targets, u_true, periph = ev.ik_targets(ref, n_centre=4, n_periphery=4)
    assert periph.sum() == 4 and ev.radial(targets[periph]).min() > ev.radial(targets[~periph]).max()
    perfect = lambda y, key: np.repeat(u_true[:, None], 3, axis=1)
    res = ev.feedforward_ik(perfect, targets, settler, robot.paper_bounds(), key=None)
    assert res["error_mm"].max() < 1e-3 and res["sample_error_mm"].max() < 1e-3
    assert np.all(res["settled_fraction"] == 1.0)
    # a biased model: every decoded pressure vector is the mid-range one -> error = distance to that tip
    b = robot.paper_bounds()
    mid = lambda y, key: np.broadcast_to(0.5 * (b[0] + b[1]), (len(y), 2, 40))
    res = ev.feedforward_ik(mid, targets, settler, b, key=None)
    tip_mid = settler.settle(0.5 * (b[0] + b[1])[None]).tip[0]
    np.testing.assert_allclose(res["error_mm"], 1e3 * np.linalg.norm(tip_mid - targets, axis=1), rtol=1e-6)


def test_a_target_with_no_settled_sample_gives_nan_without_a_warning():
    """feedforward_ik: a target none of whose decoded samples settled has NaN errors and settled fraction 0,
    and numpy's "Mean of empty slice" does not reach the user's console; the other targets are unchanged."""
    import warnings
    from types import SimpleNamespace

    class Stub:  # the tip is u's first three entries; rows whose first entry is 9 do not settle
        def settle(self, u):
            return SimpleNamespace(tip=u[:, :3], converged=u[:, 0] != 9, clearance=np.full(len(u), 1e-3))

    targets = np.array([[0.1, 0.2, 0.3], [0.0, 0.0, 1.0]])
    u = np.zeros((2, 2, 40))
    u[0, :, :3] = [[0.1, 0.2, 0.35], [0.1, 0.2, 0.45]]
    u[1, :, 0] = 9
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = ev.feedforward_ik(lambda y, key: u, targets, Stub(), (np.zeros(40), np.full(40, 10.0)), key=None)
    np.testing.assert_allclose(res["mean_tip"][0], [0.1, 0.2, 0.4])
    np.testing.assert_allclose(res["error_mm"][0], 100.0)
    np.testing.assert_allclose(res["sample_error_mm"][0], 100.0)
    assert np.all(np.isnan(res["mean_tip"][1])) and np.isnan(res["error_mm"][1]) and np.isnan(res["sample_error_mm"][1])
    np.testing.assert_array_equal(res["settled_fraction"], [1.0, 0.0])


def test_strut_interference_without_converged_rows_has_no_statistics():
    """A sample where nothing converged reports n = 0 and NaN statistics, not a fraction of nothing."""
    from types import SimpleNamespace

    class Stub:  # settles every row as non-converged, clearance 1 mm
        def settle(self, u):
            return SimpleNamespace(clearance=np.full(len(u), 1e-3), contact_force=np.zeros(len(u)),
                                   converged=np.zeros(len(u), bool))

    r = ev.strut_interference(Stub(), np.zeros((5, 40)), np.random.default_rng(0), n=3)
    assert r["sampled"] == 3 and r["n"] == 0
    assert all(np.isnan(r[k]) for k in ("fraction", "touching", "clearance_p1_mm", "clearance_p50_mm",
                                        "contact_force_max_n"))


def test_active_units_threshold():
    assert ev.active_units([0.0, 0.05, 0.2, 3.0]) == 2
    assert ev.active_units([0.0, 0.05, 0.2, 3.0], threshold=0.01) == 3


def test_seed_cell_spread_skips_seeds_without_a_value():
    """The report's seed-spread cell: mean (lowest to highest) over finite values, saying how many
    seeds gave none (NaN: that model's IK settled nothing); counts stay counts."""
    from tensegrax.report import _seed_cell

    assert _seed_cell([12.0, 20.0, 16.0]) == "16.0 (12.0 to 20.0)"
    assert _seed_cell([float("nan"), 20.0, 10.0]) == "15.0 (10.0 to 20.0; 1 of 3 seeds gave none)"
    assert _seed_cell([10.0, float("nan")]) == _seed_cell([float("nan"), 10.0]) == "10.0 (10.0 to 10.0; 1 of 2 seeds gave none)"
    assert _seed_cell([float("nan")] * 2) == "- (no seed of 2 gave a value)"
    assert _seed_cell([0, 2, 1]) == "1.0 (0 to 2)"
    assert _seed_cell([3, 3, 3]) == "3 (every seed)"
    assert _seed_cell([0, 0]) == "0 (every seed)"


class _LinearRobot:
    """A stand-in settler: tip = A u, the one other node = -u; ``unsettled`` rows do not converge."""

    def __init__(self, unsettled=()):
        self.A, self.unsettled = np.array([[1.0, 0.2, 0.0], [0.0, 1.0, 0.3], [0.1, 0.0, 1.0]]), set(unsettled)

    def settle(self, u):
        from types import SimpleNamespace

        u = np.asarray(u, float)
        ok = np.array([i not in self.unsettled for i in range(len(u))])
        return SimpleNamespace(tip=u @ self.A.T, nodes=np.stack([u @ self.A.T, -u], 1), converged=ok)


def test_null_space_sweeps_of_several_units_equal_one_sweep_each():
    """All units' postures settle in one batch and split back per unit exactly as one sweep a unit."""
    from tensegrax import vae

    cfg = vae.VAEConfig(n_u=3, n_y=3, n_z=4, hidden=(16, 16))
    y = np.random.default_rng(0).normal(size=(64, 3))
    box = (np.full(3, -1.0), np.full(3, 1.0))
    params = vae.init(cfg, jax.random.PRNGKey(0), box, y)
    args = (cfg, params, y[0], _LinearRobot(), box)
    both = ev.null_space_sweeps(*args, [3, 1], mid_nodes=[1], project_steps=0)
    for sw, unit in zip(both, (3, 1)):
        one = ev.null_space_sweep(*args, unit, mid_nodes=[1], project_steps=0)
        assert sw["unit"] == one["unit"] == unit
        np.testing.assert_allclose(sw["tips"], one["tips"], atol=1e-6)
        assert sw["tip_drift_mm"] == pytest.approx(one["tip_drift_mm"], abs=1e-3)
        assert sw["posture_change_mm"] == pytest.approx(one["posture_change_mm"], abs=1e-3)
        d = 1e3 * np.linalg.norm(sw["tips"] - sw["tips"][6], axis=1).max()  # v = 0 is the 7th of 13
        assert sw["tip_drift_mm"] == pytest.approx(d) and sw["tip_drift_mm"] > 0
    # the v = 0 posture did not settle: no drift can be measured, and the sweep is never the Fig. 6 unit
    bad = ev.null_space_sweeps(cfg, params, y[0], _LinearRobot(unsettled={6}), box, [3])[0]
    assert np.isnan(bad["tip_drift_mm"]) and np.isnan(bad["posture_change_mm"])
    assert ev.null_space_unit([bad]) is None


def test_null_space_sweeps_decode_in_one_program_for_every_model():
    """The sweeps' decoding (evaluate._sweep_decoder) takes the model as an argument and pads its rows to a power
    of two: a second model of the same configuration compiles nothing, and the pressures are the eager decoding's."""
    from tensegrax import vae

    cfg = vae.VAEConfig(n_u=3, n_y=3, n_z=5, hidden=(8, 8))
    y = np.random.default_rng(1).normal(size=(64, 3))
    box = (np.full(3, -1.0), np.full(3, 1.0))
    models = [vae.init(cfg, jax.random.PRNGKey(k), box, y) for k in (1, 2)]
    before = ev._sweep_decoder()._cache_size()
    for params in models:
        for units in ([0], [2, 1], [4, 3, 0]):  # 13, 26 and 39 postures: 16, 32 and 64 rows
            sws = ev.null_space_sweeps(cfg, params, y[0], _LinearRobot(), box, units, project_steps=2)
            z = np.zeros((13, cfg.n_z), np.float32)
            z[:, units[-1]] = np.linspace(-3, 3, 13)
            yy = jax.numpy.asarray(np.broadcast_to(y[0].astype(np.float32), (13, 3)))
            eager = vae.project(cfg, params, vae.inverse(cfg, params, yy, jax.numpy.asarray(z))[0], yy, 2)
            np.testing.assert_allclose(sws[-1]["u"], np.clip(np.asarray(eager, float), -1, 1), rtol=1e-5, atol=1e-6)
        assert ev._sweep_decoder()._cache_size() == before + 3  # the second model: no new program


def test_null_space_search_sweeps_the_most_active_units_and_names_only_an_active_one():
    from tensegrax import vae

    cfg = vae.VAEConfig(n_u=3, n_y=3, n_z=4, hidden=(16, 16))
    y = np.random.default_rng(0).normal(size=(64, 3))
    box = (np.full(3, -1.0), np.full(3, 1.0))
    params = vae.init(cfg, jax.random.PRNGKey(0), box, y)
    still = _LinearRobot()
    still.A = np.zeros((3, 3))  # the tip never moves: every sweep keeps it, and the mid-body (-u) decides
    args = (cfg, params, y[0], still, box)
    sws, j = ev.null_space_search(*args, [0.05, 0.9, 0.0, 0.4], mid_nodes=[1])  # units 1 and 3 active, 1 the most
    assert [s["unit"] for s in sws] == [1, 3] and all(s["tip_drift_mm"] == 0 for s in sws)
    assert j == int(np.argmax([s["posture_change_mm"] for s in sws]))
    assert ev.sweep_brief(sws[1], [0.05, 0.9, 0.0, 0.412345]) == {
        "unit": 3, "kl": 0.4123, "tip_drift_mm": 0.0, "posture_change_mm": sws[1]["posture_change_mm"]}
    assert [s["unit"] for s in ev.null_space_search(*args, [0.05, 0.9, 0.0, 0.4], mid_nodes=[1], max_units=1)[0]] == [1]
    sws, j = ev.null_space_search(*args, [0.05, 0.02, 0.0, 0.08], mid_nodes=[1])  # none active
    assert [s["unit"] for s in sws] == [3] and j is None  # the most active unit swept, but it is no null-space unit


def test_null_space_unit_moves_the_mid_body_most_with_the_tip_kept():
    sw = lambda drift, motion: {"tip_drift_mm": drift, "posture_change_mm": motion}
    sweeps = [sw(12.0, 80.0), sw(4.0, 30.0), sw(float("nan"), 100.0), sw(9.0, 60.0), sw(10.0, 20.0)]
    assert ev.null_space_unit(sweeps) == 3  # 80 and 100 mm of motion lose the tip (12 mm, unmeasured)
    assert ev.null_space_unit(sweeps, drift_mm=20.0) == 0
    assert ev.null_space_unit(sweeps[:1]) is None and ev.null_space_unit([]) is None
    assert ev.NULL_DRIFT_MM == 10.0  # the bound on the tip


def _saved_params(directory):
    """The params of a model reproduce saved in eval/, under the key stored beside it."""

    key = str(np.load(directory.parent / (directory.name + ".metrics.npz"))["key"])
    return store.load_model(directory, key, pipeline.get_preset("small").vae)[0]


def test_the_trainings_compile_beside_the_rounds_at_a_capacity_known_before_they_end(monkeypatch, compiles):
    """On an accelerator the reproduction compiles its one vmapped training of the models from scratch while the
    rounds run (scratch.TrainingsAhead), padded to the most rows the all-measured set can hold. The training takes
    that capacity only for the models it was compiled for and where it pads at most 1 %, and waits for the
    compile first (tests/test_vae.py: a training at a precompiled capacity compiles nothing)."""
    from tensegrax import presets

    monkeypatch.setattr(scratch, "one_run", lambda: True)
    P = dataclasses.replace(presets.PRESETS["small"], n_initial=300, max_rounds=3, initial_epochs=2)
    cap = scratch.trainings_capacity(P)
    assert cap == 300 + 3 * P.al.new_per_round  # the rounds, not the adoption target, bound it here
    assert scratch.trainings_capacity(dataclasses.replace(P, adopt_total=50)) == 300 + 50 + 47  # the target
    ahead = scratch.TrainingsAhead(P, 2)
    assert ahead.models == 5  # random seed 1, active and all-measured seeds 0 and 1
    assert ahead.capacity_for(4, cap) is None and ahead.capacity_for(5, cap - cap // 100 - 1) is None
    assert ahead.capacity_for(5, cap + 1) is None and ahead.seconds is None  # nothing has waited for it
    compiles.clear()
    assert ahead.capacity_for(5, cap - 2) == cap and ahead.seconds > 0 and "jit(train)" in compiles


@pytest.mark.slow
def test_reproduce_small_preset_end_to_end(tmp_path, monkeypatch):
    """The README's main job, smaller (300 points, 3 rounds), with two training seeds per model: coverage
    rises above the equal-size random D0."""
    from tensegrax import presets

    # 4 z* draws a target and 4 tips a ring (the preset's 16 and 8): the evaluation's IK settles were ~3/4 of
    # this test's 22 min on a 2-core CPU, and nothing below depends on their number
    small = dataclasses.replace(presets.PRESETS["small"], ik_samples=4, ring_targets=4)
    monkeypatch.setitem(presets.PRESETS, "small", small)
    for module in (pipeline, reproduction):  # compile ahead as on an accelerator: round 1's and refinement's programs
        monkeypatch.setattr(module, "host_idle", lambda: True)
    out = tmp_path / "rep"
    assert cli.main(["reproduce", "--preset", "small", "--rounds", "3", "--n-initial", "300", "--backend", "mujoco",
                     "--model-seeds", "2", "--eval-backend", "mujoco", "--quiet", "--out", str(out)]) == 0
    rows = [json.loads(x) for x in (out / "active" / "rounds.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [1, 2, 3]
    vox = [r["voxels"] for r in rows]
    assert vox[-1] > rows[0]["voxels_initial"] and vox == sorted(vox)  # spreads round by round
    rad = [r["radius_p90"] for r in rows]
    assert rad[-1] > rows[0]["radius_p90_initial"]
    assert all(r["added"] > 0 and np.isfinite(r["F_new_mean"]) for r in rows)
    res = json.loads((out / "results.json").read_text())
    for m in ("random", "active"):
        assert res["models"][m]["n_train"] == 300
        assert len(res["models"][m]["error_mm"]) == 16
        assert res["models"][m]["data_interference"]["sampled"] == 128  # the small preset's re-settled rows
        laps = res["models"][m]["seconds"]  # where the evaluation's time went, stage by stage
        assert res["timing"]["precompile_eval_s"] > 0 and res["active_learning"]["precompile_s"] > 0
        assert list(laps) == ["ik", "sweep", "coverage_interference", "ik_projected", "sweep_projected", "refined_ik"]
        assert all(v >= 0 for v in laps.values()) and sum(laps.values()) > 0
        spent = res["models"][m]["compile_s"]  # what of each stage the main thread spent compiling
        assert list(spent) == list(laps) and all(set(c) == {"trace", "lower", "compile"} for c in spent.values())
        assert all(0 <= c["compile"] <= laps[k] + 0.01 for k, c in spent.items())
    phases = [json.loads(x) for x in (out / "active" / "phases.jsonl").read_text().splitlines()]
    assert phases[0]["phase"] == "collect_s" and all(set(p["compile_s"]) == {"trace", "lower", "compile"} for p in phases)
    assert set(res["compile_s"]) == {"start", *list(res["timing"])[:-1]} - {"precompile_eval_s", "precompile_train_s"}
    d0, dt = np.load(out / "active" / "initial.npz"), np.load(out / "active" / "final.npz")
    # The active data reach the outer shell, the random data do not. At this size (3 rounds) the active data
    # occupy at most a voxel or two of the shell's 73 (3 cm), a count that the CPU's rounding flips: earlier
    # boxes passed "active > random", an AVX-512 EPYC gave 0 and 0. So the reach is measured by distance: shell
    # tips with a training tip within 5 cm, and the median distance from a shell tip to the nearest training
    # tip (on that EPYC: 0 -> 8 %, 0.39 -> 0.25 m).
    ref_y = np.load(out / "eval" / "reference.npz")["y"]
    shell = ref_y[ev.shell_points(ref_y)]
    near = {m: np.linalg.norm(shell[:, None] - y[None], axis=-1).min(1)
            for m, y in (("random", d0["y"][d0["settled"]]), ("active", dt["y"]))}
    assert (near["active"] < 0.05).mean() > (near["random"] < 0.05).mean()
    assert np.median(near["active"]) < np.median(near["random"]) - 0.05
    assert res["models"]["active"]["coverage_shell"] >= res["models"]["random"]["coverage_shell"]
    for m, y in (("random", d0["y"][d0["settled"]]), ("active", dt["y"])):  # support counted on each model's data
        sup = ev.target_support(y, res["targets"])
        assert res["models"][m]["target_support"] == sup.tolist()
        assert res["models"][m]["centre_support"] == pytest.approx(sup[~np.array(res["periphery"])].mean())
    assert res["cached"] == {"random": False, "active": False, "all": False, "reference": False,  # a fresh folder
                             "random_seed1": False, "active_seed1": False, "all_seed1": False}
    # the all-measured model: D_0 and every adopted point, the ones Algorithm 1 replaced included
    rep = np.load(out / "active" / "replaced.npz")
    assert len(rep["u"]) == rows[-1]["adopted"] and res["all_measured_missing"] == 0
    assert res["models"]["all"]["n_train"] == int(d0["settled"].sum()) + rows[-1]["adopted"] > 300
    assert "the all-measured model trains on D0 and every adopted point, its tips normalised by D0's" in (
        out / "report.md").read_text()
    y0 = d0["y"][d0["settled"]]  # its y statistics are D_0's; the random and active models keep their own data's
    for tag, y in (("all", y0), ("all_seed1", y0), ("random", y0), ("active", dt["y"])):
        norm = _saved_params(out / "eval" / f"{tag}_model")["norm"]
        np.testing.assert_allclose(norm["y_mean"], y.mean(0), rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(norm["y_std"], y.std(0), rtol=1e-5)
    assert res["y_norm"] == {"all": "random"}
    from tensegrax import ik
    _, _, u_all = ik.load_model(out, "all")  # `tensegrax ik --which all`: that model, its z* prior on all its data
    assert len(u_all) == res["models"]["all"]["n_train"]
    assert res["model_seeds"] == 2
    for m in ("random", "active"):  # seed 0 is the main table's model; seed 1 another model on the same data
        over = res["models"][m]["over_seeds"]
        assert over["n"] == 2 and all(len(over[k]) == 2 for k in over if k not in ("n", "projected"))
        for k in ("periphery_z_error_mm", "periphery_error_mm", "centre_error_mm", "sample_error_mm", "active_units"):
            assert over[k][0] == res["models"][m][k]
        null = ("null_unit_motion_mm", "null_unit_drift_mm")  # NaN where no active unit keeps the tip
        assert all(np.all(np.isfinite(over[k][1])) for k in over if k not in ("n", "projected", *null))
        nu = res["models"][m]["projected"]["sweep"]["null_unit"]  # seed 0's, under the decoding IK uses
        if nu is None:
            assert np.isnan(over["null_unit_motion_mm"][0])
        else:
            assert over["null_unit_motion_mm"][0] == nu["posture_change_mm"]
        assert all(np.all(np.isfinite(v[1])) for v in over["projected"].values())
        assert over["sample_error_mm"][1] != over["sample_error_mm"][0]
        p0, p1 = (jax.tree_util.tree_leaves(_saved_params(out / "eval" / f"{tag}_model"))
                  for tag in (m, f"{m}_seed1"))
        assert len(p0) == len(p1) and any(not np.array_equal(a, b) for a, b in zip(p0, p1))
    assert res["strut_contact"] is True  # read from the compiled model: the committed asset has contact
    assert (out / "eval" / "reference.npz").exists() and (out / "eval" / "active_model.metrics.npz").exists()
    report = (out / "report.md").read_text()
    assert "| periphery z error of mean tip [mm] | 295.0 | 41.0 |" in report
    assert "| training tips with struts interpenetrating (of 128 re-settled) |" in report
    assert "| training tips with two struts pressing on each other |" in report
    for m in ("random", "active"):  # contact holds every strut apart (within the soft contact's depth)
        assert res["models"][m]["data_interference"]["fraction"] == 0 and res["models"][m]["ik_interference_fraction"] == 0
    assert "The struts collide: where two press on each other" in report
    # IK by ring: 6 rings from the axis to the rim, reference tips (4 each here, where the ring has them)
    rings, k = np.asarray(res["rings"]), np.asarray(res["ring_of_target"])
    assert rings.shape == (6, 2) and rings[0, 0] == 0 and np.all(rings[1:, 0] == rings[:-1, 1])
    r = np.hypot(*np.asarray(res["ring_targets"])[:, :2].T)
    assert np.all((r >= rings[k, 0]) & (r < rings[k, 1])) and np.bincount(k, minlength=6).max() == small.ring_targets
    for m in ("random", "active", "all"):
        assert len(res["models"][m]["ring_error_mm"]) == 6 and len(res["models"][m]["over_seeds"]["ring_error_mm"]) == 2
        assert sum(res["models"][m]["ring_tips"]) <= res["models"][m]["n_train"]
    heads = [f"ours, {m}, {d}" for d in ("paper", "projected")
             for m in ("random (D0)", "active (DT)", "all measured (D0 + adopted)")]
    assert ("| ring [m] | targets | " + " | ".join(heads) + " | training tips in the ring: random / active / all |") in report
    # the projected decoding (each decoded posture moved onto the learned forward model) beside the paper's
    for m in ("random", "active", "all"):
        pr, over = res["models"][m]["projected"], res["models"][m]["over_seeds"]["projected"]
        assert pr["steps"] == 5 and len(pr["ring_error_mm"]) == 6 and len(pr["error_mm"]) == 16
        assert len(over["ring_error_mm"]) == 2 and over["ring_error_mm"][0] == pr["ring_error_mm"]
        assert over["periphery_z_error_mm"][0] == pr["periphery_z_error_mm"]
        assert pr["ring_error_mm"] != res["models"][m]["ring_error_mm"]
        assert np.isfinite(pr["sweep"]["tip_drift_mm"]) and pr["ik_interference_fraction"] == 0
    assert "| projected decoding: periphery z error of mean tip [mm] | - | - |" in report
    assert "| null-space sweep, projected decoding: tip drift [mm] | - | - |" in report
    assert "| null-space unit keeping the tip within 10 mm, projected decoding: mid-body motion [mm] | - | - |" in report
    assert "| projected decoding: null-space unit (tip kept within 10 mm): mid-body motion [mm] |" in report
    for m in ("random", "active", "all"):  # every active unit swept (up to 8), the Fig. 6 unit among them
        for d in (res["models"][m], res["models"][m]["projected"]):
            units = d["sweep"]["units"]
            assert len(units) == max(1, min(8, res["models"][m]["active_units"])) and units[0]["unit"] == d["sweep"]["unit"]
            assert d["sweep"]["null_unit"] is None or (d["sweep"]["null_unit"] in units
                                                       and d["sweep"]["null_unit"]["tip_drift_mm"] <= 10
                                                       and d["sweep"]["null_unit"]["kl"] >= ev.ACTIVE_KL)
    assert "| projected decoding: centre error norm [mm] |" in report.split("Over 2 training seeds")[1]
    assert (out / "fig5b_ik_by_ring.png").exists()
    assert "| training tips within 5 cm of a periphery target (mean) | - | - |" in report
    assert ("Command: `tensegrax reproduce --preset small --rounds 3 --n-initial 300 --backend mujoco --model-seeds 2 "
            f"--eval-backend mujoco --quiet --out {out}`") in report
    assert res["robot"] == res["eval_robot"] == "sim:mujoco+strut-contact"  # its own settler, the same backend
    over = res["models"]["random"]["over_seeds"]["periphery_error_mm"]
    assert "Over 2 training seeds" in report
    assert f"| periphery error norm [mm] | {np.mean(over):.1f} ({min(over):.1f} to {max(over):.1f}) |" in report
    for f in ("fig4_tip_clouds.png", "fig5_ik_errors.png", "fig6_null_space.png", "fig7_kl.png", "fig_rounds.png",
              "fig6b_refined_postures.png"):
        assert (out / f).stat().st_size > 10_000
    # refined IK beside the feedforward: millimetres where the VAE alone misses by centimetres
    for m in ("random", "active"):
        r = res["models"][m]
        assert len(r["refined_error_mm"]) == 16 and r["refined_postures"] == min(ik.REPORT_POSTURES, small.ik_samples)
        assert r["refined_within_1mm"] >= 0.9 and max(r["refined_error_mm"]) < 1.0
        assert r["refined_periphery_error_mm"] < r["periphery_error_mm"] / 10
    rp = res["refined_postures"]
    assert rp["n"] >= 2 and max(rp["error_mm"]) <= 1.0 and rp["spread_mm"] > 0
    assert "| refined IK: postures within 1 mm |" in report


def test_posture_figure_renders_with_mujoco_or_says_wireframe(tmp_path, monkeypatch):
    """Fig. 6: without MUJOCO_GL the renderer tries EGL then OSMesa in a subprocess; a backend that
    works gives real (non-blank) images, and with none the figure is a wireframe and says so."""
    import mujoco

    from tensegrax import assets, plots

    xml = assets.model_xml()
    m = mujoco.MjModel.from_xml_string(xml)
    qpos = np.stack([m.qpos0, m.qpos0])
    nodes = np.zeros((2, 40, 3))
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    imgs, why = plots._render_in_subprocess(xml, qpos, (64, 48), "egl")
    assert (imgs is None) != (why is None)
    if imgs is not None:
        assert imgs.shape == (2, 48, 64, 3) and imgs.dtype == np.uint8 and imgs.std() > 1.0
    how = plots.postures(xml, qpos, nodes, ["a", "b"], tmp_path / "p.png", size=(64, 48))
    assert how in ("mujoco (egl)", "mujoco (osmesa)", "wireframe") and (tmp_path / "p.png").stat().st_size > 0
    assert (how == "mujoco (egl)") == (imgs is not None)

    monkeypatch.setattr(plots, "_render_in_subprocess", lambda *a, **k: (None, "test: no backend"))
    assert plots.postures(xml, qpos, nodes, ["a", "b"], tmp_path / "w.png") == "wireframe"
    assert (tmp_path / "w.png").stat().st_size > 0


def test_reproduce_caches_reference_and_models_by_digest(tmp_path):
    """reproduce's eval/ store: read back only under the key it was saved with; a save under another
    key replaces it."""
    from tensegrax import toy, train, vae

    cfg = vae.VAEConfig(n_u=3, n_y=2, n_z=3, hidden=(16, 16))
    tc = train.TrainConfig(epochs=2, batch_size=16)
    u, y = toy.sample(np.random.default_rng(0), 64)
    p = vae.init(cfg, jax.random.PRNGKey(0), toy.BOUNDS, y)
    p, _, m = train.fit(cfg, tc, p, train.init_opt_state(tc, p), train.make_dataset(u, y), jax.random.PRNGKey(1), 2)

    k1 = store.digest(u, y, epochs=2, seed=0)
    assert k1 == store.digest(u.copy(), y.copy(), seed=0, epochs=2)
    assert k1 != store.digest(u, y, epochs=3, seed=0) and k1 != store.digest(u[:-1], y[:-1], epochs=2, seed=0)
    d = tmp_path / "m"
    assert store.load_model(d, k1, cfg) is None  # nothing stored yet
    store.save_model(d, k1, p, m)
    p2, m2 = store.load_model(d, k1, cfg)
    jax.tree_util.tree_map(np.testing.assert_array_equal, p, p2)
    enc = jax.jit(lambda params: vae.encode(cfg, params, u[:4]))  # a model read back runs the trained one's programs
    enc(p), enc(p2)
    assert enc._cache_size() == 1
    assert m.keys() == m2.keys() and all(np.array_equal(m[k], m2[k]) for k in m)
    assert store.load_model(d, "another key", cfg) is None
    store.save_model(d, "another key", p, m)  # replaces the first
    assert store.load_model(d, "another key", cfg) is not None and store.load_model(d, k1, cfg) is None

    ref = ev.ReferenceSet(y=np.ones((5, 3)), u=np.zeros((5, 40)), kind=np.arange(5) % 2)
    f = tmp_path / "ref.npz"
    assert store.load_reference(f, "a") is None
    store.save_reference(f, "a", ref)
    r2 = store.load_reference(f, "a")
    np.testing.assert_array_equal(r2.y, ref.y)
    np.testing.assert_array_equal(r2.kind, ref.kind)
    assert store.load_reference(f, "b") is None


def test_reproduce_trains_its_models_alike_in_one_run_or_one_a_set(tmp_path, monkeypatch):
    """reproduce's models (scratch.models): all of them in one vmapped run (an accelerator's way) or one
    run a set (a CPU's) are the same models; a rerun reads back the saved ones and trains only what is missing."""
    from tensegrax import presets, reproduction, toy, train, vae

    cfg = vae.VAEConfig(n_u=3, n_y=2, n_z=3, hidden=(16, 16))
    P = dataclasses.replace(presets.PRESETS["small"], vae=cfg, train=train.TrainConfig(epochs=2, batch_size=16),
                            initial_epochs=2)
    rng = np.random.default_rng(0)
    sets = {"random": toy.sample(rng, 48), "active": toy.sample(rng, 48), "all": toy.sample(rng, 80)}

    def models(out, one_run):
        monkeypatch.setattr(scratch, "one_run", lambda: one_run)
        said = []
        ev = reproduction._Eval(out=out, preset=P, seed=0, settler=None, settle_with=None, bounds=toy.BOUNDS,
                                say=said.append, cached={}, progress=False)
        return scratch.models(ev, sets, 2), said, ev.cached

    one, said, _ = models(tmp_path / "a", True)
    assert said == ["training the random, active, all models from scratch on 48 / 48 / 80 points, training seeds [0, 1]"]
    apart, said, _ = models(tmp_path / "b", False)
    assert len(said) == 3 and said[2].startswith("training the all model from scratch on 80 points")
    for name in sets:
        assert len(one[name]) == 2
        for (p1, m1), (p2, m2) in zip(one[name], apart[name]):
            np.testing.assert_allclose(m1["loss"], m2["loss"], rtol=1e-4)
            for a, b in zip(jax.tree_util.tree_leaves(p1), jax.tree_util.tree_leaves(p2)):
                np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(one["all"][0][0]["norm"]["y_mean"], sets["random"][1].mean(0), rtol=1e-5)  # Y_NORM
    assert not np.allclose(one["random"][0][1]["loss"], one["random"][1][1]["loss"])  # the seeds differ

    import shutil

    shutil.rmtree(tmp_path / "a" / "eval" / "active_seed1_model")
    again, said, cached = models(tmp_path / "a", True)
    assert said[-1] == "training the active model from scratch on 48 points, training seeds [1]"
    assert cached == {"random": True, "random_seed1": True, "active": True, "active_seed1": False, "all": True,
                      "all_seed1": True}
    for a, b in zip(jax.tree_util.tree_leaves(again["active"][1][0]), jax.tree_util.tree_leaves(one["active"][1][0])):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5)


def test_feedforward_decoding_compiles_once_for_every_model():
    """vae_inverse_fn's decoding takes the model and its z* prior as arguments: two models of one configuration
    share one compiled program a target count, and each still decodes its own pressures."""
    from tensegrax import toy, vae

    cfg = vae.VAEConfig(n_u=3, n_y=2, n_z=3, hidden=(16, 16))
    u, y = toy.sample(np.random.default_rng(0), 64)
    models = [vae.init(cfg, jax.random.PRNGKey(k), toy.BOUNDS, y) for k in (0, 1)]
    t, before = y[:5], ev._decoder()._cache_size()  # other tests' models compiled their own shapes
    outs = [np.asarray(ev.vae_inverse_fn(cfg, p, u, n_samples=4)(t, jax.random.PRNGKey(3))) for p in models]
    assert ev._decoder()._cache_size() == before + 1 and outs[0].shape == (5, 4, 3)
    assert not np.allclose(outs[0], outs[1])
    ev.vae_inverse_fn(cfg, models[0], u, n_samples=4)(y[:7], jax.random.PRNGKey(3))  # another target count
    assert ev._decoder()._cache_size() == before + 2
    proj = [np.asarray(ev.vae_inverse_fn(cfg, p, u, n_samples=4, project_steps=2)(t, jax.random.PRNGKey(3)))
            for p in models]  # the projected decoding: one more program, shared by both models
    assert ev._decoder()._cache_size() == before + 3 and not np.allclose(proj[0], outs[0])
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="project_steps must be an integer >= 0"):
            ev.vae_inverse_fn(cfg, models[0], u, project_steps=bad)


def test_precompile_inverse_compiles_the_decoding_a_first_ik_runs(compiles):
    """precompile_inverse (what the reproduction compiles beside its trainings) on a template of the model's
    shapes: a trained model's IK at that many targets then compiles no decoding of its own."""
    from tensegrax import checkpoint, toy, vae

    cfg = vae.VAEConfig(n_u=3, n_y=2, n_z=3, hidden=(16, 8))
    u, y = toy.sample(np.random.default_rng(0), 64)
    compiles.clear()
    ev.precompile_inverse(cfg, checkpoint.params_template(cfg), 6, 2, 9)
    assert "jit(decode)" in compiles
    compiles.clear()
    p = vae.init(cfg, jax.random.PRNGKey(5), toy.BOUNDS, y)
    out = np.asarray(ev.vae_inverse_fn(cfg, p, u, n_samples=6, project_steps=2)(y[:9], jax.random.PRNGKey(3)))
    assert "jit(decode)" not in compiles and out.shape == (9, 6, 3) and np.all(np.isfinite(out))
