"""Where a traced call's device time goes: the kernels of a ``jax.profiler`` trace, summed by name.

    python scripts/trace_kernels.py runs/trace_dir --top 40 --out runs/trace_kernels.json

Reads the newest ``*.trace.json.gz`` under ``DIR/plugins/profile/`` (what ``jax.profiler.trace(DIR)`` writes),
keeps the complete events of the device processes (``/device:GPU:...``; on a CPU-only trace, XLA's thread-pool
ops of the host), and prints per kernel name its total time, share, count and mean; also the busy time (the
union of the kernels' intervals) against the traced span, which says whether the device waited on launches.
Where it waited: ``timeline`` (the busy share of each twentieth of the span, and the kernels that ran in it)
and ``gaps`` (the idle intervals between kernels by length: how many, their total, and the kernels that
followed the longest of them: what the device waited to be given).
"""
from __future__ import annotations

import argparse
import collections
import gzip
import json
import pathlib


def newest_trace(log_dir) -> pathlib.Path:
    """The newest ``*.trace.json.gz`` that ``jax.profiler.trace(log_dir)`` wrote."""
    found = sorted(pathlib.Path(log_dir).glob("plugins/profile/*/*.trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise SystemExit(f"trace_kernels: no *.trace.json.gz under {log_dir}/plugins/profile")
    return found[-1]


def summarise(log_dir, top: int = 40) -> dict:
    """{"trace", "device_processes", "span_us", "busy_us", "kernels_us", "kernels": [{name, us, share, count}]}."""
    path = newest_trace(log_dir)
    events = json.load(gzip.open(path))["traceEvents"]
    names = {e["pid"]: e["args"]["name"] for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name" and "name" in e.get("args", {})}
    device = {p for p, n in names.items() if n.startswith("/device:")}
    if not device:  # a CPU-only trace: XLA's own ops run on the host's thread pool
        device = {p for p, n in names.items() if n.startswith("/host:")}
    ev = [e for e in events if e.get("ph") == "X" and e.get("pid") in device and e.get("dur") is not None]
    if not ev:
        return {"trace": str(path), "device_processes": sorted(names[p] for p in device), "kernels": []}
    by = collections.defaultdict(lambda: [0.0, 0])
    for e in ev:
        by[e["name"]][0] += float(e["dur"])
        by[e["name"]][1] += 1
    total = sum(v[0] for v in by.values())
    named = sorted((float(e["ts"]), float(e["ts"]) + float(e["dur"]), e["name"]) for e in ev)
    spans = [(a, b) for a, b, _ in named]
    busy, end = 0.0, -float("inf")
    for a, b in spans:  # the union of the intervals
        if b > end:
            busy += b - max(a, end)
            end = b
    rows = sorted(by.items(), key=lambda kv: -kv[1][0])[:top]
    return {"trace": str(path), "device_processes": sorted(names[p] for p in device),
            "span_us": spans[-1][1] - spans[0][0], "busy_us": busy, "kernels_us": total,
            "kernels": [{"name": k, "us": v[0], "share": v[0] / total, "count": v[1]} for k, v in rows],
            "timeline": timeline(spans), "gaps": gaps(named)}


#: idle intervals between kernels by length (us): [lo, hi)
GAP_BINS = (0.0, 10.0, 100.0, 1000.0, float("inf"))


def timeline(spans, windows: int = 20) -> list[dict]:
    """The busy share and the kernels started of each of ``windows`` equal parts of the span of sorted
    intervals ``spans`` [(start, end) us]: [{"start_us", "busy", "kernels"}]."""
    t0, t1 = spans[0][0], max(b for _, b in spans)
    w = (t1 - t0) / windows
    busy, count = [0.0] * windows, [0] * windows
    end = -float("inf")
    for a, b in spans:
        count[min(int((a - t0) / w), windows - 1)] += 1
        a = max(a, end)  # the union: only the part not already covered
        end = max(end, b)
        while a < b:
            i = min(int((a - t0) / w), windows - 1)
            cut = min(b, t0 + (i + 1) * w) if i < windows - 1 else b
            busy[i] += cut - a
            a = cut
    return [{"start_us": i * w, "busy": busy[i] / w, "kernels": count[i]} for i in range(windows)]


def gaps(named, top: int = 8) -> dict:
    """The idle intervals between sorted kernels ``named`` [(start, end, name)]: per bin of :data:`GAP_BINS`
    their count and total (us), and the ``top`` kernel names that most idle time of 100 us or more preceded."""
    bins = [{"lo_us": lo, "hi_us": hi, "count": 0, "us": 0.0} for lo, hi in zip(GAP_BINS, GAP_BINS[1:])]
    after = collections.defaultdict(lambda: [0.0, 0])
    end = named[0][1]
    for a, b, name in named[1:]:
        if a > end:
            g = a - end
            x = next(x for x in bins if x["lo_us"] <= g < x["hi_us"])
            x["count"] += 1
            x["us"] += g
            if g >= 100.0:
                after[name][0] += g
                after[name][1] += 1
        end = max(end, b)
    lead = sorted(after.items(), key=lambda kv: -kv[1][0])[:top]
    return {"bins": bins, "before": [{"name": k, "us": v[0], "count": v[1]} for k, v in lead]}


def print_summary(s: dict) -> None:
    if not s["kernels"]:
        print(f"trace_kernels: no device events in {s['trace']}")
        return
    print(f"span {s['span_us'] / 1e3:.1f} ms, device busy {s['busy_us'] / 1e3:.1f} ms "
          f"({100 * s['busy_us'] / s['span_us']:.0f} %), kernels {s['kernels_us'] / 1e3:.1f} ms")
    print("busy share by twentieths of the span: " + " ".join(f"{100 * w['busy']:.0f}" for w in s["timeline"]))
    print("idle gaps: " + ", ".join(f"{b['lo_us']:.0f}-{b['hi_us']:.0f} us: {b['count']} ({b['us'] / 1e3:.1f} ms)"
                                    for b in s["gaps"]["bins"]))
    for g in s["gaps"]["before"][:4]:
        print(f"  {g['us'] / 1e3:.1f} ms idle in {g['count']} gaps >= 100 us before {g['name'][:60]}")
    print(f"{'kernel':<72} {'ms':>9} {'share':>6} {'count':>7} {'us each':>8}")
    for k in s["kernels"]:
        print(f"{k['name'][:72]:<72} {k['us'] / 1e3:>9.2f} {100 * k['share']:>5.1f}% {k['count']:>7} "
              f"{k['us'] / k['count']:>8.1f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log_dir")
    ap.add_argument("--top", type=int, default=40)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    s = summarise(a.log_dir, a.top)
    print_summary(s)
    if a.out:
        pathlib.Path(a.out).write_text(json.dumps(s, indent=2))


if __name__ == "__main__":
    main()
