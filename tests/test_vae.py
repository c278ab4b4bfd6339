"""VAE and training: loss by hand, masking, compile-once, bad data, the toy arm's null space, checkpoints."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tensegrax import checkpoint, toy, train, vae

CFG = vae.VAEConfig(n_u=3, n_y=2, n_z=3, hidden=(64, 64, 64), activation="elu")


def _params(key=0, n=64):
    u, y = toy.sample(np.random.default_rng(key), n)
    return vae.init(CFG, jax.random.PRNGKey(key), toy.BOUNDS, y), u, y


def test_loss_terms_match_hand_computation():
    p, u, y = _params(n=4)
    key = jax.random.PRNGKey(7)
    w = jnp.array([1.0, 1.0, 0.0, 1.0])
    loss, t = vae.loss_terms(CFG, p, key, jnp.asarray(u, jnp.float32), jnp.asarray(y, jnp.float32), w, gamma=0.5)
    # by hand, numpy, same noise
    un = 2 * (u - toy.BOUNDS[0]) / (toy.BOUNDS[1] - toy.BOUNDS[0]) - 1
    yn = (y - np.asarray(p["norm"]["y_mean"])) / np.asarray(p["norm"]["y_std"])
    my, sy, mz, sz = (np.asarray(a, float) for a in vae.encode_n(CFG, p, jnp.asarray(un, jnp.float32)))
    ky, kz, _ = jax.random.split(key, 3)
    ys = my + sy * np.asarray(jax.random.normal(ky, my.shape))
    zs = mz + sz * np.asarray(jax.random.normal(kz, mz.shape))
    mu, su = (np.asarray(a, float) for a in vae.decode_n(CFG, p, jnp.asarray(ys, jnp.float32), jnp.asarray(zs, jnp.float32)))
    logn = lambda x, m, s: -0.5 * ((x - m) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi)
    recon = logn(un, mu, su).sum(1)
    klu = 0.5 * (mz ** 2 + sz ** 2 - 1) - np.log(sz)
    task = logn(yn, my, sy).sum(1)
    wm = lambda x: (np.asarray(w) * x).sum() / 3.0
    np.testing.assert_allclose(float(t["recon"]), wm(recon), rtol=1e-4)
    np.testing.assert_allclose(float(t["kl"]), wm(np.abs(klu.sum(1))), rtol=1e-4)
    np.testing.assert_allclose(float(t["task"]), wm(task), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(t["kl_units"]), (np.asarray(w)[:, None] * klu).sum(0) / 3, rtol=1e-4)
    np.testing.assert_allclose(float(loss), -(wm(recon) - 0.5 * wm(np.abs(klu.sum(1))) + wm(task)), rtol=1e-4)


@pytest.fixture(scope="module")
def small_train():
    tc = train.TrainConfig(epochs=2, batch_size=16)
    return tc, jax.jit(train.make_train_fn(CFG, tc))


def test_masking_and_compile_once(small_train):
    tc, fn = small_train
    p, u, y = _params(n=50)
    d1 = train.make_dataset(u, y, capacity=80)
    rng = np.random.default_rng(1)
    junk_u = np.concatenate([u, rng.normal(size=(30, 3)) * 1e3])
    junk_y = np.concatenate([y, np.full((30, 2), np.nan)])
    d2 = train.make_dataset(junk_u, junk_y, mask=np.arange(80) < 50)
    o = train.init_opt_state(tc, p)
    k = jax.random.PRNGKey(3)
    p1, _, m1 = fn(p, o, d1, k)
    p2, _, m2 = fn(p, o, d2, k)
    assert fn._cache_size() == 1  # same capacity: one compilation
    for a, b in zip(jax.tree_util.tree_leaves(p1), jax.tree_util.tree_leaves(p2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(m1["loss"]), np.asarray(m2["loss"]))
    assert np.all(np.isfinite(np.asarray(m1["loss"])))
    assert m1["kl_units"].shape == (2, CFG.n_z)
    # warm start continues from the given state, again without recompiling
    fn(p1, o, d1, k)
    assert fn._cache_size() == 1



def test_unrolled_minibatch_loop_trains_the_same(small_train):
    """TrainConfig.unroll changes the loop's shape, not the training: same steps, same masking."""
    tc, fn = small_train
    p, u, y = _params(n=50)
    d = train.make_dataset(u, y, capacity=80)  # 5 minibatches of 16 an epoch, the last padding only
    tc3 = train.TrainConfig(epochs=tc.epochs, batch_size=tc.batch_size, unroll=3)  # 3 does not divide 5
    o, k = train.init_opt_state(tc, p), jax.random.PRNGKey(3)
    p1, o1, m1 = fn(p, o, d, k)
    p3, o3, m3 = jax.jit(train.make_train_fn(CFG, tc3))(p, o, d, k)
    for a, b in zip(jax.tree_util.tree_leaves((p1, o1)), jax.tree_util.tree_leaves((p3, o3))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(m1["loss"]), np.asarray(m3["loss"]), rtol=1e-5)
    with pytest.raises(ValueError, match="unroll must be an integer >= 1, got 0"):
        train.TrainConfig(unroll=0)
    with pytest.raises(ValueError, match="row_align must be an integer >= 1, got 0"):
        train.TrainConfig(row_align=0)


