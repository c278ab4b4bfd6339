"""Bad arguments and bad files, tried as a new user would: a non-zero exit, one line naming the problem, no
traceback, and nothing written or changed."""
import hashlib
import os
import subprocess
import sys

import numpy as np
import pytest

from tensegrax import data


def _cli(*args, cwd=None, env=None):
    return subprocess.run([sys.executable, "-m", "tensegrax.cli", *args], capture_output=True, text=True, timeout=300,
                          cwd=cwd, env=None if env is None else {**os.environ, **env})


def _tree(folder):
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _refused(r, msg):
    assert r.returncode != 0, r.stdout
    err = r.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert msg in err, err


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A small valid dataset (12 rows, made by hand in the collect format)."""
    d = tmp_path_factory.mktemp("ds")
    rng = np.random.default_rng(0)
    u = rng.uniform(0.3, 0.6, (12, 40))
    data.save_dataset(d / "ok.npz", u, rng.normal(size=(12, 3)), np.zeros((12, 40, 3)), np.ones(12, bool),
                      np.zeros(12), config={"command": "test"}, model_hash="x")
    return d / "ok.npz"


@pytest.mark.parametrize("args, msg", [
    (["--epochs", "0"], "--epochs must be an integer >= 1"),
    (["--batch-size", "0"], "--batch-size must be"),
    (["--chunk-epochs", "0"], "--chunk-epochs must be"),
    (["--gamma", "nan"], "--gamma must be a finite number"),
    (["--gamma", "inf"], "--gamma must be a finite number"),
    (["--lr", "inf"], "--lr must be a finite number in (0, 1]"),
    (["--lr", "1e30"], "--lr must be a finite number in (0, 1]"),
    (["--hidden", "0"], "--hidden must be 1-16 comma-separated integers in 1-65,536"),
    (["--hidden", "a,b"], "--hidden must be"),
    (["--hidden", "512,100000000"], "--hidden must be 1-16 comma-separated integers"),  # not a 24 GiB allocation
    (["--activation", "bogus"], "--activation must be one of elu, gelu, relu, swish, tanh, got 'bogus'"),
])
def test_train_refuses_bad_arguments_before_writing(tmp_path, dataset, args, msg):
    out = tmp_path / "out"
    _refused(_cli("train", "--data", str(dataset), "--out", str(out), *args), msg)
    assert not out.exists()


def test_train_refuses_bad_datasets(tmp_path, dataset):
    out = tmp_path / "out"
    _refused(_cli("train", "--data", str(tmp_path / "missing.npz"), "--out", str(out)), "does not exist")
    (tmp_path / "text.npz").write_text("not a dataset\n")
    _refused(_cli("train", "--data", str(tmp_path / "text.npz"), "--out", str(out)), "not a readable dataset")
    (tmp_path / "cut.npz").write_bytes(dataset.read_bytes()[:400])
    _refused(_cli("train", "--data", str(tmp_path / "cut.npz"), "--out", str(out)), "not a readable dataset")
    d = dict(np.load(dataset))
    bad = dict(d, u=d["u"].copy())
    bad["u"][3, 5] = np.nan
    np.savez(tmp_path / "nan.npz", **bad)
    _refused(_cli("train", "--data", str(tmp_path / "nan.npz"), "--out", str(out)), "non-finite pressures in rows [3]")
    bad["u"][3, 5] = 0.9
    np.savez(tmp_path / "box.npz", **bad)
    _refused(_cli("train", "--data", str(tmp_path / "box.npz"), "--out", str(out)), "outside the valve box")
    np.savez(tmp_path / "shape.npz", **dict(d, y=d["y"][:, :2]))
    _refused(_cli("train", "--data", str(tmp_path / "shape.npz"), "--out", str(out)), "arrays do not agree")
    np.savez(tmp_path / "keys.npz", a=np.zeros(3))
    _refused(_cli("train", "--data", str(tmp_path / "keys.npz"), "--out", str(out)), "needs u and y")
    assert not out.exists()


def test_train_takes_a_batch_larger_than_the_data_as_one_minibatch(tmp_path, dataset):
    """--batch-size 1e8 on 12 rows used to allocate 2.7 TB (a traceback); padding rows weigh nothing, so one
    minibatch of the 12 rows is the same training, and the checkpoint records it."""
    from tensegrax import checkpoint

    out = tmp_path / "out"
    r = _cli("train", "--data", str(dataset), "--out", str(out), "--epochs", "1", "--batch-size", "100000000",
             "--quiet", "--hidden", "16")
    assert r.returncode == 0, r.stderr
    assert "--batch-size 100000000 is more than the 12 usable rows: one minibatch of 12 an epoch" in r.stderr
    meta = checkpoint.restore_meta(out / "checkpoint", checkpoint.latest_step(out / "checkpoint"))[1]
    assert meta["train"]["batch_size"] == 12


@pytest.mark.slow
def test_train_says_how_many_rows_it_drops_and_refuses_to_overwrite(tmp_path, dataset):
    d = dict(np.load(dataset))
    d["y"] = d["y"].copy()
    d["y"][[1, 4]] = np.nan
    np.savez(tmp_path / "some_nan.npz", **d)
    out = tmp_path / "out"
    r = _cli("train", "--data", str(tmp_path / "some_nan.npz"), "--out", str(out), "--epochs", "2", "--quiet",
             "--hidden", "16")
    assert r.returncode == 0, r.stderr
    assert "2 of 12 rows left out (2 with a non-finite tip, 0 unsettled)" in r.stderr
    before = _tree(out)
    _refused(_cli("train", "--data", str(dataset), "--out", str(out), "--epochs", "2", "--seed", "3"),
             "already holds a trained model")
    assert _tree(out) == before


@pytest.mark.parametrize("args, msg", [
    (["--n", "1000000000000"], "--n must be between 1 and"),
    (["--n", "0"], "--n must be between 1 and"),
    (["--chunk", "0"], "--chunk must be >= 1"),
    (["--chunk", "-1"], "--chunk must be >= 1"),
    (["--threads", "-2"], "--threads must be >= 1"),
    (["--seed", "-1"], "--seed must be >= 0"),
])
def test_collect_refuses_bad_arguments_before_settling(tmp_path, args, msg):
    out = tmp_path / "d.npz"
    _refused(_cli("collect", "--out", str(out), *args), msg)
    assert list(tmp_path.iterdir()) == []


def test_collect_checks_its_output_path_first(tmp_path, dataset):
    (tmp_path / "afile").write_text("x")
    _refused(_cli("collect", "--n", "4", "--out", str(tmp_path / "afile" / "d.npz")), "cannot be written")
    _refused(_cli("collect", "--n", "4", "--out", str(tmp_path / "d.txt")), "--out must name an .npz file, got")
    _refused(_cli("collect", "--n", "4", "--out", str(tmp_path / "d")), "--out must name an .npz file, got")
    assert [p.name for p in tmp_path.iterdir()] == ["afile"]  # nothing written
    (tmp_path / "f.npz").mkdir()
    _refused(_cli("collect", "--n", "4", "--out", str(tmp_path / "f.npz")), "is a folder")
    before = hashlib.sha256(dataset.read_bytes()).hexdigest()
    _refused(_cli("collect", "--n", "4", "--out", str(dataset)), "exists; choose another name")
    assert hashlib.sha256(dataset.read_bytes()).hexdigest() == before


def test_active_learn_refuses_a_d0_smaller_than_a_round_and_a_negative_seed(tmp_path):
    out = tmp_path / "al"
    _refused(_cli("active-learn", "--preset", "small", "--n-initial", "10", "--out", str(out)),
             "n_initial=10 is below the 48 points a round adds")
    _refused(_cli("active-learn", "--preset", "small", "--seed", "-1", "--out", str(out)), "--seed must be >= 0")
    assert not out.exists()


@pytest.mark.parametrize("cmd, flag", [("active-learn", "on"), ("reproduce", "on"), ("active-learn", "learned")])
def test_warm_starts_on_with_traced_rounds_are_refused_before_anything_is_built(tmp_path, cmd, flag):
    out = tmp_path / "run"
    _refused(_cli(cmd, "--preset", "small", "--warm-starts", flag, "--rounds-mode", "traced", "--out", str(out)),
             f"--warm-starts {flag} keeps the equilibria on the host, so its rounds are host rounds")
    assert not out.exists()


def test_warm_starts_are_refused_for_the_hardware(tmp_path):
    out = tmp_path / "run"
    _refused(_cli("active-learn", "--robot", "hardware", "--arm", "--warm-starts", "off", "--out", str(out)),
             "--warm-starts is the simulated robot's")
    assert not out.exists()


@pytest.mark.slow
def test_a_rerun_with_other_settings_names_the_fields_that_differ(tmp_path):
    out = tmp_path / "al"
    r = _cli("active-learn", "--preset", "small", "--rounds", "0", "--n-initial", "60", "--backend", "mujoco",
             "--quiet", "--out", str(out))
    assert r.returncode == 0, r.stderr
    before = _tree(out)
    r = _cli("active-learn", "--preset", "small", "--rounds", "2", "--n-initial", "60", "--seed", "1",
             "--backend", "mujoco", "--quiet", "--out", str(out))
    _refused(r, "another configuration (preset.max_rounds: 0 in the folder, 2 now, seed: 0 in the folder, 1 now)")
    assert _tree(out) == before


def test_sigint_says_how_to_resume_in_one_line(tmp_path):
    import signal
    import time

    out = tmp_path / "d.npz"
    # SIGINT's default action in the child: a runner started as a background job of a non-interactive shell
    # ignores SIGINT, and a child inherits that (it would then never stop)
    p = subprocess.Popen([sys.executable, "-m", "tensegrax.cli", "collect", "--n", "100000", "--quiet", "--out", str(out),
                          "--backend", "mujoco"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    partial = tmp_path / "d.npz.partial.npz"
    t0 = time.time()
    while not partial.exists() and time.time() - t0 < 120:
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    try:
        _, err = p.communicate(timeout=60)
    finally:
        p.kill()  # no orphan left running if it did not stop
    assert p.returncode == 130
    assert err.strip().splitlines() == ["tensegrax collect: interrupted; rerun the same command to resume"]
    assert partial.exists() and not out.exists()  # the settled chunks are kept for the rerun


def test_run_commands_refuse_an_output_folder_they_cannot_make(tmp_path, dataset):
    """--out that is a file, or lies under one: refused before any settle or training, the file unchanged."""
    f = tmp_path / "afile"
    f.write_text("x")
    for cmd in (["active-learn", "--preset", "small"], ["reproduce", "--preset", "small"],
                ["train", "--data", str(dataset)]):
        _refused(_cli(*cmd, "--out", str(f)), f"tensegrax {cmd[0]}: --out {f} is a file; name a folder")
        _refused(_cli(*cmd, "--out", str(f / "run")), f"--out {f / 'run'} cannot be made: {f} is a file")
    assert f.read_text() == "x" and sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_ik_refuses_a_damaged_or_foreign_run_json_in_one_line(tmp_path):
    """A run.json that is not JSON, or JSON without the preset's network: one line naming the file, unchanged."""
    for name, text in (("broken", "{bad"), ("foreign", '{"preset": "small"}'), ("list", "[1, 2]")):
        run = tmp_path / name
        run.mkdir()
        (run / "run.json").write_text(text)
        _refused(_cli("ik", "--model", str(run), "--target", "0", "0", "1.2"),
                 f"tensegrax ik: {run / 'run.json'} holds no readable run configuration")
        assert sorted(p.name for p in run.iterdir()) == ["run.json"] and (run / "run.json").read_text() == text


