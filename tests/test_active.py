"""Active learning (Algorithms 1-2) on the 3-link toy arm: fast, and the null space is known."""
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tensegrax import acquisition as acq
from tensegrax import active, checkpoint, data, pipeline, snapshot, toy, train, vae
from tensegrax.robot import Measurement

CFG = vae.VAEConfig(n_u=3, n_y=2, n_z=1, hidden=(64, 32))
TC = train.TrainConfig(epochs=20, batch_size=50)
AC = acq.AcqConfig(populations=16, samples=64, elites=8, iterations=5, a=0.2)
AL = active.ALConfig(new_per_round=16, cem_budget=3, candidates=64, epochs_per_round=3)


class ToyRobot:
    """The arm behind the Robot interface; optional per-point delay; unreachable left half 'fails'."""

    bounds = toy.BOUNDS

    def __init__(self, delay=0.0, fail_left=False):
        self.delay, self.fail_left = delay, fail_left

    def measure(self, u):
        time.sleep(self.delay * len(u))
        y = toy.fk(np.asarray(u, float))
        ok = ~(self.fail_left & (y[:, 0] < 0)) if self.fail_left else np.ones(len(u), bool)
        return Measurement(y=np.where(ok[:, None], y, np.nan), settled=ok, info={})


def toy_fn(u):
    return toy.fk(u), jnp.ones(u.shape[0], bool)


@pytest.fixture(scope="module")
def state0():
    u, y = toy.sample(np.random.default_rng(0), 400)
    ds = train.make_dataset(u, y)
    p = vae.init(CFG, jax.random.PRNGKey(0), toy.BOUNDS, y)
    o = train.init_opt_state(TC, p)
    p, o, _ = jax.jit(train.make_train_fn(CFG, TC))(p, o, ds, jax.random.PRNGKey(1))
    return active.init_state(p, o, ds, jax.random.PRNGKey(2))


@pytest.fixture(scope="module")
def traced_rounds(state0):
    step = jax.jit(active.make_al_step(CFG, TC, AC, AL, toy_fn))
    states, metrics = [state0], []
    for _ in range(3):
        s, m = step(states[-1])
        states.append(s)
        metrics.append(jax.device_get(m))
    return step, states, metrics


def test_al_step_compiles_once_across_rounds(traced_rounds):
    step, states, metrics = traced_rounds
    assert step._cache_size() == 1
    assert [int(s.t) for s in states] == [0, 1, 2, 3]
    assert int(states[-1].adopted) == sum(int(m["added"]) for m in metrics) > 0


def test_round_replaces_exactly_the_lowest_F_rows(traced_rounds):
    _, states, metrics = traced_rounds
    s0, s1 = states[0], states[1]
    ks = active.split_round_key(s0.key)
    prop = jax.jit(lambda p, d, k: active.propose(CFG, AC, AL, p, d, k))(s0.params, s0.data, ks[2])
    n = int(prop.mask.sum())
    assert n == int(metrics[0]["added"]) > 0
    changed = np.any(np.asarray(s0.data.u) != np.asarray(s1.data.u), axis=1)
    F = np.asarray(prop.F_train)
    assert changed.sum() == n
    assert set(np.nonzero(changed)[0]) == set(np.argsort(F)[:n])  # the n lowest F (model t-1)
    np.testing.assert_allclose(np.asarray(s1.data.u)[changed], np.asarray(prop.u)[np.asarray(prop.mask)])
    np.testing.assert_allclose(np.asarray(s1.data.y)[changed], toy.fk(np.asarray(prop.u)[np.asarray(prop.mask)]),
                               atol=1e-5)
    rep = metrics[0]["replaced"]  # the rows that went, as they were: the run keeps them (replaced.npz)
    k = np.asarray(rep["mask"])
    assert k.sum() == n and rep["u"].shape == (AL.new_per_round, CFG.n_u)
    np.testing.assert_array_equal(rep["u"][k], np.asarray(s0.data.u)[changed])
    np.testing.assert_array_equal(rep["y"][k], np.asarray(s0.data.y)[changed])


def test_accepted_points_are_distanced(state0):
    ks = active.split_round_key(state0.key)
    prop = jax.jit(lambda p, d, k: active.propose(CFG, AC, AL, p, d, k))(state0.params, state0.data, ks[2])
    un = np.asarray(vae.norm_u(state0.params, prop.u))[np.asarray(prop.mask)]
    ex = np.asarray(vae.norm_u(state0.params, state0.data.u))
    assert len(un) > 1
    d_new = np.linalg.norm(un[:, None] - un[None], axis=-1)[~np.eye(len(un), dtype=bool)]
    assert d_new.min() > AC.a
    assert np.linalg.norm(un[:, None] - ex[None], axis=-1).min() > AC.a
    lo, hi = toy.BOUNDS
    assert np.all(np.asarray(prop.u) >= lo - 1e-6) and np.all(np.asarray(prop.u) <= hi + 1e-6)


