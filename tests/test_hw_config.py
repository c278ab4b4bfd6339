"""The hardware config refuses what would reach the valves as NaN, infinite or impossible commands."""
import numpy as np
import pytest

from tensegrax.hw import config as hwc

BASE = hwc.DEFAULT.read_text()


def _toml(tmp_path, old, new):
    assert old in BASE
    p = tmp_path / "hw.toml"
    p.write_text(BASE.replace(old, new))
    return p


LAYER_MAX = "layer_max = [0.6, 0.6, 0.6, 0.6, 0.6]"


@pytest.mark.parametrize("old, new, msg", [
    (LAYER_MAX, "layer_max = [nan, 0.6, 0.6, 0.6, 0.6]", "finite"),
    (LAYER_MAX, "layer_max = [inf, 0.6, 0.6, 0.6, 0.6]", "finite"),
    (LAYER_MAX, "layer_max = [5.0, 0.6, 0.6, 0.6, 0.6]", "0.6 MPa"),
    ("layer_min = [0.3, 0.2, 0.1, 0.1, 0.1]", "layer_min = [-0.1, 0.2, 0.1, 0.1, 0.1]", "0 <= layer_min"),
    ("stale_pose_s = 1.0", "stale_pose_s = inf", "stale_pose_s must be a finite positive"),
    ("min_wait_s = 0.3", "min_wait_s = -0.3", "min_wait_s must be a finite number >= 0"),
    ("translation = [0.0, 0.0, 0.0]", "translation = [nan, 0.0, 0.0]", "frame.translation"),
    ("tip_offset = [0.0, 0.0, 0.0]", "tip_offset = [0.0, 0.0]", "frame.tip_offset"),
    ("window_s = 0.5", "window_s = nan", "window_s must be a finite positive"),
    ("feedback_tol_mpa = 0.02", "feedback_tol_mpa = -0.02", "feedback_tol_mpa must be a finite positive"),
    ("feedback_timeout_s = 3.0", "feedback_timeout_s = inf", "feedback_timeout_s must be a finite positive"),
])
def test_config_refuses_values_the_valves_cannot_take(tmp_path, old, new, msg):
    with pytest.raises(ValueError, match=msg):
        hwc.load(_toml(tmp_path, old, new))


def test_default_config_loads_and_keeps_the_paper_ranges():
    c = hwc.load()
    assert np.all(c.p_max <= hwc.VALVE_MAX_MPA) and np.all(np.isfinite(c.p_min))
    assert c.p_min[0] == 0.3 and c.p_min[-1] == 0.1


@pytest.mark.parametrize("old, new, msg", [
    ("clip = false", 'clip = "false"', "safety.clip must be true or false; got 'false'"),
    ("slew_mpa_per_s = 1.0 ", 'slew_mpa_per_s = "fast" ', "safety.slew_mpa_per_s must be a number; got 'fast'"),
    ("window_s = 0.5", "window_s = true", "settle.window_s must be a number; got True"),
    ('frame_id = "tensegrity_base"', "frame_id = 3", "dds.frame_id must be a string; got 3"),
    ("translation = [0.0, 0.0, 0.0]", 'translation = ["a", 0.0, 0.0]', "frame.translation must be numbers"),
    ("watchdog_s = 0.5", "", "lacks emulator.watchdog_s"),
    ("[settle]", "[settled]", r"lacks the table \[settle\]"),
    ("[dds]", "[dds", "is not valid TOML"),
])
def test_config_names_a_missing_or_mistyped_entry(tmp_path, old, new, msg):
    """A string where a number or flag belongs (``clip = "false"`` would read as true), a missing entry or
    table, or a file that is not TOML: one ValueError naming the table and key."""
    with pytest.raises(ValueError, match=msg):
        hwc.load(_toml(tmp_path, old, new))


def test_config_reads_integers_as_numbers_and_keeps_optional_entries_optional(tmp_path):
    c = hwc.load(_toml(tmp_path, "keepalive_hz = 20.0", "keepalive_hz = 20"))
    assert c.keepalive_hz == 20.0 and isinstance(c.keepalive_hz, float)
    assert c.domain_id is None and c.clip is False  # domain_id is commented out in the default
    assert hwc.load(_toml(tmp_path, "# domain_id = 0 ", "domain_id = 7 ")).domain_id == 7
