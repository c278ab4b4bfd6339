import json
import os

import numpy as np
import pytest

from tensegrax import cli, data


def test_collect_writes_a_complete_dataset(tmp_path):
    out = tmp_path / "d.npz"
    assert cli.main(["collect", "--n", "6", "--seed", "3", "--out", str(out), "--chunk", "4", "--quiet",
                     "--threads", "2"]) == 0
    d = data.load_dataset(out)
    assert d["u"].shape == (6, 40) and d["y"].shape == (6, 3) and d["nodes"].shape == (6, 40, 3)
    assert d["converged"].all() and d["config"]["seed"] == 3 and len(d["model_hash"]) == 16
    lo = np.repeat([0.3, 0.2, 0.1, 0.1, 0.1], 8)
    assert np.all(d["u"] >= lo) and np.all(d["u"] <= 0.6)
    assert sorted(os.listdir(tmp_path)) == ["d.npz"]  # no temp or partial files left


def test_collect_resumes_from_partial(tmp_path, monkeypatch):
    out = tmp_path / "d.npz"
    full = tmp_path / "full.npz"
    cli.main(["collect", "--n", "6", "--seed", "5", "--out", str(full), "--chunk", "3", "--quiet"])
    # interrupt after the first chunk
    from tensegrax.sim import mujoco_c

    calls = {"n": 0}
    orig = mujoco_c.MujocoSettler.settle

    def flaky(self, u, **kw):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return orig(self, u, **kw)

    monkeypatch.setattr(mujoco_c.MujocoSettler, "settle", flaky)
    # an interrupt ends the command with 130 and a line on resuming (test_cli_errors), not a traceback
    assert cli.main(["collect", "--n", "6", "--seed", "5", "--out", str(out), "--chunk", "3", "--quiet"]) == 130
    assert (tmp_path / "d.npz.partial.npz").exists() and not out.exists()
    monkeypatch.setattr(mujoco_c.MujocoSettler, "settle", orig)
    cli.main(["collect", "--n", "6", "--seed", "5", "--out", str(out), "--chunk", "3", "--quiet"])
    a, b = data.load_dataset(out), data.load_dataset(full)
    for k in data.FIELDS:
        np.testing.assert_array_equal(a[k], b[k])
    assert a["config"]["backend"] == "mujoco"  # --backend auto on a CPU, recorded as what it resolved to


def test_collect_has_strut_contact_unless_told_otherwise(tmp_path):
    out, free = tmp_path / "c.npz", tmp_path / "free.npz"
    assert cli.main(["collect", "--n", "2", "--out", str(out), "--backend", "mujoco", "--quiet"]) == 0
    assert cli.main(["collect", "--n", "2", "--out", str(free), "--backend", "mujoco", "--no-strut-contact", "--quiet"]) == 0
    a, b = data.load_dataset(out), data.load_dataset(free)
    assert a["config"]["strut_contact"] is True and b["config"]["strut_contact"] is False
    assert a["model_hash"] != b["model_hash"]
    import argparse

    rob, name = cli._robot(argparse.Namespace(robot="sim", backend="mjx", strut_contact=True, warm_starts="auto"))  # MJX takes the contact model too (built, not compiled, here)
    assert name == "sim:mjx+strut-contact" and rob.settler.contact and len(rob.settler.contact_pairs) == 30


def test_auto_backend_is_named_by_what_it_resolved_to():
    """The robot name in a run's metadata, which a resume must match, names the backend ``auto`` chose
    on this machine (C MuJoCo on a CPU), so a run begun with MJX on a GPU is refused on a CPU, not
    continued in other physics (the refusal: test_time_budget_stops_rounds_and_a_rerun_resumes)."""
    import argparse

    from tensegrax.sim import mujoco_c

    rob, name = cli._robot(argparse.Namespace(robot="sim", backend="auto", strut_contact=False, warm_starts="auto"))
    assert name == "sim:mujoco" and isinstance(rob.settler, mujoco_c.MujocoSettler)


@pytest.mark.parametrize("flag, backend, warm", [("auto", "mujoco", True), ("off", "mujoco", False),
                                                 ("auto", "mjx", False), ("on", "mjx", True),
                                                 ("learned", "mujoco", True), ("learned", "mjx", True)])
def test_warm_starts_follow_the_flag_and_the_backend(flag, backend, warm):
    """--warm-starts: auto keeps the backend's default (C MuJoCo warm, MJX not: traced rounds), on / off set it;
    the MJX robot is then built, not compiled."""
    import argparse

    a = argparse.Namespace(robot="sim", backend=backend, strut_contact=False, warm_starts=flag, rounds_mode="auto")
    rob, _ = cli._robot(a)
    assert (rob.warm is not None) is warm
    assert hasattr(rob, "measure_fn") is (backend == "mjx" and not warm)  # traceable only without the host store
    assert (warm and rob.warm.learn is not None) is (flag == "learned")  # learned starts: fitted on that store


