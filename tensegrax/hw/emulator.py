"""The robot emulator: the simulator behind the hardware's DDS topics (``tensegrax emulate``).

It plays the valve box and the motion capture: takes pressure commands (Float64MultiArray), lags
them by a first-order valve response (``pressure_tau_s``), settles the simulated tower at the
lagged pressures (C MuJoCo, warm-started from the last equilibrium), and
publishes the tip as the mocap rigid body's PoseStamped in the mocap frame (the config's inverse
transform, so the adapter's transform recovers it) with Gaussian noise, and the lagged pressures on the
valve box's feedback topic, at ``pose_hz``. Like the
real box it has a watchdog: when no command arrives for ``watchdog_s`` it vents (all pressures 0).
Events (first command, vents, watchdog, bad commands) go to a JSONL log.

The tip between two equilibria is the equilibrium of the lagged pressures (quasi-static): the sway
dynamics are not emulated, the valve lag is.
"""
from __future__ import annotations

import json
import threading
import time

import numpy as np

from . import msgs
from .config import HardwareConfig, load


class Emulator:
    def __init__(self, config: HardwareConfig | None = None, domain: int | None = None, log_path=None,
                 seed: int = 0, settler=None):
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        from ..sim.mujoco_c import MujocoSettler

        self.cfg = c = config or load()
        self.domain = msgs.domain_id(domain if domain is not None else c.domain_id)
        self.settler = settler or MujocoSettler(nthread=1)
        self._dp = DomainParticipant(self.domain)
        self._reader = DataReader(self._dp, Topic(self._dp, msgs.ros_topic(c.command_topic), msgs.Float64MultiArray),
                                  qos=msgs.qos_command())
        self._writer = DataWriter(self._dp, Topic(self._dp, msgs.ros_topic(c.pose_topic), msgs.PoseStamped),
                                  qos=msgs.qos_pose())
        self._fb_writer = DataWriter(self._dp, Topic(self._dp, msgs.ros_topic(c.feedback_topic), msgs.Float64MultiArray),
                                     qos=msgs.qos_pose())
        self.feedback = True  # publish the valves' pressures (tests turn it off: a valve box without feedback)
        self._rng = np.random.default_rng(seed)
        self._log = open(log_path, "a") if log_path else None
        self.p_cmd = np.zeros(40)
        self.p_act = np.zeros(40)
        self.vented = True
        self._last_cmd: float | None = None
        eq, q = self.settler.settle(np.zeros((1, 40)), return_qpos=True)
        self._tip = np.asarray(eq.tip[0]) if eq.converged[0] else self._mid_tip()
        self._q = q[0] if eq.converged[0] else None
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._loop, daemon=True, name="emu-loop")]

    def _mid_tip(self):
        lo, hi = self.settler.ctrl_lo, self.settler.ctrl_hi
        return np.asarray(self.settler.settle((0.5 * (lo + hi))[None]).tip[0])

    def event(self, kind: str, **kw):
        row = {"t": round(time.time(), 4), "event": kind, **kw}
        if self._log is not None:
            self._log.write(json.dumps(row) + "\n")
            self._log.flush()

    def _set_vented(self, vented: bool, kind: str, **kw):
        """Log the event, then flip ``vented``: whoever sees the flag finds the event in the log."""
        self.event(kind, **kw)
        self.vented = vented

    def start(self):
        for t in self._threads:
            t.start()
        self.event("start", domain=self.domain)
        return self

    def stop(self):
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self.event("stop")
        if self._log is not None:
            self._log.close()
            self._log = None

    def _loop(self):
        """Commands in, watchdog, valve lag, physics, pose out: one loop, so every published pose is the
        equilibrium of the pressures at that moment (when a settle takes longer than 1/pose_hz the pose
        rate drops, like a motion capture dropping frames, instead of publishing a stale tip)."""
        c = self.cfg
        period = 1.0 / c.pose_hz
        t_prev = time.monotonic()
        last = None
        while not self._stop.is_set():
            t_loop = time.monotonic()
            for m in self._reader.take(N=256):
                if not isinstance(m, msgs.Float64MultiArray):  # e.g. a writer went away (InvalidSample)
                    continue
                p = np.asarray(m.data, float)
                if p.shape != (40,) or not np.all(np.isfinite(p)):
                    self.event("bad_command", n=int(p.size))
                    continue
                p = np.clip(p, self.settler.ctrl_lo, self.settler.ctrl_hi)
                if self._last_cmd is None:
                    self.event("first_command")
                if self.vented and np.any(p > 0):
                    self._set_vented(False, "pressurised")
                if not np.any(p > 0) and not self.vented:
                    self._set_vented(True, "vent_command")
                self.p_cmd, self._last_cmd = p, t_loop
            if self._last_cmd is not None and t_loop - self._last_cmd > c.watchdog_s and np.any(self.p_cmd > 0):
                self.p_cmd = np.zeros(40)
                self._set_vented(True, "watchdog_vent", silent_s=round(t_loop - self._last_cmd, 3))
            a = 1.0 - np.exp(-(t_loop - t_prev) / c.pressure_tau_s)
            t_prev = t_loop
            self.p_act = self.p_act + a * (self.p_cmd - self.p_act)
            if last is None or np.max(np.abs(self.p_act - last)) >= 1e-5:
                eq, q = self.settler.settle(self.p_act[None], clip=True, qpos0=self._q, return_qpos=True)
                if not eq.converged[0] and self._q is not None:  # warm start failed: from the reference pose
                    eq, q = self.settler.settle(self.p_act[None], clip=True, return_qpos=True)
                if eq.converged[0]:
                    self._tip, self._q = np.asarray(eq.tip[0]), q[0]
                else:
                    self.event("physics_not_converged", residual=float(eq.residual[0]))
                last = self.p_act.copy()
            pos = c.to_mocap(self._tip) + self._rng.normal(0.0, c.noise_m, 3)
            self._writer.write(msgs.pose_stamped(pos, frame_id="mocap"))
            if self.feedback:
                self._fb_writer.write(msgs.pressure_command(self.p_act))
            self._stop.wait(max(0.0, t_loop + period - time.monotonic()))

    def run_forever(self):
        """Serve until SIGINT / SIGTERM."""
        import signal

        def stop(signum, frame):
            self._stop.set()

        signal.signal(signal.SIGINT, stop)
        signal.signal(signal.SIGTERM, stop)
        self.start()
        while not self._stop.wait(0.2):
            pass
        self.stop()