def test_row_alignment_adds_rows_of_weight_zero_only(small_train):
    """TrainConfig.row_align pads each minibatch with weight-0 rows (a GPU's matrix products then need no
    padding kernels of their own): the same training, up to float32 reassociation."""
    tc, fn = small_train
    p, u, y = _params(n=50)
    d = train.make_dataset(u, y, capacity=80)
    o, k = train.init_opt_state(tc, p), jax.random.PRNGKey(3)
    p1, o1, m1 = jax.jit(train.make_train_fn(CFG, train.TrainConfig(epochs=2, batch_size=16, row_align=1)))(p, o, d, k)
    p2, o2, m2 = jax.jit(train.make_train_fn(CFG, train.TrainConfig(epochs=2, batch_size=16, row_align=24)))(p, o, d, k)
    for a, b in zip(jax.tree_util.tree_leaves((p1, o1)), jax.tree_util.tree_leaves((p2, o2))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(m1["loss"]), np.asarray(m2["loss"]), rtol=1e-5)
    # and off a GPU the default is no padding
    assert train.TrainConfig().loop_shape() == ((4, 16) if jax.default_backend() == "gpu" else (1, 1))


def test_the_pure_encoder_and_decoder_are_the_flax_modules():
    """encode_n / decode_n (each Gaussian head pair in one matrix product) give what VAENet's methods give."""
    p, u, y = _params(n=9)
    un = vae.norm_u(p, jnp.asarray(u, jnp.float32))
    net = vae.VAENet(CFG)
    enc = net.apply({"params": p["net"]}, un, method=vae.VAENet.encode)
    for a, b in zip(vae.encode_n(CFG, p, un), enc):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    z = jax.random.normal(jax.random.PRNGKey(1), (9, CFG.n_z))
    dec = net.apply({"params": p["net"]}, enc[0], z, method=vae.VAENet.decode)
    for a, b in zip(vae.decode_n(CFG, p, enc[0], z), dec):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)


