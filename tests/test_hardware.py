"""Hardware adapter on loopback DDS (Cyclone, real middleware, random domain): wire format, emulator, safety."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("cyclonedds", reason="hardware extra not installed")

from tensegrax.hw import msgs  # noqa: E402

os.environ["CYCLONEDDS_URI"] = msgs.LOOPBACK_URI  # before the first participant of this process

from tensegrax import robot  # noqa: E402
from tensegrax.hw import config as hwc  # noqa: E402
from tensegrax.hw.emulator import Emulator  # noqa: E402
from tensegrax.hw.robot import HardwareError, HardwareRobot  # noqa: E402

FAST = dict(slew_mpa_per_s=20.0, keepalive_hz=50.0, window_s=0.15, min_wait_s=0.1, max_wait_s=3.0,
            pressure_tau_s=0.02, pose_hz=200.0, spread_m=0.002, drift_m=0.0005, noise_m=0.0002,
            translation=np.array([0.1, -0.2, 0.05]), tip_offset=np.array([0.0, 0.01, 0.0]), watchdog_s=0.5)
FAST_TOML = (hwc.DEFAULT.read_text()
             .replace("slew_mpa_per_s = 1.0", "slew_mpa_per_s = 20.0").replace("keepalive_hz = 20.0", "keepalive_hz = 50.0")
             .replace("window_s = 0.5", "window_s = 0.15").replace("min_wait_s = 0.3", "min_wait_s = 0.1")
             .replace("max_wait_s = 6.0", "max_wait_s = 3.0").replace("pressure_tau_s = 0.3", "pressure_tau_s = 0.02")
             .replace("pose_hz = 100.0", "pose_hz = 200.0").replace("drift_m = 0.001", "drift_m = 0.0005"))
ENV = dict(os.environ, CYCLONEDDS_URI=msgs.LOOPBACK_URI, JAX_PLATFORMS="cpu")


_USED_DOMAINS: set[int] = set()


def _domain():
    """A DDS domain no other test of this process has used: a test that shares one with the module's
    emulator (which streams poses all along) would see a robot that is never silent."""
    rng = np.random.default_rng()
    while (d := int(rng.integers(30, 200))) in _USED_DOMAINS:
        pass
    _USED_DOMAINS.add(d)
    return d


class CommandTap:
    """An independent DDS reader on the command topic (what the valve box would receive)."""

    def __init__(self, cfg, domain):
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        self.dp = DomainParticipant(domain)
        self.r = DataReader(self.dp, Topic(self.dp, msgs.ros_topic(cfg.command_topic), msgs.Float64MultiArray),
                            qos=msgs.qos_command())
        self.got = []

    def poll(self):
        self.got += [np.asarray(m.data) for m in self.r.take(N=1000) if isinstance(m, msgs.Float64MultiArray)]
        return self.got


@pytest.fixture(scope="module")
def cfg():
    return hwc.load(None, **FAST)


@pytest.fixture(scope="module")
def fast_toml(tmp_path_factory):
    p = tmp_path_factory.mktemp("hw") / "fast.toml"
    p.write_text(FAST_TOML)
    assert hwc.load(p).slew_mpa_per_s == 20.0
    return p


def _wait_until(done, timeout_s: float, what: str, proc=None, every_s: float = 0.05):
    """Poll ``done()`` until it holds; fail naming ``what`` after ``timeout_s`` (or once ``proc`` has exited,
    with its output)."""
    t0 = time.monotonic()
    while not done():
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"{what}: the process exited first ({proc.returncode}): {proc.communicate()}")
        if time.monotonic() - t0 > timeout_s:
            pytest.fail(f"{what}: not within {timeout_s} s")
        time.sleep(every_s)


@pytest.fixture(scope="module")
def _module_emulator(cfg, settler, tmp_path_factory):
    dom = _domain()
    log = tmp_path_factory.mktemp("emu") / "emu.jsonl"
    em = Emulator(cfg, domain=dom, log_path=log, settler=settler).start()
    yield em, dom, log
    em.stop()


@pytest.fixture
def emulated(_module_emulator):
    """The module's emulator, left vented after each test: its loop takes a client's last command only after
    the settle in hand, and a slow one (a warm start failed, then the cold retry) once let the next test
    start while the emulator still read "pressurised" from the one before."""
    yield _module_emulator
    _wait_until(lambda: _module_emulator[0].vented, 60, "the emulator vented after the test")


def test_wire_format_equals_ros2_serialiser():
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    p = np.linspace(0.1, 0.6, 40)
    ours = bytes(msgs.pressure_command(p).serialize())
    theirs = bytes(ts.serialize_cdr(T["std_msgs/msg/Float64MultiArray"](
        layout=T["std_msgs/msg/MultiArrayLayout"](dim=[T["std_msgs/msg/MultiArrayDimension"](
            label="cylinder", size=40, stride=40)], data_offset=0), data=p), "std_msgs/msg/Float64MultiArray"))
    assert ours == theirs and ours[:4] == b"\x00\x01\x00\x00"  # XCDR1, little endian
    ours = bytes(msgs.pose_stamped([1.0, -2.0, 3.5], [0.0, 0.0, 0.6, 0.8], "mocap", now=12.25).serialize())
    theirs = bytes(ts.serialize_cdr(T["geometry_msgs/msg/PoseStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=12, nanosec=250000000),
                                        frame_id="mocap"),
        pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=1.0, y=-2.0, z=3.5),
                                         orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.6, w=0.8))),
        "geometry_msgs/msg/PoseStamped"))
    assert ours == theirs
    names = {c.__name__: c.__idl_typename__ for c in (msgs.Float64MultiArray, msgs.MultiArrayLayout,
                                                       msgs.MultiArrayDimension, msgs.PoseStamped, msgs.Header,
                                                       msgs.Time, msgs.Pose, msgs.Point, msgs.Quaternion)}
    assert names == {"Float64MultiArray": "std_msgs::msg::dds_::Float64MultiArray_",
                     "MultiArrayLayout": "std_msgs::msg::dds_::MultiArrayLayout_",
                     "MultiArrayDimension": "std_msgs::msg::dds_::MultiArrayDimension_",
                     "PoseStamped": "geometry_msgs::msg::dds_::PoseStamped_",
                     "Header": "std_msgs::msg::dds_::Header_", "Time": "builtin_interfaces::msg::dds_::Time_",
                     "Pose": "geometry_msgs::msg::dds_::Pose_", "Point": "geometry_msgs::msg::dds_::Point_",
                     "Quaternion": "geometry_msgs::msg::dds_::Quaternion_"}
    assert msgs.ros_topic("/natnet/tip/pose") == "rt/natnet/tip/pose"
    os.environ["ROS_DOMAIN_ID"] = "17"
    try:
        assert msgs.domain_id() == 17 and msgs.domain_id(3) == 3
        for bad in (-1, 233, 2.0, True):
            with pytest.raises(ValueError, match="the DDS domain must be an integer in 0-232"):
                msgs.domain_id(bad)
        os.environ["ROS_DOMAIN_ID"] = "x"
        with pytest.raises(ValueError, match="ROS_DOMAIN_ID must be an integer in 0-232, got 'x'"):
            msgs.domain_id()
    finally:
        del os.environ["ROS_DOMAIN_ID"]


def test_frame_transform_roundtrip(cfg):
    tip = np.array([0.3, -0.1, 1.1])
    assert np.allclose(cfg.to_base(cfg.to_mocap(tip), (0, 0, 0, 1)), tip)
    # Motive is Y-up: the base's up axis is the mocap y axis
    assert np.allclose(cfg.rotation @ [0, 1, 0], [0, 0, 1])
    with pytest.raises(ValueError, match="rotation"):
        hwc.load(None, rotation=np.diag([1.0, 1.0, -1.0]))


def test_measure_through_emulator_matches_simulator(emulated, cfg, settler, tmp_path):
    _, dom, _ = emulated
    u = robot.sample_uniform(np.random.default_rng(5), 4)
    with HardwareRobot(cfg, armed=True, log_dir=tmp_path, domain=dom, handle_signals=False) as r:
        m = r.measure(u)
    ref = settler.settle(u)
    assert m.settled.all()
    assert np.linalg.norm(m.y - ref.tip, axis=1).max() < 1e-3
    rows = [json.loads(x) for x in (tmp_path / "measurements.jsonl").read_text().splitlines()]
    assert len(rows) == 4 and np.allclose([r["u"] for r in rows], u)
    io = [json.loads(x) for x in (tmp_path / "io.jsonl").read_text().splitlines()]
    kinds = {x["kind"] for x in io}
    assert {"cmd", "pose", "vent"} <= kinds
    cmds = np.array([x["p"] for x in io if x["kind"] == "cmd"])
    steps = np.abs(np.diff(cmds, axis=0)).max(1)
    not_vent = np.any(cmds[1:] != 0, axis=1)  # vents jump to 0; everything else is ramped
    assert steps[not_vent].max() <= cfg.slew_mpa_per_s / cfg.keepalive_hz + 1e-4
    assert np.all(cmds[-1] == 0)  # closed -> vented


def test_bad_inputs_are_refused_before_anything_moves(emulated, cfg):
    _, dom, _ = emulated
    with HardwareRobot(cfg, armed=True, domain=dom, handle_signals=False) as r:
        sent = r.sent
        u = np.full((2, 40), 0.4)
        u[1, 3] = np.nan
        with pytest.raises(ValueError, match=r"\(1, 3\)"):
            r.measure(u)
        with pytest.raises(ValueError, match="outside"):
            r.measure(np.full((1, 40), 0.05))  # below every layer's minimum
        with pytest.raises(ValueError, match="shape"):
            r.measure(np.full((1, 39), 0.4))
        time.sleep(0.1)
        assert np.all(np.abs(r._target) == 0)  # no target was ever set
        assert r.sent >= sent  # only keep-alives of zero were sent


def test_unarmed_sends_nothing(cfg):
    dom = _domain()
    tap = CommandTap(cfg, dom)
    r = HardwareRobot(cfg, armed=False, domain=dom, handle_signals=False)
    time.sleep(0.5)
    with pytest.raises(HardwareError, match="not armed") as e:
        r.measure(np.full((1, 40), 0.4))
    assert not e.value.vented and "vented" not in str(e.value)  # nothing went out, so nothing was vented
    r.close()
    time.sleep(0.3)
    assert r.sent == 0 and tap.poll() == []


def test_poses_held_by_the_middleware_are_not_stale(emulated, cfg, monkeypatch):
    """The pose thread stood still (as in a long garbage collection) while the motion capture streamed:
    the stale check takes what the reader holds instead of venting; with nothing there it vents."""
    _, dom, _ = emulated
    monkeypatch.setattr(HardwareRobot, "_pose_loop", lambda self: None)  # no pose thread
    with HardwareRobot(cfg, armed=False, domain=dom, handle_signals=False) as r:
        _wait_until(lambda: r._reader.read(N=1) != [], 30, "the emulator's poses reach the reader")
        assert r._last_pose_t is None
        r._stale_check(time.monotonic() - 5 * cfg.stale_pose_s)  # would have raised: 5 limits, no pose taken
        assert r._last_pose_t is not None and len(r._poses) > 0
    lone = _domain()  # no emulator on this domain: nothing to take, so it vents and raises
    with HardwareRobot(cfg, armed=False, domain=lone if lone != dom else dom + 1, handle_signals=False) as r:
        with pytest.raises(HardwareError, match="no pose.*; vented$") as e:
            r._stale_check(time.monotonic() - 5 * cfg.stale_pose_s)
        assert e.value.vented


def test_valve_box_down_raises_and_records_nothing(cfg, settler, tmp_path):
    """Motion capture up, valve box down (no pressure feedback): the point is not taken as the rest pose; the
    adapter vents and raises, and measurements.jsonl, which a resume would reuse, gets no row."""
    dom = _domain()
    em = Emulator(cfg, domain=dom, settler=settler)
    em.feedback = False
    em.start()
    try:
        c = hwc.load(None, **{**FAST, "feedback_timeout_s": 1.0})
        with HardwareRobot(c, armed=True, log_dir=tmp_path, domain=dom, handle_signals=False) as r:
            t0 = time.monotonic()
            with pytest.raises(HardwareError, match="valves do not follow.*no pressure feedback.*; vented$") as e:
                r.measure(np.full((1, 40), 0.4))
            assert time.monotonic() - t0 < 10 and np.all(r._target == 0) and e.value.vented
        assert (tmp_path / "measurements.jsonl").read_text() == ""
    finally:
        em.stop()


def test_nan_and_stale_stamped_poses_are_no_pose(cfg, tmp_path):
    """A motion capture that streams NaN, or poses whose own stamps are old (a replay, a frozen stream), is
    silent as far as the adapter goes: it vents and raises "no pose"; a fresh finite pose is taken."""
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.topic import Topic

    dom = _domain()
    dp = DomainParticipant(dom)
    w = DataWriter(dp, Topic(dp, msgs.ros_topic(cfg.pose_topic), msgs.PoseStamped), qos=msgs.qos_pose())
    with HardwareRobot(cfg, armed=False, log_dir=tmp_path, domain=dom, handle_signals=False) as r:
        for pos, now in (((np.nan, 0.0, 1.2), None), ((0.0, 0.0, 1.2), time.time() - 10 * cfg.stale_pose_s)):
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.0:
                w.write(msgs.pose_stamped(pos, now=now))
                time.sleep(0.01)
            assert r._last_pose_t is None and len(r._poses) == 0
            with pytest.raises(HardwareError, match="no pose"):
                r._stale_check(time.monotonic() - 5 * cfg.stale_pose_s)
        def taken():
            w.write(msgs.pose_stamped((0.0, 0.0, 1.2)))
            return r._last_pose_t is not None

        _wait_until(taken, 5, "a fresh finite pose taken", every_s=0.01)
    reasons = {json.loads(x).get("reason", "")[:5] for x in (tmp_path / "io.jsonl").read_text().splitlines()}
    assert {"not f", "stamp"} <= reasons


def test_measured_points_are_reused_only_under_the_same_config(cfg, tmp_path):
    """measurements.jsonl is keyed by the configuration as well as u: a point measured with another frame
    (or limits, topics, settle detection) is measured again, not reused."""
    u = [0.4] * 40
    row = {"u": u, "y": [0.0, 0.0, 1.2], "settled": True, "spread": 0.0, "drift": 0.0, "seconds": 1.0, "time": 0.0}
    other = hwc.load(None, **{**FAST, "tip_offset": np.array([0.0, 0.05, 0.0])})
    assert other.digest() != cfg.digest()
    (tmp_path / "measurements.jsonl").write_text("\n".join(json.dumps({**row, "config": c}) for c in
                                                         (other.digest(), None)) + "\n")
    with HardwareRobot(cfg, armed=False, log_dir=tmp_path, domain=_domain(), handle_signals=False) as r:
        assert r._cache == {}
    (tmp_path / "measurements.jsonl").write_text(json.dumps({**row, "config": cfg.digest()}) + "\n")
    with HardwareRobot(cfg, armed=False, log_dir=tmp_path, domain=_domain(), handle_signals=False) as r:
        assert len(r._cache) == 1


_EMU = "from tensegrax import cli; cli.main(['emulate', '--hw-config', {toml!r}, '--domain', '{dom}', '--log', {log!r}])"


def test_emulator_killed_mid_point_raises_within_2s_and_vents(cfg, fast_toml, tmp_path):
    dom = _domain()
    emu = subprocess.Popen([sys.executable, "-c", _EMU.format(toml=str(fast_toml), dom=dom, log=str(tmp_path / "e"))],
                           env=ENV)
    try:
        tap = CommandTap(cfg, dom)
        with HardwareRobot(hwc.load(fast_toml, max_wait_s=30.0, spread_m=1e-9), armed=True, domain=dom,
                           handle_signals=False) as r:
            _wait_until(lambda: r._last_pose_t is not None, 60, "the emulator up and streaming", proc=emu)
            import threading

            threading.Timer(0.5, emu.kill).start()  # kill it while the (never settling) point is measured
            t_kill = time.time() + 0.5
            with pytest.raises(HardwareError, match="no pose"):
                r.measure(np.full((1, 40), 0.45))
            assert time.time() - t_kill < 2.0
            got = tap.poll()
            assert np.all(got[-1] == 0) and any(np.any(g > 0) for g in got)  # it was pressurised, then vented
    finally:
        emu.kill()
        emu.wait()


_CLIENT = r"""
import os, sys, numpy as np
from tensegrax.hw import config as hwc
from tensegrax.hw.robot import HardwareRobot
r = HardwareRobot(hwc.load(sys.argv[1], max_wait_s=60.0, spread_m=1e-9), armed=True, domain=int(sys.argv[2]))
print("armed", flush=True)
r.measure(np.full((1, 40), 0.45))  # never settles (spread 1e-9 m): runs until a signal
"""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_to_client_vents(emulated, cfg, fast_toml, sig):
    _, dom, _ = emulated
    tap = CommandTap(cfg, dom)
    p = subprocess.Popen([sys.executable, "-c", _CLIENT, str(fast_toml), str(dom)], env=ENV,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_until(lambda: any(np.any(g > 0.4) for g in tap.poll()), 60, "the client pressurised", proc=p)
    p.send_signal(sig)
    _, err = p.communicate(timeout=10)
    assert p.returncode != 0
    time.sleep(0.2)
    got = tap.poll()
    assert np.all(got[-1] == 0), got[-1]
    assert ("KeyboardInterrupt" in err) if sig == signal.SIGINT else True


def test_emulator_watchdog_vents_when_client_is_killed(emulated, cfg, fast_toml, monkeypatch):
    em, dom, log = emulated
    # A slow log write: the event must be in the log by the time `vented` shows (a CI run once read
    # the log between the flag and the write)
    write = em.event
    monkeypatch.setattr(em, "event", lambda kind, **kw: (time.sleep(0.1 if kind == "watchdog_vent" else 0.0),
                                                         write(kind, **kw)))
    assert em.vented  # the fixture left it so: what it logs from here is this test's client's
    n0 = len(log.read_text().splitlines())
    events = lambda: [json.loads(x)["event"] for x in log.read_text().splitlines()[n0:]]
    p = subprocess.Popen([sys.executable, "-c", _CLIENT, str(fast_toml), str(dom)], env=ENV,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_until(lambda: not em.vented and "pressurised" in events(), 60, "the client pressurised", proc=p)
    p.kill()  # no vent from the client: only the box's watchdog can
    p.wait()
    _wait_until(lambda: em.vented, cfg.watchdog_s + 1.0, "the watchdog's vent", every_s=0.02)
    assert "watchdog_vent" in events() and np.all(em.p_cmd == 0)


@pytest.mark.slow
def test_active_learning_on_the_emulator_survives_a_kill(tmp_path):
    # The emulator runs as `tensegrax emulate` in its own process, as beside the rig (inside this test
    # process, whose heap holds every earlier test's JAX objects, a full garbage collection stopped its
    # pose thread). Its poses and pressure feedback come from its physics loop, which shares the 2 cores
    # with the learner's compiles: a slow settle there silences both, where a real motion capture and
    # valve box run on their own machines. This test is of kill-and-resume, so every time limit that
    # loop's pace decides is generous here: the stale pose, the valves' feedback and the wait for a
    # settled point. The limits themselves are tested above (the emulator-killed and valve-box-down tests).
    fast_toml = tmp_path / "fast_patient.toml"
    fast_toml.write_text(FAST_TOML.replace("stale_pose_s = 1.0", "stale_pose_s = 30.0")
                         .replace("feedback_timeout_s = 3.0", "feedback_timeout_s = 30.0")
                         .replace("max_wait_s = 3.0", "max_wait_s = 30.0"))
    c = hwc.load(fast_toml)
    assert (c.stale_pose_s, c.feedback_timeout_s, c.max_wait_s) == (30.0, 30.0, 30.0)
    dom = _domain()
    emu = subprocess.Popen([sys.executable, "-c", _EMU.format(toml=str(fast_toml), dom=dom, log=str(tmp_path / "e"))],
                           env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert json.loads(emu.stdout.readline())["emulating"], emu.communicate()
        _active_learning_survives_a_kill(dom, fast_toml, tmp_path)
    finally:
        emu.terminate()
        emu.wait(timeout=10)


def _active_learning_survives_a_kill(dom, fast_toml, tmp_path):
    out = tmp_path / "al"
    args = [sys.executable, "-m", "tensegrax.cli", "active-learn", "--robot", "hardware", "--arm",
            "--hw-config", str(fast_toml), "--domain", str(dom), "--n-initial", "24", "--rounds", "2",
            "--new-per-round", "8", "--quiet", "--out", str(out)]
    env = dict(ENV, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "xla"), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    p = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    meas = out / "hardware" / "measurements.jsonl"
    _wait_until(lambda: meas.exists() and len(meas.read_text().splitlines()) >= 10, 300, "10 points measured",
                proc=p)
    p.kill()
    p.wait()
    before = [json.loads(x)["u"] for x in meas.read_text().splitlines() if x.strip()]
    r = subprocess.run(args, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["rounds"] == 2 and summary["adopted"] > 0
    rows = [json.loads(x) for x in meas.read_text().splitlines() if x.strip()]
    us = np.array([x["u"] for x in rows])
    assert len(np.unique(us.round(9), axis=0)) == len(us)  # nothing measured twice
    np.testing.assert_array_equal(us[: len(before)], np.array(before))  # the killed run's points kept
    d0 = np.load(out / "initial.npz")
    assert d0["settled"].all() and np.allclose(d0["u"], us[:24])
    assert (out / "final.npz").exists()