def test_atomic_writes_leave_the_old_file_when_a_write_fails(tmp_path, monkeypatch):
    """run.json, acq_scales.json, rounds.jsonl's resume rewrite, results.json and report.md go through
    data.save_json_atomic / save_text_atomic: a write that fails after its bytes went out (here: the
    sync) leaves the previous file whole and no temporary file behind."""
    path = tmp_path / "run.json"
    data.save_json_atomic(path, {"seed": 0}, indent=1)

    def fail(fd):
        raise OSError("disk gone")

    monkeypatch.setattr(os, "fsync", fail)
    with pytest.raises(OSError, match="disk gone"):
        data.save_json_atomic(path, {"seed": 1})
    assert json.loads(path.read_text()) == {"seed": 0} and [f.name for f in tmp_path.iterdir()] == ["run.json"]
    with pytest.raises(OSError, match="disk gone"):
        data.save_text_atomic(path, "# report\n")
    assert json.loads(path.read_text()) == {"seed": 0} and [f.name for f in tmp_path.iterdir()] == ["run.json"]


def test_load_rejects_foreign_files(tmp_path):
    p = tmp_path / "x.npz"
    np.savez(p, a=np.zeros(3))
    with pytest.raises(ValueError, match="missing"):
        data.load_dataset(p)
    with pytest.raises(FileNotFoundError):
        data.load_dataset(tmp_path / "nope.npz")


def test_collect_rejects_bad_n(tmp_path):
    with pytest.raises(SystemExit):
        cli.main(["collect", "--n", "0", "--out", str(tmp_path / "x.npz")])


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_reproduce_rejects_bad_model_seeds_before_any_work(tmp_path, bad):
    from tensegrax import pipeline, reproduction

    with pytest.raises(ValueError, match="model_seeds"):
        reproduction.reproduce(tmp_path / "r", pipeline.get_preset("small"), robot=None, model_seeds=bad)
    with pytest.raises(SystemExit, match="--model-seeds"):
        cli.main(["reproduce", "--model-seeds", "0", "--out", str(tmp_path / "r")])
    assert not (tmp_path / "r").exists()  # nothing measured, trained or written


@pytest.mark.parametrize("field,bad", [("n_initial", 1), ("n_initial", 2.5), ("max_rounds", -1), ("initial_epochs", 0),
                                       ("adopt_total", True), ("chunk", 0), ("ik_samples", "16")])
def test_a_preset_refuses_bad_sizes(field, bad):
    from tensegrax import pipeline

    with pytest.raises(ValueError, match=f"preset 'small': {field}={bad!r}"):
        pipeline.get_preset("small", **{field: bad})
    assert pipeline.get_preset("small", max_rounds=0, adopt_total=0).max_rounds == 0  # model 0 alone is a run


@pytest.mark.parametrize("args,match", [(["--n-initial", "1"], "n_initial=1"), (["--rounds", "-2"], "max_rounds=-2"),
                                        (["--new-per-round", "0"], "new_per_round must be an integer >= 1, got 0")])
def test_cli_refuses_bad_overrides_before_any_work(tmp_path, args, match):
    for cmd in ("active-learn", "reproduce"):
        with pytest.raises(SystemExit, match=match):
            cli.main([cmd, "--preset", "small", "--out", str(tmp_path / cmd), *args])
    assert not any(tmp_path.iterdir())  # nothing measured, trained or written


def test_train_command_writes_metrics_and_checkpoint(tmp_path):
    import json

    from tensegrax import checkpoint, cli, data, robot

    rng = np.random.default_rng(0)
    u = robot.sample_uniform(rng, 120)
    y = np.stack([u[:, :8].mean(1), u[:, 8:16].mean(1), 1.2 + u[:, 16:].mean(1)], 1)
    y[5] = np.nan  # a non-converged row: masked out, not an error
    conv = np.isfinite(y).all(1)
    f = data.save_dataset(tmp_path / "d.npz", u, y, np.zeros((120, 40, 3)), conv, np.zeros(120),
                          config={"t": 1}, model_hash="x")
    out = tmp_path / "run"
    assert cli.main(["train", "--data", str(f), "--epochs", "3", "--batch-size", "32", "--chunk-epochs", "2",
                     "--hidden", "32,32", "--out", str(out), "--quiet"]) == 0
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2, 3] and len(rows[0]["kl_units"]) == 37
    params, _, cfg, tc, meta = checkpoint.load_checkpoint(out / "checkpoint")
    assert cfg.hidden == (32, 32) and tc.epochs == 3 and meta["n_valid"] == 119


def test_log_records_print_above_progress_bars():
    # JAX_LOG_COMPILES's lines arrive through `logging` while a bar is drawn; each must start a line of
    # its own instead of following the bar's last draw. A fresh interpreter: pytest owns this one's logging.
    import subprocess
    import sys

    code = ("import logging\nfrom tqdm import tqdm\nfrom tensegrax.cli import log_above_bars\n"
            "with log_above_bars():\n"
            "    with tqdm(total=2, desc='bar') as bar:\n"
            "        for i in range(2):\n"
            "            logging.getLogger('jax._src.dispatch').warning('compiled %d', i)\n"
            "            bar.update(1)\n")
    err = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stderr
    shown = [line.split("\r")[-1] for line in err.split("\n")]  # what a terminal leaves on each line
    assert "compiled 0" in shown and "compiled 1" in shown, err
    assert any(line.startswith("bar: 100%") for line in shown), err