class PrecompilingToy(ToyRobot):
    """The arm with a settle to compile ahead (as the MJX robot's): it records the sizes it was asked for."""

    def __init__(self, fail=False, **kw):
        super().__init__(**kw)
        self.asked, self.fail, self.measured, self.measured_then = [], fail, 0, []

    def measure(self, u):
        self.measured += 1
        return super().measure(u)

    def precompile(self, n):
        self.asked.append(n)
        self.measured_then.append(self.measured)
        if self.fail:
            raise RuntimeError("no memory for the settle's program")


def test_round_programs_compile_ahead_so_round_one_compiles_neither(state0, compiles):
    """precompile_round asks the robot to compile its settle of S points and compiles the round's training and
    proposal for D_0's shape: the round's calls then compile nothing, whatever model 0's calibration (an
    argument of the proposal's program). A training it did not compile ahead still compiles in the call (so
    the check can fail)."""
    al = dataclasses.replace(AL, epochs_per_round=2, cem_budget=2)  # programs no other test compiles
    robot = PrecompilingToy()
    pre = active.precompile_round(robot, CFG, TC, AC, al, state0.data.capacity)
    pre.join()
    assert robot.asked == [al.new_per_round] and pre.seconds > 0
    compiles.clear()
    args = (state0.params, state0.opt_state, state0.data, jax.random.PRNGKey(5))  # model 0 and D_0 as a round gets them
    jax.block_until_ready(active.round_trainer(CFG, TC, 2)(*args))
    calibrated = dataclasses.replace(AC, scale_y=0.5, scale_z=2.0, scale_u=3.0)
    host = active.HostRound(CFG, TC, calibrated, al)
    prop = host.propose(state0.params, state0.data, jax.random.PRNGKey(6))
    assert compiles == []
    jax.block_until_ready(active.round_trainer(CFG, TC, 1)(*args))
    assert compiles == ["jit(train)"]
    assert host.train is active.round_trainer(CFG, TC, 2)  # the rounds' own function
    # the same proposal as a program holding the calibration as constants
    want = jax.jit(lambda p, d, k: active.propose(CFG, calibrated, al, p, d, k))(state0.params, state0.data,
                                                                                  jax.random.PRNGKey(6))
    np.testing.assert_array_equal(np.asarray(prop.mask), np.asarray(want.mask))
    np.testing.assert_allclose(np.asarray(prop.u), np.asarray(want.u), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(prop.F_train), np.asarray(want.F_train), rtol=1e-5)


def test_a_fresh_run_compiles_round_one_ahead_and_a_resume_does_not(tmp_path):
    """The pipeline compiles round 1's programs while D_0 is collected and model 0 trains (a fresh run with
    rounds to run), records it in phases.jsonl, and raises what the compile raised after model 0 is kept."""
    p = pipeline.Preset(name="toy", n_initial=200, initial_epochs=2, max_rounds=2, adopt_total=10 ** 9,
                        vae=CFG, train=TC, acq=AC, al=AL, chunk=100)
    robot = PrecompilingToy()
    s = pipeline.run_active_learning(tmp_path / "a", p, robot, progress=False, time_budget_s=1e-3,  # one round
                                     precompile=True)  # (by default on an accelerator only)
    assert s["rounds"] == 1 and robot.asked == [AL.new_per_round] and s["precompile_s"] > 0
    assert robot.measured_then[0] >= 1  # not before D_0's first chunk (2 chunks of 100), whose settle traces first
    marks = [json.loads(x)["phase"] for x in (tmp_path / "a" / "phases.jsonl").read_text().splitlines()]
    assert marks == ["collect_s", "precompile_model0_s", "precompile_model0_wait_s", "initial_train_s", "calibrate_s",
                     "precompile_s", "precompile_wait_s", "first_round_s"]
    robot.asked.clear()  # a resume has no model 0 to train beside the compile: round 1 of the call compiles
    beside = []  # called after the call's first round, as its state stood then
    s = pipeline.run_active_learning(tmp_path / "a", p, robot, progress=False, precompile=True,
                                     beside_rounds=lambda: beside.append(len(robot.asked)))
    assert s["rounds"] == 2 and robot.asked == [] and "precompile_s" not in s and beside == [0]
    s = pipeline.run_active_learning(tmp_path / "a", p, robot, progress=False, beside_rounds=lambda: beside.append(1))
    assert s["rounds_run"] == 0 and beside == [0]  # no round ran: not called
    off = PrecompilingToy()  # precompile=False: round 1 compiles them, as a resumed run's does
    s = pipeline.run_active_learning(tmp_path / "c", p, off, progress=False, precompile=False, time_budget_s=1e-3)
    assert s["rounds"] == 1 and off.asked == [] and "precompile_s" not in s
    assert pipeline.run_active_learning(tmp_path / "d", p, PrecompilingToy(), progress=False,  # CPU: the default is off
                                        time_budget_s=1e-3).get("precompile_s") is None
    bad = PrecompilingToy(fail=True)
    with pytest.raises(RuntimeError, match="no memory"):
        pipeline.run_active_learning(tmp_path / "b", p, bad, progress=False, precompile=True)
    assert (tmp_path / "b" / "model0").exists() and checkpoint.latest_step(tmp_path / "b" / "ckpt") == 0