def test_a_batch_larger_than_the_dataset_is_one_minibatch_of_all_of_it():
    """batch_size above the capacity trains as batch_size == capacity (no padding minibatch rows are
    allocated: a batch of 10**8 would otherwise ask XLA for terabytes)."""
    p, u, y = _params(n=30)
    d = train.make_dataset(u, y, capacity=40)
    o, k = train.init_opt_state(train.TrainConfig(), p), jax.random.PRNGKey(3)
    runs = [jax.jit(train.make_train_fn(CFG, train.TrainConfig(epochs=2, batch_size=b)))(p, o, d, k)
            for b in (40, 10 ** 8)]
    for a, b in zip(jax.tree_util.tree_leaves(runs[0]), jax.tree_util.tree_leaves(runs[1])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.all(np.isfinite(np.asarray(runs[1][2]["loss"])))


def test_flat_optimizer_trains_the_same(small_train):
    """Adam on one flat vector and per parameter array (the default): the same parameters and losses."""
    tc, fn = small_train
    assert not tc.flat_optimizer
    p, u, y = _params(n=50)
    d = train.make_dataset(u, y, capacity=80)
    flat = train.TrainConfig(epochs=tc.epochs, batch_size=tc.batch_size, flat_optimizer=True)
    k = jax.random.PRNGKey(3)
    p1, _, m1 = fn(p, train.init_opt_state(tc, p), d, k)
    p2, _, m2 = jax.jit(train.make_train_fn(CFG, flat))(p, train.init_opt_state(flat, p), d, k)
    for a, b in zip(jax.tree_util.tree_leaves(p1), jax.tree_util.tree_leaves(p2)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(m1["loss"]), np.asarray(m2["loss"]), rtol=1e-5)
    # the flat state holds one moment vector of all parameters
    n_params = sum(x.size for x in jax.tree_util.tree_leaves(p["net"]))
    assert {x.size for x in jax.tree_util.tree_leaves(train.init_opt_state(flat, p)) if x.ndim} == {n_params}


def test_gradient_clipping_keeps_outlier_batches_from_taking_over():
    """Fine-tuning after convergence (200 typical steps), then every third minibatch holds a point far
    outside the data (gradient 10^3 x larger, another direction). Unclipped, Adam's moments follow the
    outlier batches and the clean direction nearly stops; with the default global-norm clip each
    minibatch counts alike."""
    rng = np.random.default_rng(0)
    g = jnp.asarray(rng.normal(size=1000) * 10.0, jnp.float32)  # norm ~300, as measured on the paper preset
    d = jnp.asarray(rng.normal(size=1000) * 1e4, jnp.float32)
    moved = {}
    for clip in (1.0, None):
        opt = train.make_optimizer(train.TrainConfig(clip_norm=clip))
        p = {"w": jnp.zeros(1000)}
        s = opt.init(p)
        for _ in range(200):
            _, s = opt.update({"w": g}, s, p)
        total = jnp.zeros(1000)
        for i in range(300):
            up, s = opt.update({"w": d if i % 3 == 0 else g}, s, p)
            total = total - up["w"]
        moved[clip] = (float(total @ g / jnp.linalg.norm(g)), float(total @ d / jnp.linalg.norm(d)))
    assert train.TrainConfig().clip_norm == 1.0
    (clean_c, out_c), (clean_n, out_n) = moved[1.0], moved[None]
    assert out_n > 5 * clean_n and clean_c > 5 * clean_n and clean_c > out_c, moved  # measured: 0.61/7.2 vs 5.2/4.2
    with pytest.raises(ValueError, match="clip_norm must be a finite number > 0, got 0.0"):
        train.TrainConfig(clip_norm=0.0)


def test_bad_data_is_refused_before_compiling():
    u, y = toy.sample(np.random.default_rng(0), 10)
    y[3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        train.make_dataset(u, y)
    with pytest.raises(ValueError, match="columns"):
        train.make_dataset(u[:, :2], y, n_u=3)
    with pytest.raises(ValueError, match="same N"):
        train.make_dataset(u[:5], y)
    with pytest.raises(ValueError, match="empty"):
        train.make_dataset(u, y, mask=np.zeros(10, bool))
    with pytest.raises(ValueError, match="batch_size must be an integer >= 1, got 0"):
        train.TrainConfig(batch_size=0)
    with pytest.raises(ValueError):
        vae.VAEConfig(activation="sine")


@pytest.fixture(scope="module")
def toy_model():
    """Train on 4,000 arm samples (about 30 s on 2 CPU cores)."""
    rng = np.random.default_rng(0)
    u, y = toy.sample(rng, 4000)
    tc = train.TrainConfig(epochs=150, batch_size=100, learning_rate=2e-3, gamma=1.5)
    p = vae.init(CFG, jax.random.PRNGKey(0), toy.BOUNDS, y)
    fn = jax.jit(train.make_train_fn(CFG, tc))
    p, o, m = fn(p, train.init_opt_state(tc, p), train.make_dataset(u, y), jax.random.PRNGKey(1))
    return p, m, u, y


def test_toy_arm_forward_inverse_and_null_space(toy_model):
    p, m, u, y = toy_model
    ut, yt = toy.sample(np.random.default_rng(99), 500)
    mu_y, _ = vae.forward(CFG, p, jnp.asarray(ut, jnp.float32))
    fwd = np.linalg.norm(np.asarray(mu_y) - yt, axis=1).mean()
    # reach 2.4 m: a mean forward error under 5 cm is 2 % of the reach
    assert fwd < 0.05, fwd
    mean, cov = vae.fit_z_prior(CFG, p, jnp.asarray(u, jnp.float32))
    z = vae.sample_z(jax.random.PRNGKey(2), mean, cov, 500)
    resim = lambda z: np.linalg.norm(toy.fk(np.clip(np.asarray(
        vae.inverse(CFG, p, jnp.asarray(yt, jnp.float32), z)[0], float), *toy.BOUNDS)) - yt, axis=1).mean()
    blind = np.linalg.norm(toy.fk(toy.sample(np.random.default_rng(5), 500)[0]) - yt, axis=1).mean()
    _, _, mz, _ = vae.encode(CFG, p, jnp.asarray(ut, jnp.float32))
    # Measured: an Intel dev box (seed 0, clip_norm 1.0): forward 0.023 m, inverse with the encoder's z
    # 0.15 m, sampled z* ~0.20 m. An AMD EPYC box (2026-12-17; float32 rounding differs between CPUs
    # and 150 epochs of Adam carry it into the weights), training keys 1-5 (1 is this fixture's):
    # forward 0.018-0.027 m, encoder's z 0.152-0.191 m, sampled z* 0.211-0.257 m; the y-blind
    # baseline (random joints) is 2.05 m. The bounds sit above the largest of those runs.
    # z* ignores which null coordinates a given y allows, hence the gap to the encoder's z.
    assert resim(mz) < 0.22 and resim(mz) < 0.11 * blind, (resim(mz), blind)
    assert resim(z) < 0.3 and resim(z) < 0.15 * blind, (resim(z), blind)
    kl = np.sort(np.asarray(m["kl_units"][-1]))[::-1]
    assert kl[0] > 0.5 and np.all(kl[1:] < 0.05), kl  # the one null unit is active, the rest collapse


def test_projection_onto_the_forward_model_corrects_the_decoded_tip(toy_model):
    """vae.project: the decoded postures moved onto the learned forward model's level set of their targets
    re-simulate much closer to them, inside the control box; 0 steps is the paper's decoding unchanged.
    Measured (dev box, 2026-12-20, training keys 1-3): the arm's re-simulated error 0.21-0.24 m decoded,
    0.051-0.068 m after 5 steps (the forward model's own error is ~0.02 m)."""
    p, _, u, _ = toy_model
    ut, yt = toy.sample(np.random.default_rng(99), 500)
    mean, cov = vae.fit_z_prior(CFG, p, jnp.asarray(u, jnp.float32))
    y = jnp.asarray(yt, jnp.float32)
    u0 = vae.inverse(CFG, p, y, vae.sample_z(jax.random.PRNGKey(2), mean, cov, 500))[0]
    np.testing.assert_array_equal(np.asarray(vae.project(CFG, p, u0, y, 0)), np.asarray(u0))
    u5 = np.asarray(vae.project(CFG, p, u0, y, 5))
    lo, hi = toy.BOUNDS
    assert np.all(u5 >= np.asarray(lo) - 1e-5) and np.all(u5 <= np.asarray(hi) + 1e-5)
    resim = lambda uu: np.linalg.norm(toy.fk(np.clip(np.asarray(uu, float), lo, hi)) - yt, axis=1).mean()
    assert resim(u5) < 0.1 and resim(u5) < 0.4 * resim(u0), (resim(u5), resim(u0))


def test_checkpoint_roundtrip(toy_model, tmp_path):
    p, _, _, _ = toy_model
    tc = train.TrainConfig(epochs=3)
    o = train.init_opt_state(tc, p)
    checkpoint.save_checkpoint(tmp_path / "ck", 7, p, o, CFG, tc, extra={"note": "x"})
    assert checkpoint.latest_step(tmp_path / "ck") == 7
    p2, o2, cfg2, tc2, meta = checkpoint.load_checkpoint(tmp_path / "ck")
    assert cfg2 == CFG and tc2 == tc and meta["note"] == "x"
    for a, b in zip(jax.tree_util.tree_leaves((p, o)), jax.tree_util.tree_leaves((p2, o2))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_gamma_one_uses_z_only_for_null_directions_that_stand_out():
    """docs/learning.md's explanation of 0 active units on uniform random pressures, on a linear robot
    (toy.linear_robot): at gamma = 1 an isotropic null space leaves every z unit inactive, while
    `strong` directions above a floor shrunk by `weak` get exactly `strong` active units, each with a
    KL near |log weak| nats (encoding a direction gains 0.5 log of its variance ratio to the floor)."""
    from tensegrax import evaluate

    # 20 controls, 3 task, 17 null: the null space is most of control space, as on the tower (37 of
    # 40). (With 8 controls and 6 null directions the isotropic case does use units: not the regime.)
    cfg = vae.VAEConfig(n_u=20, n_y=3, n_z=17, hidden=(64, 64))
    tc = train.TrainConfig(epochs=40, batch_size=100, gamma=1.0)
    bounds = (np.full(20, -1.0), np.full(20, 1.0))
    kls = {}
    for weak in (1.0, 0.2):
        u, y = toy.linear_robot(np.random.default_rng(0), 4000, bounds, n_y=3, strong=2, weak=weak)
        _, m = train.fit_from_scratch(cfg, tc, bounds, u, y, jax.random.PRNGKey(1), tc.epochs)
        kls[weak] = np.sort(np.asarray(m["kl_units"])[-1])[::-1]
    assert evaluate.active_units(kls[1.0]) == 0, kls[1.0]
    assert evaluate.active_units(kls[0.2]) == 2, kls[0.2]
    np.testing.assert_allclose(kls[0.2][:2], abs(np.log(0.2)), rtol=0.25)


def test_linear_robot_refuses_bad_shapes():
    b = (np.zeros(4), np.ones(4))
    for kw in ({"n_y": 4}, {"strong": 3, "n_y": 2}, {"weak": 0.0}, {"weak": 1.5}):
        with pytest.raises(ValueError, match="need"):
            toy.linear_robot(np.random.default_rng(0), 10, b, **{"n_y": 2, **kw})
    u, y = toy.linear_robot(np.random.default_rng(0), 500, b, n_y=2, strong=1, weak=0.5)
    assert u.shape == (500, 4) and y.shape == (500, 2)
    assert (u >= 0).all() and (u <= 1).all() and np.abs(u - 0.5).max() == pytest.approx(0.5)


def test_a_damaged_newest_checkpoint_falls_back_to_the_one_before(tmp_path, capsys):
    """Step 2 cut short (no _CHECKPOINT_METADATA) is no checkpoint; step 1 with a damaged file is set aside
    with a warning naming it; step 0 is restored; a save after that is written (orbax skips saves at or
    below its newest step, so nothing newer may be left in place) and nothing is deleted."""
    import os

    ck = tmp_path / "ck"
    for s in range(3):
        checkpoint.save_tree(ck, s, {"a": np.arange(3.0) + s}, {"step": s})
    os.remove(ck / "2" / "_CHECKPOINT_METADATA")
    assert checkpoint.complete_steps(ck) == [0, 1] and checkpoint.latest_step(ck) == 1
    for f in (ck / "1" / "state").rglob("*"):
        if f.is_file() and f.stat().st_size:
            f.write_bytes(b"garbage")
    step, tree = checkpoint.restore_newest(ck, lambda s: checkpoint.restore_tree(ck, {"a": np.zeros(3)}, s))
    assert step == 0 and np.array_equal(tree["a"], np.arange(3.0))
    err = capsys.readouterr().err
    assert f"checkpoint {ck / '1'} cannot be read" in err and "set aside 1.unreadable, 2.unreadable" in err
    assert sorted(p.name for p in ck.iterdir()) == ["0", "1.unreadable", "2.unreadable"]
    checkpoint.save_tree(ck, 1, {"a": np.full(3, 7.0)}, {"step": 1})
    assert checkpoint.latest_step(ck) == 1
    assert np.array_equal(checkpoint.restore_tree(ck, {"a": np.zeros(3)}, 1)["a"], np.full(3, 7.0))
    for f in (ck / "0" / "state").rglob("*"):  # nothing readable left: a clear error, all set aside
        if f.is_file() and f.stat().st_size:
            f.write_bytes(b"garbage")
    for f in (ck / "1" / "state").rglob("*"):
        if f.is_file() and f.stat().st_size:
            f.write_bytes(b"garbage")
    with pytest.raises(RuntimeError, match="no checkpoint in .* can be read"):
        checkpoint.restore_newest(ck, lambda s: checkpoint.restore_tree(ck, {"a": np.zeros(3)}, s))
    assert checkpoint.complete_steps(ck) == [] and checkpoint.restore_newest(ck, lambda s: s) == (None, None)


def test_vmapped_seeds_train_the_models_of_their_keys():
    """train.fit_seeds: K models in one vmapped run are the K models fit_from_scratch gives with the same keys
    (same initialisation, minibatches and draws; float rounding of batched products aside), and differ from
    each other."""
    tc = train.TrainConfig(epochs=4, batch_size=32)
    u, y = toy.sample(np.random.default_rng(3), 128)
    keys = [jax.random.PRNGKey(5), jax.random.fold_in(jax.random.PRNGKey(5), 1)]
    calls = []
    together = train.fit_seeds(CFG, tc, toy.BOUNDS, u, y, keys, tc.epochs, chunk=2,  # two chunks of 2 epochs
                               on_chunk=lambda done, m: calls.append((done, m["loss"].shape)))
    assert calls == [(2, (2, 2)), (4, (2, 2))]  # progress after each chunk: [models, epochs of the chunk]
    for key, (p, m) in zip(keys, together):  # fit_from_scratch with fit's chunks of 2 epochs
        kinit, kt = jax.random.split(key)
        p1 = vae.init(CFG, kinit, toy.BOUNDS, y)
        p1, _, m1 = train.fit(CFG, tc, p1, train.init_opt_state(tc, p1), train.make_dataset(u, y, n_u=3, n_y=2), kt,
                              tc.epochs, chunk=2)
        assert m["loss"].shape == m1["loss"].shape == (tc.epochs,)
        np.testing.assert_allclose(m["loss"], m1["loss"], rtol=1e-4)
        for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(p1)):
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5)
    assert not np.allclose(together[0][1]["loss"], together[1][1]["loss"])


def test_padding_to_a_larger_capacity_trains_the_same_model():
    """A dataset padded with empty rows to a larger capacity (more minibatches an epoch) trains the model of the
    unpadded one: the padding is shuffled behind the valid rows, minibatches of padding only change nothing,
    and a row's draws do not depend on the capacity (jax's partitionable threefry, which this relies on)."""
    assert jax.config.jax_threefry_partitionable
    tc = train.TrainConfig(epochs=3, batch_size=32)
    u, y = toy.sample(np.random.default_rng(4), 90)  # 3 minibatches; padded to 200 rows: 7
    p0 = vae.init(CFG, jax.random.PRNGKey(2), toy.BOUNDS, y)
    runs = [train.fit(CFG, tc, p0, train.init_opt_state(tc, p0), train.make_dataset(u, y, capacity=c), jax.random.PRNGKey(3),
                      tc.epochs) for c in (90, 200)]
    (pa, sa, ma), (pb, sb, mb) = runs
    np.testing.assert_allclose(ma["loss"], mb["loss"], rtol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves((pa, sa)), jax.tree_util.tree_leaves((pb, sb))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)  # Adam's step count too: padding takes no step


def test_vmapped_sets_train_the_models_of_their_data():
    """train.fit_sets: models on datasets of different sizes (and another set's tips normalising one of them)
    trained in one vmapped run are the models fit_seeds gives for each set alone, and a length mismatch is
    refused in one line."""
    tc = train.TrainConfig(epochs=3, batch_size=32)
    (ua, ya), (ub, yb) = toy.sample(np.random.default_rng(5), 70), toy.sample(np.random.default_rng(6), 150)
    keys = [jax.random.PRNGKey(7), jax.random.fold_in(jax.random.PRNGKey(7), 1)]
    calls = []
    together = train.fit_sets(CFG, tc, toy.BOUNDS, [(ua, ya, None), (ub, yb, ya)], keys, tc.epochs, chunk=2,
                              on_chunk=lambda done, m: calls.append((done, m["loss"].shape)))
    assert calls == [(2, (2, 2)), (3, (2, 1))]
    alone = [train.fit_seeds(CFG, tc, toy.BOUNDS, ua, ya, keys[:1], tc.epochs, chunk=2)[0],
             train.fit_seeds(CFG, tc, toy.BOUNDS, ub, yb, keys[1:], tc.epochs, chunk=2, y_norm=ya)[0]]
    for (p, m), (p1, m1) in zip(together, alone):
        assert m["loss"].shape == m1["loss"].shape == (tc.epochs,)
        np.testing.assert_allclose(m["loss"], m1["loss"], rtol=1e-4)
        for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(p1)):
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(together[1][0]["norm"]["y_mean"], ya.mean(0), rtol=1e-5)  # y normalised by set a's tips
    with pytest.raises(ValueError, match="2 sets but 1 keys"):
        train.fit_sets(CFG, tc, toy.BOUNDS, [(ua, ya, None), (ub, yb, None)], keys[:1], 1)


