"""Hardware configuration (TOML): topics, frame transform, tip offset, safety limits, settle detection."""
from __future__ import annotations

import dataclasses
import pathlib
import tomllib

import numpy as np

from ..checks import is_number

DEFAULT = pathlib.Path(__file__).with_name("default.toml")


@dataclasses.dataclass(frozen=True)
class HardwareConfig:
    command_topic: str
    pose_topic: str
    feedback_topic: str
    frame_id: str
    domain_id: int | None
    p_min: np.ndarray  # [40] MPa
    p_max: np.ndarray  # [40] MPa
    clip: bool
    slew_mpa_per_s: float
    keepalive_hz: float
    stale_pose_s: float
    feedback_tol_mpa: float
    feedback_timeout_s: float
    window_s: float
    spread_m: float
    drift_m: float
    min_wait_s: float
    max_wait_s: float
    rotation: np.ndarray  # [3, 3] mocap -> base
    translation: np.ndarray  # [3] m
    tip_offset: np.ndarray  # [3] m, rigid-body frame
    pressure_tau_s: float
    noise_m: float
    pose_hz: float
    watchdog_s: float

    def digest(self) -> str:
        """What a measurement depends on (topics, frame, tip offset, limits, settle detection): the key under
        which measured points are kept, so a point measured with another setup is measured again."""
        import hashlib

        keep = ("command_topic", "pose_topic", "feedback_topic", "frame_id", "p_min", "p_max", "clip", "window_s",
                "spread_m", "drift_m", "min_wait_s", "max_wait_s", "rotation", "translation", "tip_offset",
                "feedback_tol_mpa")
        def text(v):
            return str(v) if isinstance(v, str) else str(np.asarray(v, float).round(12).tolist())

        parts = [f"{k}={text(getattr(self, k))}" for k in keep]
        return hashlib.sha256(";".join(parts).encode()).hexdigest()[:16]

    def to_base(self, p_mocap, q_xyzw) -> np.ndarray:
        """Tip [3] m in the robot base frame from a mocap rigid-body pose."""
        return self.rotation @ (np.asarray(p_mocap, float) + quat_rotate(q_xyzw, self.tip_offset)) + self.translation

    def to_mocap(self, tip_base) -> np.ndarray:
        """Inverse of :meth:`to_base` for an identity body orientation (the emulator's pose)."""
        return self.rotation.T @ (np.asarray(tip_base, float) - self.translation) - self.tip_offset


def quat_rotate(q_xyzw, v) -> np.ndarray:
    x, y, z, w = (float(c) for c in q_xyzw)
    u = np.array([x, y, z])
    v = np.asarray(v, float)
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


#: the config's plain numbers, by table
_NUMBERS = {"safety": ("slew_mpa_per_s", "keepalive_hz", "stale_pose_s", "feedback_tol_mpa", "feedback_timeout_s"),
            "settle": ("window_s", "spread_m", "drift_m", "min_wait_s", "max_wait_s"),
            "emulator": ("pressure_tau_s", "noise_m", "pose_hz", "watchdog_s")}
_KINDS = {float: "a number", int: "an integer", str: "a string", bool: "true or false", np.ndarray: "numbers"}


def load(path=None, **overrides) -> HardwareConfig:
    """Read a TOML config (default: the packaged ``default.toml``); keyword overrides win (flat names)."""
    path = pathlib.Path(path) if path is not None else DEFAULT
    if not path.exists():
        raise FileNotFoundError(f"hardware config {path} does not exist")
    try:
        with path.open("rb") as f:
            c = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"hardware config {path} is not valid TOML: {e}") from None
    except UnicodeDecodeError:
        raise ValueError(f"hardware config {path} is not valid TOML: not UTF-8 text") from None

    def sec(name):
        if not isinstance(c.get(name), dict):
            raise ValueError(f"hardware config {path} lacks the table [{name}]")
        return c[name]

    def get(name, key, kind=float, default=KeyError):
        t = sec(name)
        if key not in t:
            if default is KeyError:
                raise ValueError(f"hardware config {path} lacks {name}.{key}")
            return default
        v = t[key]
        if kind is np.ndarray:
            try:
                return np.asarray(v, float)
            except (TypeError, ValueError):
                pass
        elif isinstance(v, (int, float) if kind is float else kind) and (kind is bool or not isinstance(v, bool)):
            return float(v) if kind is float else v
        raise ValueError(f"hardware config {path}: {name}.{key} must be {_KINDS[kind]}; got {v!r}")

    arr = np.ndarray
    lo, hi = (np.repeat(get("safety", k, arr), 8) for k in ("layer_min", "layer_max"))
    kw = dict(command_topic=get("dds", "command_topic", str), pose_topic=get("dds", "pose_topic", str),
              feedback_topic=get("dds", "feedback_topic", str), frame_id=get("dds", "frame_id", str, "base"),
              domain_id=get("dds", "domain_id", int, None), p_min=lo, p_max=hi,
              clip=get("safety", "clip", bool, False),
              rotation=get("frame", "rotation", arr), translation=get("frame", "translation", arr),
              tip_offset=get("frame", "tip_offset", arr))
    for name, keys in _NUMBERS.items():
        kw.update({k: get(name, k) for k in keys})
    kw.update(overrides)
    cfg = HardwareConfig(**kw)
    _check(cfg, path)
    return cfg


#: The valves' range [MPa]: no limit may lie above it (the paper's proportional valves, 0-0.6 MPa).
VALVE_MAX_MPA = 0.6


def _check(c: HardwareConfig, path):
    """Every problem of a config in one ValueError: a limit that is NaN, infinite or beyond the valves would
    otherwise pass ``np.clip`` as NaN pressures or as commands the valves cannot follow."""
    problems = []
    lo, hi = np.asarray(c.p_min, float), np.asarray(c.p_max, float)
    if lo.shape != (40,) or hi.shape != (40,):
        problems.append("pressure limits must be 5 layers (layer_min, layer_max)")
    elif not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        problems.append("pressure limits must be finite numbers (MPa)")
    elif np.any(lo > hi) or np.any(lo < 0) or np.any(hi > VALVE_MAX_MPA):
        problems.append(f"pressure limits must satisfy 0 <= layer_min <= layer_max <= {VALVE_MAX_MPA} MPa (the valves)")
    R = np.asarray(c.rotation, float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) \
            or np.linalg.det(R) < 0:
        problems.append("frame.rotation must be a proper 3x3 rotation")
    for k in ("translation", "tip_offset"):
        v = np.asarray(getattr(c, k), float)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            problems.append(f"frame.{k} must be three finite numbers (m)")
    for k in ("slew_mpa_per_s", "keepalive_hz", "stale_pose_s", "feedback_tol_mpa", "feedback_timeout_s", "window_s",
              "spread_m", "drift_m", "max_wait_s",
              "pressure_tau_s", "pose_hz", "watchdog_s"):
        v = getattr(c, k)
        if not is_number(v, above=0):
            problems.append(f"{k} must be a finite positive number")
    for k in ("min_wait_s", "noise_m"):
        v = getattr(c, k)
        if not is_number(v, least=0):
            problems.append(f"{k} must be a finite number >= 0")
    if problems:
        raise ValueError(f"hardware config {path}: " + "; ".join(problems))