def test_round_one_training_compiles_once_model_zero_has_trained_a_chunk(tmp_path, monkeypatch):
    """Round 1's training and proposal compile only after model 0's first chunk of epochs (not beside model 0's
    own trace and compile), its settle once D_0's first chunk is in."""
    events = []
    real_fit, real_compile = train.fit_new, active._compile_round_programs

    def fit_new(*a, on_chunk=None, **k):
        def tick(done, m):
            events.append("model 0 chunk")
            on_chunk(done, m)
        return real_fit(*a, on_chunk=tick, **k)

    monkeypatch.setattr(train, "fit_new", fit_new)
    monkeypatch.setattr(active, "_compile_round_programs",
                        lambda *a: (events.append("round programs compile"), real_compile(*a)))
    p = pipeline.Preset(name="toy", n_initial=200, initial_epochs=2, max_rounds=1, adopt_total=10 ** 9,
                        vae=CFG, train=TC, acq=AC, al=AL, chunk=100)
    robot = PrecompilingToy()
    s = pipeline.run_active_learning(tmp_path, p, robot, progress=False, precompile=True)
    assert s["rounds"] == 1 and robot.measured_then[0] >= 1  # the settle: after D_0's first chunk
    assert events.count("round programs compile") == 1
    assert events.index("round programs compile") > events.index("model 0 chunk")


def test_model_zero_programs_compile_while_d0_is_measured_before_round_one_settle(tmp_path, monkeypatch, compiles):
    """A fresh run compiles model 0's training (D_0 padded to n_initial rows) in a thread from D_0's first chunk,
    then starts round 1's settle compile; model 0 trains at that capacity and compiles no program of its own."""
    events, real_pre, real_fit = [], train.precompile_fit, train.fit_new
    monkeypatch.setattr(train, "precompile_fit", lambda *a, **k: (events.append(("model 0 programs", a[2])),
                                                                  real_pre(*a, **k)))

    def fit_new(*a, on_chunk=None, capacity=None, **k):
        events.append(("model 0 trains", capacity, "jit(train)" in compiles))
        compiles.clear()
        out = real_fit(*a, on_chunk=on_chunk, capacity=capacity, **k)
        events.append(("model 0 trained", "jit(train)" in compiles))
        return out

    monkeypatch.setattr(train, "fit_new", fit_new)
    cfg = dataclasses.replace(CFG, hidden=(24, 24))  # a model no other test compiled
    p = pipeline.Preset(name="toy", n_initial=200, initial_epochs=2, max_rounds=1, adopt_total=10 ** 9,
                        vae=cfg, train=TC, acq=AC, al=AL, chunk=100)
    robot = PrecompilingToy()
    real_settle = robot.precompile
    robot.precompile = lambda n: (events.append(("settle", robot.measured)), real_settle(n))
    s = pipeline.run_active_learning(tmp_path, p, robot, progress=False, precompile=True, time_budget_s=1e-3)
    assert s["rounds"] == 1 and s["precompile_model0_s"] > 0
    assert events[0] == ("model 0 programs", 200) and events[1][0] in ("settle", "model 0 trains")
    assert ("model 0 trains", 200, True) in events and ("model 0 trained", False) in events
    assert [e for e in events if e[0] == "settle"][0][1] >= 1  # after D_0's first chunk of 100


def test_collect_calls_first_once_after_its_first_chunk_or_at_once_when_it_has_its_data(tmp_path):
    robot, seen = PrecompilingToy(), []
    u = np.random.default_rng(0).uniform(*toy.BOUNDS, size=(30, len(toy.BOUNDS[0])))
    d = pipeline.collect(robot, u, tmp_path / "d0.npz", chunk=10, progress=False,
                         first=lambda: seen.append(robot.measured))
    assert seen == [1] and robot.measured == 3 and len(d["y"]) == 30
    again = pipeline.collect(robot, u, tmp_path / "d0.npz", chunk=10, progress=False,
                             first=lambda: seen.append(robot.measured))
    assert seen == [1, 3] and robot.measured == 3 and np.array_equal(again["y"], d["y"])  # read back, measured nothing


@pytest.fixture(scope="module")
def host():
    return active.HostRound(CFG, TC, AC, AL)