def test_sets_padded_to_a_precompiled_capacity_train_the_same_models_and_compile_nothing(compiles):
    """train.precompile_sets compiles, from shapes alone, what fit_sets runs at its ``capacity``: the training then
    compiles no program of its own. Padding to the capacity (3 padding-only minibatches an epoch here) leaves the
    models as the largest set's capacity gives them (a row's draws do not depend on the capacity); a capacity
    below the largest set is refused in one line."""
    tc = train.TrainConfig(epochs=3, batch_size=32)
    (ua, ya), (ub, yb) = toy.sample(np.random.default_rng(5), 70), toy.sample(np.random.default_rng(6), 150)
    keys = [jax.random.PRNGKey(7), jax.random.fold_in(jax.random.PRNGKey(7), 1)]
    sets = [(ua, ya, None), (ub, yb, ya)]
    tight = train.fit_sets(CFG, tc, toy.BOUNDS, sets, keys, tc.epochs, chunk=2)
    train.precompile_sets(CFG, tc, 2, 250, tc.epochs, chunk=2)
    compiles.clear()
    padded = train.fit_sets(CFG, tc, toy.BOUNDS, sets, keys, tc.epochs, chunk=2, capacity=250)
    assert "jit(train)" not in compiles
    for (p, m), (p1, m1) in zip(padded, tight):
        np.testing.assert_allclose(m["loss"], m1["loss"], rtol=1e-4)
        for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(p1)):
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5)
    compiles.clear()
    train.fit_sets(CFG, tc, toy.BOUNDS, sets, keys, 1, chunk=2, capacity=260)  # another capacity: its own compile
    assert compiles.count("jit(train)") == 1
    with pytest.raises(ValueError, match="capacity must be an integer >= 150"):
        train.fit_sets(CFG, tc, toy.BOUNDS, sets, keys, 1, capacity=149)


