"""scripts/trace_kernels.py on a synthetic profiler trace: busy time, the timeline and the idle gaps."""
import gzip
import json
import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "scripts"))
import trace_kernels  # noqa: E402


def _write(tmp_path, kernels):
    """A trace of kernels [(name, start us, duration us)] on one GPU, where jax.profiler.trace puts it."""
    d = tmp_path / "plugins" / "profile" / "run"
    d.mkdir(parents=True)
    ev = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
          {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}},
          {"ph": "X", "pid": 2, "name": "host_op", "ts": 0.0, "dur": 5000.0}]  # not a device event
    ev += [{"ph": "X", "pid": 1, "name": n, "ts": t, "dur": dt} for n, t, dt in kernels]
    with gzip.open(d / "vm.trace.json.gz", "wt") as f:
        json.dump({"traceEvents": ev}, f)
    return tmp_path


def test_busy_time_timeline_and_gaps_of_a_known_trace(tmp_path):
    # 0-100 a, 50-150 b (overlaps a), idle 150-155 (5 us), 155-200 c, idle 200-700 (500 us), 700-1000 d,
    # idle 1000-1050 (50 us), 1050-2000 c
    k = [("a", 0.0, 100.0), ("b", 50.0, 100.0), ("c", 155.0, 45.0), ("d", 700.0, 300.0), ("c", 1050.0, 950.0)]
    s = trace_kernels.summarise(_write(tmp_path, k))
    assert s["span_us"] == pytest.approx(2000.0)
    assert s["busy_us"] == pytest.approx(2000.0 - 555.0)
    assert s["kernels_us"] == pytest.approx(1495.0)
    assert s["kernels"][0] == {"name": "c", "us": pytest.approx(995.0), "share": pytest.approx(995 / 1495), "count": 2}
    t = s["timeline"]
    assert len(t) == 20 and [w["start_us"] for w in t[:2]] == [0.0, 100.0]
    assert sum(w["busy"] * 100.0 for w in t) == pytest.approx(s["busy_us"])
    assert t[0]["busy"] == pytest.approx(1.0) and t[0]["kernels"] == 2  # a and b start in the first 100 us
    assert [w["busy"] for w in t[2:7]] == [0.0] * 5  # 200-700 idle
    assert t[10]["busy"] == pytest.approx(0.5)  # 1000-1100: 1050-1100 busy
    bins = {(b["lo_us"], b["hi_us"]): (b["count"], b["us"]) for b in s["gaps"]["bins"]}
    assert bins[(0.0, 10.0)] == (1, pytest.approx(5.0))
    assert bins[(10.0, 100.0)] == (1, pytest.approx(50.0))
    assert bins[(100.0, 1000.0)] == (1, pytest.approx(500.0))
    assert bins[(1000.0, float("inf"))] == (0, 0.0)
    assert s["gaps"]["before"] == [{"name": "d", "us": pytest.approx(500.0), "count": 1}]


def test_a_folder_without_a_trace_is_one_clear_exit(tmp_path):
    with pytest.raises(SystemExit, match="no \\*.trace.json.gz"):
        trace_kernels.summarise(tmp_path)