def test_host_round_equals_compiled_round(state0, traced_rounds, host):
    _, states, _ = traced_rounds
    s = state0
    for _ in range(3):
        s, _, _ = host(s, ToyRobot())
    np.testing.assert_array_equal(np.asarray(s.data.u), np.asarray(states[-1].data.u))
    np.testing.assert_allclose(np.asarray(s.data.y), np.asarray(states[-1].data.y), atol=1e-6)
    # the same training compiled into two different programs: equal up to float32 rounding
    for a, b in zip(jax.tree_util.tree_leaves(s.params), jax.tree_util.tree_leaves(states[-1].params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


def test_a_simulators_settle_iterations_reach_the_round_log(state0, host):
    """A robot whose measurement reports its equilibria (the simulator's ``info["equilibrium"]``) has the settle's
    Newton iterations in the round's timing, so rounds.jsonl says how long its slowest sample took."""
    class Counted(ToyRobot):
        def measure(self, u):
            m = super().measure(u)
            its = np.arange(len(u)) + 3
            return Measurement(y=m.y, settled=m.settled, info={"equilibrium": Equilibrium(iterations=its)})

    class Equilibrium:  # what the round reads of an Equilibrium
        def __init__(self, iterations):
            self.iterations = iterations

    _, m, timing = host(state0, Counted())
    n = int(m["accepted"])
    assert timing["settle_iterations_max"] == n + 2 and timing["settle_iterations_mean"] == pytest.approx(2 + (n + 1) / 2)
    _, _, plain = host(state0, ToyRobot())
    assert "settle_iterations_max" not in plain  # a robot that reports none (hardware)


def test_points_that_do_not_settle_are_never_added(state0, host):
    s, m, _ = host(state0, ToyRobot(fail_left=True))
    y = np.asarray(s.data.y)
    assert np.all(np.isfinite(y))
    new_rows = np.any(np.asarray(s.data.u) != np.asarray(state0.data.u), axis=1)
    assert int(m["added"]) == new_rows.sum() < int(m["accepted"])  # some proposals failed
    assert np.all(y[new_rows, 0] >= 0)


def test_training_overlaps_measurement(state0):
    """Round time ~ max(train, measure), not their sum: a robot stub with a per-point delay."""
    tc = train.TrainConfig(epochs=20, batch_size=8)  # a slower training (50 minibatches an epoch)
    al = active.ALConfig(new_per_round=16, cem_budget=3, candidates=64, epochs_per_round=30)
    host = active.HostRound(CFG, tc, AC, al)
    train_fn = host.train
    s = state0
    s, _, _ = host(s, ToyRobot())  # compile
    t = time.perf_counter()
    jax.block_until_ready(train_fn(s.params, s.opt_state, s.data, jax.random.PRNGKey(0)))
    t_train = time.perf_counter() - t
    n = int(np.asarray(host.propose(s.params, s.data, active.split_round_key(s.key)[2]).mask).sum())
    assert n > 0
    # Measuring takes twice as long as training, as on the robot (minutes of moves against seconds of
    # training): the round should then cost about the measurement, with training hidden inside it, even
    # when another process on the cores slows the training that runs inside the round.
    delay = 2.0 * t_train / n
    s2, _, timing = host(s, ToyRobot(delay=delay))
    t_meas = timing["measure_s"]
    assert t_meas >= 1.8 * t_train
    # Training is waited for neither before the measurement (propose_s) nor after it (finish_s): it ran
    # inside it, so the round costs about max(train, measure), not their sum.
    assert timing["propose_s"] < 0.5 * t_train, (t_train, timing)
    assert timing["finish_s"] < 0.5 * t_train, (t_train, timing)
    assert timing["round_s"] < t_meas + 0.5 * t_train, (t_train, timing)


_TOY_RUN = r"""
import sys, time, numpy as np
sys.path.insert(0, {tests!r})
from test_active import ToyRobot, CFG, TC, AC, AL
from tensegrax import pipeline
p = pipeline.Preset(name="toy", n_initial=300, initial_epochs=10, max_rounds=5, adopt_total=10**9,
                    vae=CFG, train=TC, acq=AC, al=AL, chunk=100)
print(pipeline.run_active_learning(sys.argv[1], p, ToyRobot(delay=float(sys.argv[2])), seed=3, robot_name="toy",
                                   progress=False, checkpoint_s=0), flush=True)
"""


def _run_toy(out, delay=0.0, kill_after_round=None, cache=None):
    code = _TOY_RUN.format(tests=os.path.dirname(__file__))
    # the runs share XLA's persistent compilation cache (compiles dominate a toy run)
    cache = out.parent / "xla_cache" if cache is None else cache
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=str(cache),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    p = subprocess.Popen([sys.executable, "-c", code, str(out), str(delay)], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if kill_after_round is None:
        o, _ = p.communicate(timeout=600)
        assert p.returncode == 0, o
        return
    log = out / "rounds.jsonl"
    t0 = time.time()
    while time.time() - t0 < 600:
        rows = log.read_text().splitlines() if log.exists() else []
        if len(rows) >= kill_after_round:
            break
        assert p.poll() is None, p.stdout.read()
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()


@pytest.mark.slow
def test_kill_and_resume_gives_the_uninterrupted_result(tmp_path):
    _run_toy(tmp_path / "a")
    # the slow robot keeps round 3 in flight when the log shows round 2: killed mid-round
    _run_toy(tmp_path / "b", delay=0.05, kill_after_round=2)
    rows = (tmp_path / "b" / "rounds.jsonl").read_text().splitlines()
    assert 2 <= len(rows) < 5 and not (tmp_path / "b" / "final.npz").exists()
    # resumed on "another machine": from what tensegrax.snapshot packs (device_bench.sh's state pack)
    snapshot.pack(tmp_path / "b", tmp_path / "parts" / "state", part_mib=0.5)
    moved = snapshot.unpack(tmp_path / "parts" / "state.json", tmp_path / "moved")
    # and as if the kill had torn the next round's line half-way: the resume drops it and redoes the round
    with (moved / "rounds.jsonl").open("a") as f:
        f.write('{"round": 9, "added": 1')
    _run_toy(moved, cache=tmp_path / "xla_cache")
    a, b = np.load(tmp_path / "a" / "final.npz"), np.load(moved / "final.npz")
    np.testing.assert_array_equal(a["u"], b["u"])
    np.testing.assert_array_equal(a["y"], b["y"])
    ra = [json.loads(x) for x in (tmp_path / "a" / "rounds.jsonl").read_text().splitlines()]
    rb = [json.loads(x) for x in (moved / "rounds.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rb] == [1, 2, 3, 4, 5]
    assert [r["added"] for r in ra] == [r["added"] for r in rb]
    ka, kb = np.load(tmp_path / "a" / "replaced.npz"), np.load(moved / "replaced.npz")  # no row twice, none lost
    for f in ("u", "y", "round"):
        np.testing.assert_array_equal(ka[f], kb[f])
    # every point the robot measured and settled: D_0's and each adopted one, the replaced ones included
    u_all, y_all, missing = data.measured(moved)
    d0 = np.load(moved / "initial.npz")
    assert missing == 0 and len(u_all) == int(d0["settled"].sum()) + rb[-1]["adopted"] > len(b["u"])
    assert len(kb["u"]) == rb[-1]["adopted"] and set(kb["round"]) <= {1, 2, 3, 4, 5}
    np.testing.assert_allclose(y_all, toy.fk(u_all), atol=1e-5)


@pytest.mark.slow
def test_rounds_between_checkpoints_are_redone_exactly_and_an_error_keeps_the_rounds_done(tmp_path):
    """Checkpoints every ``checkpoint_s``: a kill loses the rounds since the last one (their log lines and
    replaced rows are dropped and redone, with the same result); an exception checkpoints the last round done."""
    from tensegrax import pipeline

    p = pipeline.Preset(name="toy", n_initial=200, initial_epochs=2, max_rounds=4, adopt_total=10 ** 9,
                        vae=CFG, train=TC, acq=AC, al=AL, chunk=100)
    with pytest.raises(ValueError, match="checkpoint_s"):
        pipeline.run_active_learning(tmp_path / "bad", p, ToyRobot(), progress=False, checkpoint_s=-1)
    run = lambda out, rob, **kw: pipeline.run_active_learning(out, p, rob, seed=1, progress=False, **kw)
    run(tmp_path / "a", ToyRobot(), checkpoint_s=0)
    assert checkpoint.complete_steps(tmp_path / "a" / "ckpt") == [2, 3, 4]  # every round (orbax keeps 3)

    class Fails(ToyRobot):  # the robot fails in round 3's measurement
        calls = 0

        def measure(self, u):
            Fails.calls += 1
            if Fails.calls == 2 + 3:  # D_0's two chunks, then rounds 1, 2, 3
                raise RuntimeError("the robot stopped")
            return super().measure(u)

    b = tmp_path / "b"
    with pytest.raises(RuntimeError, match="robot stopped"):
        run(b, Fails(), checkpoint_s=1e9)
    assert checkpoint.complete_steps(b / "ckpt") == [0, 2]  # model 0, and the last round done
    assert len((b / "rounds.jsonl").read_text().splitlines()) == 2
    assert set(np.load(b / "replaced.npz")["round"]) <= {1, 2}
    run(b, ToyRobot(), checkpoint_s=1e9)
    assert checkpoint.complete_steps(b / "ckpt") == [0, 2, 4]  # a checkpoint when the rounds end
    # a kill after round 4's line and rows but before its checkpoint: the resume redoes rounds 3 and 4
    import shutil

    shutil.rmtree(b / "ckpt" / "4")
    (b / "final.npz").unlink()
    run(b, ToyRobot(), checkpoint_s=1e9)
    for f in ("final.npz", "replaced.npz"):
        fa, fb = np.load(tmp_path / "a" / f), np.load(b / f)
        for k in fa.files:
            np.testing.assert_array_equal(fa[k], fb[k])
    ra, rb = ((tmp_path / x / "rounds.jsonl").read_text().splitlines() for x in "ab")
    assert [json.loads(r)["round"] for r in rb] == [1, 2, 3, 4]
    assert [json.loads(r)["added"] for r in ra] == [json.loads(r)["added"] for r in rb]


def test_a_resume_keeps_the_checkpointed_rounds_lines(tmp_path):
    log = tmp_path / "rounds.jsonl"
    rows = [json.dumps({"round": r, "added": r}) for r in (1, 2, 3)]
    log.write_text("\n".join(rows) + "\n\n" + '{"round": 4, "ad')
    assert pipeline._log_lines_through(log, 2) == rows[:2]  # round 3 is redone, the torn round 4 dropped
    assert pipeline._log_lines_through(log, 3) == rows
    assert pipeline._log_lines_through(tmp_path / "none.jsonl", 0) == []
    log.write_text(rows[0] + "\n" + '{"round": 2, "ad' + "\n" + rows[2] + "\n")
    with pytest.raises(ValueError, match="line 2 of 3 is not JSON"):
        pipeline._log_lines_through(log, 3)
    for bad in ('{"added": 2}', '{"round": "2"}', "[2]"):  # a complete JSON line that is no round's
        log.write_text(rows[0] + "\n" + bad + "\n")
        with pytest.raises(ValueError, match='line 2 of 2 has no integer "round" >= 1'):
            pipeline._log_lines_through(log, 3)


@pytest.mark.slow
def test_al_step_with_the_mjx_settle_traced_in(settler):
    """The tower's round: MJX settle inside the compiled al_step (small sizes; CPU compile ~2 min)."""
    from tensegrax import robot
    from tensegrax.sim.mjx import MjxSettler

    cfg = vae.VAEConfig(hidden=(64, 32))
    tc = train.TrainConfig(epochs=5, batch_size=32)
    ac = acq.AcqConfig(populations=4, samples=32, elites=4, iterations=3, a=0.5)
    al = active.ALConfig(new_per_round=8, cem_budget=2, candidates=16, epochs_per_round=2)
    b = robot.paper_bounds()
    u = robot.sample_uniform(np.random.default_rng(0), 64)
    eq = settler.settle(u)
    ds = train.make_dataset(u, eq.tip)
    p = vae.init(cfg, jax.random.PRNGKey(0), b, eq.tip)
    mj = MjxSettler()
    s = mj.replicate(active.init_state(p, train.init_opt_state(tc, p), ds, jax.random.PRNGKey(2)))
    step = jax.jit(active.make_al_step(cfg, tc, ac, al, mj.measure_fn()))
    for _ in range(2):
        s2, m = step(s)
        new = np.any(np.asarray(s2.data.u) != np.asarray(s.data.u), axis=1)
        assert new.sum() == int(m["added"]) > 0
        ref = settler.settle(np.clip(np.asarray(s2.data.u)[new].astype(float), *b))
        assert ref.converged.all()
        np.testing.assert_allclose(np.asarray(s2.data.y)[new], ref.tip, atol=1e-3)  # traced MJX == C MuJoCo
        s = s2
    assert step._cache_size() == 1


def test_a_d0_cut_short_is_not_finished_by_another_robot(tmp_path):
    """The configuration check comes before any measurement: a run killed while collecting D_0 (no
    checkpoint yet) refuses a rerun with another robot instead of finishing D_0 with it."""
    from tensegrax import pipeline

    class Cut(ToyRobot):
        calls = 0

        def measure(self, u):
            Cut.calls += 1
            if Cut.calls == 2:
                raise KeyboardInterrupt
            return super().measure(u)

    p = pipeline.Preset(name="toy", n_initial=200, initial_epochs=2, max_rounds=1, adopt_total=10 ** 9,
                        vae=CFG, train=TC, acq=AC, al=AL, chunk=100)
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_active_learning(tmp_path, p, Cut(), robot_name="hardware", progress=False)
    partial = tmp_path / "initial.partial.npz"
    assert len(np.load(partial)["u"]) == 100 and not (tmp_path / "ckpt").exists()
    with pytest.raises(ValueError, match="another configuration"):
        pipeline.run_active_learning(tmp_path, p, ToyRobot(), robot_name="sim:mujoco", progress=False)
    assert len(np.load(partial)["u"]) == 100  # nothing measured by the refused call
    assert json.loads((tmp_path / "run.json").read_text())["robot"] == "hardware"


@pytest.mark.slow
def test_time_budget_stops_rounds_and_a_rerun_resumes(tmp_path):
    from tensegrax import pipeline

    p = pipeline.Preset(name="toy", n_initial=200, initial_epochs=2, max_rounds=4, adopt_total=10 ** 9,
                        vae=CFG, train=TC, acq=AC, al=AL, chunk=100)
    with pytest.raises(ValueError, match="time_budget_s"):
        pipeline.run_active_learning(tmp_path / "bad", p, ToyRobot(), progress=False, time_budget_s=-1.0)
    assert not (tmp_path / "bad").exists()  # refused before anything was measured or written
    s = pipeline.run_active_learning(tmp_path, p, ToyRobot(), progress=False, time_budget_s=0.0)
    assert s["stopped"] == "time" and s["rounds"] == 0 and s["rounds_run"] == 0 and s["mode"] is None
    # the first round starts (nothing predicts it); it compiles, so it alone outlasts 0.5 s
    s = pipeline.run_active_learning(tmp_path, p, ToyRobot(delay=0.01), progress=False, time_budget_s=0.5)
    assert s["stopped"] == "time" and s["rounds"] == 1 and s["rounds_run"] == 1 and s["mode"] == "host"
    s = pipeline.run_active_learning(tmp_path, p, ToyRobot(), progress=False)
    assert s["stopped"] == "rounds" and s["rounds"] == 4 and s["rounds_run"] == 3 and s["mode"] == "host"
    assert len((tmp_path / "rounds.jsonl").read_text().splitlines()) == 4
    # each call appended its phase marks as they ended (a killed call keeps those it reached)
    marks = [json.loads(x) for x in (tmp_path / "phases.jsonl").read_text().splitlines()]
    assert [m["phase"] for m in marks] == ["collect_s", "initial_train_s", "calibrate_s",
                                           "collect_s", "first_round_s", "collect_s", "first_round_s"]
    assert all(m["s"] >= 0 and m["since_start_s"] >= m["s"] - 0.01 for m in marks)
    done = pipeline.run_active_learning(tmp_path, p, ToyRobot(), progress=False)  # nothing left to run
    assert done["stopped"] == "rounds" and done["rounds"] == 4 and done["rounds_run"] == 0 and done["mode"] is None
    # a resume with another robot (e.g. begun with MJX, resumed with C MuJoCo) is refused before it measures
    with pytest.raises(ValueError, match="another configuration"):
        pipeline.run_active_learning(tmp_path, p, ToyRobot(), robot_name="sim:mujoco", progress=False)
    # a folder from before run.json (e.g. an older state pack): the newest checkpoint's configuration
    (tmp_path / "run.json").unlink()
    with pytest.raises(ValueError, match="another configuration"):
        pipeline.run_active_learning(tmp_path, p, ToyRobot(), robot_name="sim:mujoco", progress=False)
    assert not (tmp_path / "run.json").exists()
    done = pipeline.run_active_learning(tmp_path, p, ToyRobot(), progress=False)  # its own robot: resumes
    assert done["rounds"] == 4 and done["rounds_run"] == 0
    assert json.loads((tmp_path / "run.json").read_text())["robot"] == "sim"


@pytest.mark.slow
def test_a_damaged_newest_round_checkpoint_resumes_from_the_one_before(tmp_path, capsys):
    """Active learning after 3 rounds; round 3's checkpoint damaged, and a round-4 folder that never
    completed (it does not make the run count as finished): a rerun warns, resumes after round 2 (its log
    cut there), runs round 3 again and sets the damaged folders aside."""
    from tensegrax import pipeline

    p = pipeline.Preset(name="toy", n_initial=200, initial_epochs=2, max_rounds=3, adopt_total=10 ** 9,
                        vae=CFG, train=TC, acq=AC, al=AL, chunk=100)
    assert pipeline.run_active_learning(tmp_path, p, ToyRobot(), progress=False, checkpoint_s=0)["rounds"] == 3
    ck = tmp_path / "ckpt"
    for f in (ck / "3" / "state").rglob("*"):
        if f.is_file() and f.stat().st_size:
            f.write_bytes(b"garbage")
    (ck / "4").mkdir()  # a save cut short: no _CHECKPOINT_METADATA
    capsys.readouterr()
    s = pipeline.run_active_learning(tmp_path, p, ToyRobot(), progress=False)
    err = capsys.readouterr().err
    assert "ckpt/3 cannot be read" in err and "resuming from step 2" in err
    assert s["rounds"] == 3 and s["rounds_run"] == 1
    assert checkpoint.complete_steps(ck)[-1] == 3 and (ck / "3.unreadable").is_dir() and (ck / "4.unreadable").is_dir()
    assert [json.loads(x)["round"] for x in (tmp_path / "rounds.jsonl").read_text().splitlines()] == [1, 2, 3]


class TracedToy(ToyRobot):
    """The toy arm as a TraceableRobot: its forward kinematics traced into the round."""

    def measure_fn(self):
        return toy_fn

    def replicate(self, tree):
        return tree


def test_the_round_runner_follows_the_robot_protocol(state0):
    """A TraceableRobot's rounds are compiled whole (unless traced=False), a plain Robot's run on the host."""
    from tensegrax.protocols import Robot, TraceableRobot

    assert isinstance(TracedToy(), TraceableRobot) and isinstance(ToyRobot(), Robot)
    assert not isinstance(ToyRobot(), TraceableRobot)
    p = pipeline.Preset(name="toy", n_initial=300, initial_epochs=2, max_rounds=1, adopt_total=10**9,
                        vae=CFG, train=TC, acq=AC, al=AL, chunk=100)
    modes = [pipeline._round_runner(robot, p, AC, state0, traced)[1]
             for robot, traced in ((TracedToy(), None), (TracedToy(), False), (ToyRobot(), None), (ToyRobot(), True))]
    assert modes == ["traced", "host", "host", "host"]


@pytest.mark.slow
def test_rounds_are_compiled_whole_for_a_traceable_robot_only(tmp_path):
    """The same through run_active_learning, one round each; both runners keep every replaced row."""
    p = pipeline.Preset(name="toy", n_initial=300, initial_epochs=2, max_rounds=1, adopt_total=10**9,
                        vae=CFG, train=TC, acq=AC, al=AL, chunk=100)
    modes = {}
    for name, robot, traced in (("traced", TracedToy(), None), ("host", TracedToy(), False), ("plain", ToyRobot(), None)):
        s = pipeline.run_active_learning(tmp_path / name, p, robot, seed=3, robot_name="toy", progress=False,
                                         traced=traced)
        modes[name] = s["mode"]
        assert len(np.load(tmp_path / name / "replaced.npz")["u"]) == s["adopted"] > 0
    assert modes == {"traced": "traced", "host": "host", "plain": "host"}


def test_model_zero_is_the_evaluations_random_model(tmp_path):
    """Model 0 trains on D_0's settled points as reproduce trains its models (train.scratch_key, fit_new) and is
    kept under the evaluation's digest: reproduce reads it as the random model, the same parameters and metrics
    it would train, and trains the other models only. Points that failed in D_0 are left out of model 0."""
    from tensegrax import reproduction, scratch, store

    p = pipeline.Preset(name="toy", n_initial=200, initial_epochs=3, max_rounds=1, adopt_total=10 ** 9,
                        vae=CFG, train=TC, acq=AC, al=AL, chunk=100)
    out = tmp_path / "rep"
    pipeline.run_active_learning(out / "active", p, ToyRobot(fail_left=True), seed=4, robot_name="toy", progress=False)
    d0 = np.load(out / "active" / "initial.npz")
    ok0 = d0["settled"] & np.all(np.isfinite(d0["y"]), axis=1)
    assert 0 < ok0.sum() < len(ok0)
    sets = {"random": (d0["u"][ok0], d0["y"][ok0]), "active": toy.sample(np.random.default_rng(5), 120)}
    said = []
    ev = reproduction._Eval(out=out, preset=p, seed=4, settler=None, settle_with=None, bounds=toy.BOUNDS,
                            say=said.append, cached={}, progress=False)
    got = scratch.models(ev, sets, 1)
    assert said == ["the random model: active learning's model 0 (the same data, configuration and key)",
                    "training the active model from scratch on 120 points, training seeds [0]"]
    assert ev.cached == {"random": False, "active": False}
    trained = train.fit_seeds(CFG, TC, toy.BOUNDS, *sets["random"], [train.scratch_key(4)], p.initial_epochs)[0]
    for a, b in zip(jax.tree_util.tree_leaves(got["random"][0][0]), jax.tree_util.tree_leaves(trained[0])):
        np.testing.assert_array_equal(a, b)
    for k in trained[1]:
        np.testing.assert_array_equal(got["random"][0][1][k], trained[1][k])
    key = store.model_key(CFG, TC, toy.BOUNDS, *sets["random"], p.initial_epochs, 4)
    assert store.load_model(out / "eval" / "random_model", key, CFG) is not None  # copied into eval/
    # another seed's run keys its models otherwise: model 0 of seed 4 is not seed 5's random model
    said.clear()
    ev5 = reproduction._Eval(out=out, preset=p, seed=5, settler=None, settle_with=None, bounds=toy.BOUNDS,
                             say=said.append, cached={}, progress=False)
    scratch.models(ev5, {"random": sets["random"]}, 1)
    assert said == ["training the random model from scratch on %d points, training seeds [0]" % ok0.sum()]
