"""HardwareRobot: the tower over ROS 2's DDS wire format, behind the simulator's ``measure`` interface.

Safety, in the order things happen:

* nothing is sent unless ``armed=True`` (``measure`` raises, the keep-alive stays silent);
* on start, at exit (``close``, ``atexit``), on any exception inside ``measure``, and on SIGINT /
  SIGTERM the adapter vents: all 40 pressures to 0 at once, sent reliably;
* commands are checked before anything moves: shape, NaN/inf, per-channel limits from the config
  (refused, or clipped only when the config says ``clip = true``);
* every channel is ramped at ``slew_mpa_per_s`` from the current command to the target; the current
  command is re-sent at ``keepalive_hz`` (the valve box vents by itself when that stops);
* no pose for ``stale_pose_s``: vent and raise :class:`HardwareError`; a pose counts only if it is finite and
  its own header stamp is no older than ``stale_pose_s`` either (a replayed or frozen stream is no pose);
* a point counts only once the valve box's pressure feedback (``feedback_topic``) matches the command within
  ``feedback_tol_mpa``; valves that have not followed ``feedback_timeout_s`` after the ramp (box down,
  hose off, supply empty): vent and raise, so a rest pose is never recorded as the pose of a command;
* a point whose pose does not settle (spread AND drift inside a window) within ``max_wait_s`` comes back
  NaN with ``settled`` False, never silently;
* every command and pose goes to ``io.jsonl`` and every measured point to ``measurements.jsonl`` as it
  arrives (with ``log_dir``); points already in ``measurements.jsonl`` under the same configuration
  (``HardwareConfig.digest``) are not measured again, so an interrupted run resumes without repeating the
  robot's work.
"""
from __future__ import annotations

import atexit
import collections
import json
import pathlib
import signal
import threading
import time

import numpy as np

from ..robot import Measurement
from ..sim.common import validate_pressures
from . import msgs
from .config import HardwareConfig, load


class HardwareError(RuntimeError):
    """The robot cannot go on: no pose, valves that do not follow, not armed, adapter closed.

    ``vented``: the adapter vented every cylinder before raising (it does whenever a command had gone out);
    the message then ends in "; vented"."""

    def __init__(self, message: str, vented: bool = False):
        super().__init__(message + ("; vented" if vented else ""))
        self.vented = vented


def _key(p) -> str:
    return np.asarray(p, np.float64).round(9).tobytes().hex()