def test_active_learn_refuses_a_damaged_run_json_in_one_line(tmp_path):
    """A folder whose run.json is not JSON: refused before D_0, the file left as it was."""
    (tmp_path / "run.json").write_text("{bad")
    _refused(_cli("active-learn", "--preset", "small", "--out", str(tmp_path)),
             f"tensegrax active-learn: {tmp_path / 'run.json'} holds no readable run configuration (not JSON")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.json"] and (tmp_path / "run.json").read_text() == "{bad"


def test_an_os_error_inside_a_command_is_one_line(monkeypatch, tmp_path):
    """What the machine refuses mid-command (no space, a folder it cannot make) ends in one line naming the path."""
    from tensegrax import cli

    def full_disk(a):
        raise OSError(28, "No space left on device", str(tmp_path / "out" / "ckpt"))

    monkeypatch.setattr(cli, "_train", full_disk)
    with pytest.raises(SystemExit) as e:
        cli.main(["train", "--data", "d.npz", "--out", str(tmp_path / "out")])
    assert e.value.code == f"tensegrax train: No space left on device: {tmp_path / 'out' / 'ckpt'}"


def test_snapshot_unpack_refuses_what_is_not_a_manifest(tmp_path):
    for name, text in (("empty.json", "{}"), ("list.json", "[1, 2]"), ("text.json", "not json"),
                       ("parts.json", '{"run": "r", "parts": [{"name": "p"}]}')):
        (tmp_path / name).write_text(text)
        _refused(_cli("snapshot", "unpack", str(tmp_path / name), "--into", str(tmp_path / "into")),
                 f"tensegrax snapshot: {tmp_path / name} is not a snapshot manifest")
    r = subprocess.run([sys.executable, "-m", "tensegrax.snapshot", "unpack", str(tmp_path / "empty.json"), "--into",
                        str(tmp_path / "into")], capture_output=True, text=True, timeout=300)
    _refused(r, f"python -m tensegrax.snapshot: {tmp_path / 'empty.json'} is not a snapshot manifest")
    assert not (tmp_path / "into").exists()


def test_snapshot_pack_refuses_a_prefix_under_a_file(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "log.txt").write_text("x")
    (tmp_path / "afile").write_text("x")
    _refused(_cli("snapshot", "pack", str(tmp_path / "run"), str(tmp_path / "afile" / "sub" / "state")),
             f"tensegrax snapshot: cannot write the pack under {tmp_path / 'afile' / 'sub'}: "
             f"{tmp_path / 'afile'} is not a folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "run"]


def test_emulate_refuses_a_bad_hardware_config_in_one_line(tmp_path):
    pytest.importorskip("cyclonedds", reason="hardware extra not installed")
    from tensegrax.hw import config as hwc

    cases = {"missing.toml": (None, "does not exist"), "broken.toml": ("[dds", "is not valid TOML"),
             "clip.toml": (hwc.DEFAULT.read_text().replace("clip = false", 'clip = "no"'),
                           "safety.clip must be true or false")}
    for name, (text, msg) in cases.items():
        if text is not None:
            (tmp_path / name).write_text(text)
        r = _cli("emulate", "--hw-config", str(tmp_path / name))
        _refused(r, msg)
        assert r.stderr.startswith(f"tensegrax emulate: hardware config {tmp_path / name}"), r.stderr


@pytest.mark.parametrize("args, msg", [
    (["ik", "--spread", "nan"], "tensegrax ik: --spread must be a finite number"),
    (["ik", "--iterations", "-1"], "tensegrax ik: --iterations must be an integer >= 0"),  # without --refine too
    (["ik", "--postures", "0"], "tensegrax ik: --postures must be >= 1"),
    (["reach", "--tol-mm", "-1"], "tensegrax reach: --tol-mm must be a finite number > 0"),
    (["reach", "--tol-mm", "nan"], "tensegrax reach: --tol-mm must be a finite number > 0"),
])
def test_ik_and_reach_refuse_bad_options_before_reading_the_model(tmp_path, args, msg):
    _refused(_cli(*args, "--model", str(tmp_path / "nowhere"), "--target", "0", "0", "1.2"), msg)


def test_a_dds_domain_outside_0_to_232_is_refused_in_one_line():
    pytest.importorskip("cyclonedds", reason="hardware extra not installed")
    _refused(_cli("emulate", "--domain", "233"), "tensegrax emulate: the DDS domain must be an integer in 0-232, got 233")
    _refused(_cli("emulate", "--domain", "-1"), "got -1")
    _refused(_cli("emulate", env={"ROS_DOMAIN_ID": "lab"}), "ROS_DOMAIN_ID must be an integer in 0-232, got 'lab'")


def test_active_learning_on_hardware_needs_arm_and_stops_in_one_line_keeping_its_log(tmp_path):
    """Unarmed: refused before anything is written. Armed with no motion capture on the domain: the first
    point vents and stops the run with one line that says where the measured points are kept."""
    pytest.importorskip("cyclonedds", reason="hardware extra not installed")
    from tensegrax.hw import msgs

    out = tmp_path / "al"
    args = ["active-learn", "--preset", "small", "--n-initial", "60", "--robot", "hardware", "--domain", "231",
            "--quiet", "--out", str(out)]
    env = {"CYCLONEDDS_URI": msgs.LOOPBACK_URI}
    _refused(_cli(*args, env=env), "--robot hardware sends nothing without --arm")
    assert not out.exists()
    r = _cli(*args, "--arm", env=env)
    _refused(r, "no pose on rt/natnet/tip/pose")
    _refused(r, "(motion capture or robot down?); vented")
    _refused(r, f"kept in {out / 'hardware' / 'measurements.jsonl'}: rerun the same command to resume")
    assert (out / "run.json").exists() and (out / "hardware" / "measurements.jsonl").read_text() == ""
