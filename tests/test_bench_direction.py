"""scripts/bench_direction.py: its chunks have the spectra it promises, it writes its table, and bad arguments
end in one line without a traceback."""
import json
import pathlib
import subprocess
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import bench_direction  # noqa: E402


def test_chunks_have_one_negative_eigenvalue_where_promised():
    A, bad = bench_direction.stiffnesses(np.random.default_rng(0), 12, 0.5)
    lam = np.linalg.eigvalsh(A.astype(np.float64))
    assert A.shape == (12, 92, 92) and bad.sum() == 6
    assert np.all((lam[:, 0] < 0) == bad) and np.all(lam[:, 1] > 0)
    eps = -lam[bad, 0] / lam[bad, -1]
    assert np.all((eps > 0.5e-8) & (eps < 5e-3))


def _run(tmp_path, *args):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "bench_direction.py"), *args], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)


def test_writes_a_row_a_chunk_size_with_the_verdicts(tmp_path):
    p = _run(tmp_path, "--rows", "4,8", "--reps", "2", "--out", "d.json")
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads((tmp_path / "d.json").read_text())
    assert [r["rows"] for r in res["rows"]] == [4, 8] and res["shifts"] == [1e-5, 1e-3, 1e-1]
    for r in res["rows"]:  # every verdict matches the spectrum; every direction is finite
        assert r["verdicts_right"] == r["finite"] == r["rows"] and r["reps"] == 2 and 0 < r["min_s"] <= r["median_s"]


def test_bad_arguments_end_in_one_line(tmp_path):
    for args in (["--rows", "a"], ["--rows", "0"], ["--indefinite", "1.5"], ["--shifts", "x/y"], ["--reps", "0"]):
        p = _run(tmp_path, *args, "--out", "d.json")
        assert p.returncode != 0 and "Traceback" not in p.stderr, (args, p.stderr)
        assert len(p.stderr.strip().splitlines()) == 1, (args, p.stderr)
        assert not (tmp_path / "d.json").exists()