class HardwareRobot:
    """The tower through a ROS 2-compatible valve box and motion capture.

    Args:
      config: :class:`HardwareConfig` (default: the packaged ``default.toml``).
      armed: without it nothing is ever sent.
      log_dir: where ``io.jsonl`` and ``measurements.jsonl`` go (None: no logs, no resume).
      domain: DDS domain (default: config, then ``ROS_DOMAIN_ID``, then 0).
    """

    def __init__(self, config: HardwareConfig | None = None, armed: bool = False, log_dir=None,
                 domain: int | None = None, handle_signals: bool = True):
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        self.cfg = c = config or load()
        self.bounds = (c.p_min.copy(), c.p_max.copy())
        self.armed = bool(armed)
        self.domain = msgs.domain_id(domain if domain is not None else c.domain_id)
        self._dp = DomainParticipant(self.domain)
        self._writer = DataWriter(self._dp, Topic(self._dp, msgs.ros_topic(c.command_topic), msgs.Float64MultiArray),
                                  qos=msgs.qos_command())
        self._reader = DataReader(self._dp, Topic(self._dp, msgs.ros_topic(c.pose_topic), msgs.PoseStamped),
                                  qos=msgs.qos_pose())
        self._fb_reader = DataReader(self._dp, Topic(self._dp, msgs.ros_topic(c.feedback_topic), msgs.Float64MultiArray),
                                     qos=msgs.qos_pose())
        self._feedback: tuple[float, np.ndarray] | None = None  # (receipt time, 40 measured pressures)
        self._digest = c.digest()
        self._lock = threading.RLock()
        self._io_lock = threading.Lock()
        self._take_lock = threading.Lock()  # the pose thread and _stale_check both take from the reader
        self._current = np.zeros(40)
        self._target = np.zeros(40)
        self._poses = collections.deque(maxlen=20000)  # (receipt time, tip in base frame)
        self._last_pose_t: float | None = None
        self._stop = threading.Event()
        self._closed = False
        self.sent = 0  # commands published (tests: unarmed sends nothing)
        self._io = self._meas = None
        self._cache: dict[str, dict] = {}
        if log_dir is not None:
            d = pathlib.Path(log_dir)
            d.mkdir(parents=True, exist_ok=True)
            mp = d / "measurements.jsonl"
            if mp.exists():
                for ln in mp.read_text().splitlines():
                    try:
                        r = json.loads(ln)
                    except json.JSONDecodeError:  # a line cut by a kill
                        continue
                    if r.get("config") == self._digest:  # points of another setup are measured again
                        self._cache[_key(r["u"])] = r
            self._io = (d / "io.jsonl").open("a")
            self._meas = mp.open("a")
        self._threads = [threading.Thread(target=self._keepalive, daemon=True, name="tensegrax-keepalive"),
                         threading.Thread(target=self._pose_loop, daemon=True, name="tensegrax-pose")]
        for t in self._threads:
            t.start()
        self._prev_handlers = {}
        if handle_signals and threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._prev_handlers[s] = signal.signal(s, self._on_signal)
        atexit.register(self.close)
        self.vent("start")

    # ------------------------------------------------------------------ io
    def _logio(self, kind, **kw):
        if self._io is not None:
            line = json.dumps({"t": round(time.time(), 4), "kind": kind, **kw}) + "\n"
            with self._io_lock:  # written from the keep-alive, pose and caller threads
                if not self._io.closed:
                    self._io.write(line)

    def _flush_io(self):
        with self._io_lock:
            if self._io is not None and not self._io.closed:
                self._io.flush()

    def _publish(self, p):
        if not self.armed:
            return
        self._writer.write(msgs.pressure_command(p))
        self.sent += 1
        self._logio("cmd", p=np.round(p, 5).tolist())

    def vent(self, reason: str = ""):
        """All pressures to zero now (no ramp), sent reliably; the keep-alive then holds zero."""
        with self._lock:
            self._current[:] = 0.0
            self._target[:] = 0.0
            if self.armed and not self._closed:
                self._publish(self._current)
                try:
                    from cyclonedds.util import duration

                    self._writer.wait_for_acks(duration(milliseconds=200))
                except Exception:  # noqa: BLE001 - no reader matched yet: nothing to wait for
                    pass
            self._logio("vent", reason=reason)
            self._flush_io()

    def _on_signal(self, signum, frame):
        self.vent(f"signal {signum}")
        prev = self._prev_handlers.get(signum)
        if callable(prev):
            prev(signum, frame)
        elif signum == signal.SIGINT:
            raise KeyboardInterrupt
        else:
            raise SystemExit(128 + signum)

    def close(self):
        """Vent, stop the threads, flush the logs, restore signal handlers. Idempotent."""
        if self._closed:
            return
        self.vent("close")
        self._closed = True
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        for s, h in self._prev_handlers.items():
            try:
                signal.signal(s, h)
            except (ValueError, TypeError):
                pass
        with self._io_lock:
            for f in (self._io, self._meas):
                if f is not None:
                    f.close()
        try:
            atexit.unregister(self.close)
        except Exception:  # noqa: BLE001
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ threads
    def _keepalive(self):
        dt = 1.0 / self.cfg.keepalive_hz
        step = self.cfg.slew_mpa_per_s * dt
        while not self._stop.wait(dt):
            with self._lock:
                if self._closed:
                    return
                self._current += np.clip(self._target - self._current, -step, step)
                self._publish(self._current)

    def _take_poses(self) -> int:
        """Move the poses the middleware holds into ``_poses`` (stamped with the time taken). Returns how many."""
        with self._take_lock:
            got = self._reader.take(N=256)
            now = time.monotonic()
            got = [m for m in got if isinstance(m, msgs.PoseStamped)]  # drop InvalidSample (writer gone)
            fresh = 0
            for m in got:
                p, q = m.pose.position, m.pose.orientation
                tip = self.cfg.to_base((p.x, p.y, p.z), (q.x, q.y, q.z, q.w))
                age = time.time() - (m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec)
                if not np.all(np.isfinite(tip)):
                    self._logio("bad_pose", reason="not finite")
                    continue
                if abs(age) > self.cfg.stale_pose_s:
                    self._logio("bad_pose", reason=f"stamp {age:.3f} s old")
                    continue
                self._poses.append((now, tip))
                self._last_pose_t = now
                fresh += 1
                self._logio("pose", p=np.round(tip, 6).tolist())
            for m in self._fb_reader.take(N=64):
                if isinstance(m, msgs.Float64MultiArray) and len(m.data) == 40:
                    self._feedback = (now, np.asarray(m.data, float))
        return fresh

    def _pose_loop(self):
        while not self._stop.is_set():
            if not self._take_poses():
                time.sleep(0.002)

    # ------------------------------------------------------------------ measuring
    def _stale_check(self, since: float):
        """Raise (after venting) when no pose arrived for stale_pose_s (counting from ``since`` if none yet)."""
        last = since if self._last_pose_t is None else self._last_pose_t
        if time.monotonic() - last > self.cfg.stale_pose_s:
            # Poses may be waiting in the middleware, which receives on its own native threads, while
            # this process's Python stood still (a full garbage collection over a large JAX heap, a
            # compile holding the GIL): then the pose thread is merely late, and only an empty reader
            # means the motion capture is silent.
            if self._take_poses():
                return
            self.vent("stale pose")
            raise HardwareError(f"no pose on {msgs.ros_topic(self.cfg.pose_topic)} for more than "
                                f"{self.cfg.stale_pose_s:.1f} s (motion capture or robot down?)", vented=True)

    def _valves_follow(self, p: np.ndarray, since: float) -> bool:
        """Whether feedback received after ``since`` has every pressure within feedback_tol_mpa of p; vents and
        raises once feedback_timeout_s has passed since ``since`` without it."""
        fb = self._feedback
        if fb is not None and fb[0] >= since and np.all(np.abs(fb[1] - p) <= self.cfg.feedback_tol_mpa):
            return True
        if time.monotonic() - since > self.cfg.feedback_timeout_s:
            self.vent("valves do not follow")
            topic = msgs.ros_topic(self.cfg.feedback_topic)
            seen = ("no pressure feedback on " + topic if fb is None or fb[0] < since else
                    f"the pressures on {topic} are {np.abs(fb[1] - p).max():.3f} MPa off the command")
            raise HardwareError(f"the valves do not follow the command {self.cfg.feedback_timeout_s:.1f} s after "
                                f"the ramp: {seen} (valve box, air supply or hoses down?)", vented=True)
        return False

    def _measure_one(self, p: np.ndarray) -> dict:
        c = self.cfg
        t_start = time.monotonic()
        with self._lock:
            self._target[:] = p
        while True:  # ramp
            with self._lock:
                done = np.allclose(self._current, self._target, atol=1e-12)
            if done:
                break
            self._stale_check(t_start)
            time.sleep(0.002)
        t_ramp = t_follow = time.monotonic()
        followed = False
        while True:
            now = time.monotonic()
            self._stale_check(t_start)
            elapsed = now - t_ramp
            if not followed and self._valves_follow(p, t_ramp):  # the window opens once the valves follow
                followed, t_follow = True, now
            win = np.array([x for (t, x) in list(self._poses) if t >= max(now - c.window_s, t_follow)])
            if followed and elapsed >= max(c.min_wait_s, c.window_s) and len(win) >= 5:
                mean = win.mean(0)
                spread = float(np.linalg.norm(win - mean, axis=1).max())
                h = len(win) // 2
                drift = float(np.linalg.norm(win[h:].mean(0) - win[:h].mean(0)))
                if spread < c.spread_m and drift < c.drift_m:
                    return {"y": mean.tolist(), "settled": True, "spread": spread, "drift": drift,
                            "seconds": now - t_start}
            if elapsed > c.max_wait_s:
                return {"y": [float("nan")] * 3, "settled": False, "spread": float("nan"), "drift": float("nan"),
                        "seconds": now - t_start}
            time.sleep(0.005)

    def measure(self, u) -> Measurement:
        """Measure pressures u [N, 40] MPa one by one. Returns y [N, 3] m (NaN where not settled), settled [N]."""
        if not self.armed:
            raise HardwareError("the robot is not armed: nothing is sent (pass armed=True / --arm)")
        if self._closed:
            raise HardwareError("the robot adapter is closed")
        u = validate_pressures(u, self.cfg.p_min, self.cfg.p_max, clip=self.cfg.clip)
        rows = []
        try:
            for p in u:
                r = self._cache.get(_key(p))
                if r is None:
                    r = {"u": p.tolist(), **self._measure_one(p), "time": time.time(), "config": self._digest}
                    if self._meas is not None:
                        self._meas.write(json.dumps(r) + "\n")
                        self._meas.flush()
                    self._cache[_key(p)] = r
                    cached = False
                else:
                    cached = True
                rows.append({**r, "cached": cached})
        except BaseException:
            self.vent("exception in measure")
            raise
        finally:
            self._flush_io()
        y = np.array([r["y"] for r in rows], float)
        ok = np.array([r["settled"] for r in rows], bool)
        info = {k: np.array([r[k] for r in rows]) for k in ("spread", "drift", "seconds", "cached")}
        return Measurement(y=np.where(ok[:, None], y, np.nan), settled=ok, info=info)