def test_one_model_padded_to_a_precompiled_capacity_trains_the_same_model_and_compiles_nothing(compiles):
    """train.precompile_fit compiles, from shapes alone, what fit_new runs at ``capacity`` (active learning's model 0
    while D_0 is measured): the training then compiles nothing, and with as many minibatches an epoch (70 and 90
    rows at batch 32: 3 either way) the model is the tight one's up to float rounding."""
    tc = train.TrainConfig(epochs=3, batch_size=32)
    u, y = toy.sample(np.random.default_rng(8), 70)
    key = jax.random.PRNGKey(9)
    tight = train.fit_new(CFG, tc, toy.BOUNDS, u, y, key, tc.epochs, chunk=2)
    train.precompile_fit(CFG, tc, 90, tc.epochs, chunk=2)
    compiles.clear()
    padded = train.fit_new(CFG, tc, toy.BOUNDS, u, y, key, tc.epochs, chunk=2, capacity=90)
    assert "jit(train)" not in compiles
    np.testing.assert_allclose(padded[2]["loss"], tight[2]["loss"], rtol=1e-4)
    for a, b in zip(jax.tree_util.tree_leaves(padded[0]), jax.tree_util.tree_leaves(tight[0])):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5)
    with pytest.raises(ValueError, match="capacity must be an integer >= 70"):
        train.fit_new(CFG, tc, toy.BOUNDS, u, y, key, 1, capacity=69)


def test_z_prior_is_the_weighted_mean_and_covariance_and_compiles_once(monkeypatch):
    """fit_z_prior's chunked one-pass moments give the masked mean and covariance of the encoder means (against
    numpy in float64), and datasets of different sizes above the chunk share one compiled program."""
    p, _, _ = _params()
    monkeypatch.setattr(vae, "PRIOR_CHUNK", 256)
    vae._prior_moments.clear_cache()
    rng = np.random.default_rng(4)
    for n in (700, 1000, 300):
        u, _ = toy.sample(rng, n)
        w = rng.random(n) > 0.3
        mz = np.asarray(vae.encode(CFG, p, jnp.asarray(u, jnp.float32))[2], float)[w]
        mean, cov = vae.fit_z_prior(CFG, p, u, w)
        np.testing.assert_allclose(np.asarray(mean), mz.mean(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(cov), np.cov(mz.T), rtol=1e-4, atol=1e-6)
    assert vae._prior_moments._cache_size() == 1
    small = vae.fit_z_prior(CFG, p, u[:5])  # below the chunk: the next power of two, no mask
    mz5 = np.asarray(vae.encode(CFG, p, jnp.asarray(u[:5], jnp.float32))[2], float)
    np.testing.assert_allclose(np.asarray(small[1]), np.cov(mz5.T), rtol=1e-4, atol=1e-6)
    u, _ = toy.sample(rng, 800)  # a whole chunk without weight adds nothing
    w = np.ones(800, bool)
    w[256:512] = False
    mz = np.asarray(vae.encode(CFG, p, jnp.asarray(u, jnp.float32))[2], float)[w]
    mean, cov = vae.fit_z_prior(CFG, p, u, w)
    np.testing.assert_allclose(np.asarray(mean), mz.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(cov), np.cov(mz.T), rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="no row of the 0 has weight"):
        vae.fit_z_prior(CFG, p, np.zeros((0, 3)))
    with pytest.raises(ValueError, match="no row of the 800 has weight"):
        vae.fit_z_prior(CFG, p, u, np.zeros(800, bool))
    with pytest.raises(ValueError, match=r"a mask of shape \(799,\) for 800 rows"):
        vae.fit_z_prior(CFG, p, u, np.ones(799, bool))


def test_initial_weights_are_flax_s_and_compile_once_a_configuration():
    """vae.init's network weights come from one compiled program a configuration (eager initialisers compiled each
    operation on first use), bit for bit Flax's; Adam's initial state likewise."""
    key = jax.random.PRNGKey(11)
    eager = vae.VAENet(CFG).init(key, jnp.zeros((1, CFG.n_u)))["params"]
    before = vae._init_net._cache_size()
    p = vae.init(CFG, key, toy.BOUNDS, np.random.default_rng(0).normal(size=(10, 2)))
    vae.init(CFG, jax.random.PRNGKey(12), toy.BOUNDS, np.random.default_rng(1).normal(size=(10, 2)))
    assert vae._init_net._cache_size() - before <= 1  # (none where another test compiled CFG's already)
    for a, b in zip(jax.tree_util.tree_leaves(p["net"]), jax.tree_util.tree_leaves(eager)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    tc = train.TrainConfig(epochs=1)
    s = train.init_opt_state(tc, p)
    want = train.make_optimizer(tc).init(p["net"])
    assert jax.tree_util.tree_structure(s) == jax.tree_util.tree_structure(want)
    for a, b in zip(jax.tree_util.tree_leaves(s), jax.tree_util.tree_leaves(want)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
