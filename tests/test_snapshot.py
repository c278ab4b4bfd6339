"""tensegrax.snapshot: a run folder packed in parts, checked and unpacked on another machine."""
import json

import numpy as np
import pytest

from tensegrax import checkpoint, cli
from tensegrax import snapshot as snap


@pytest.fixture
def run(tmp_path):
    """A run folder as a live run leaves it: old and unfinished checkpoint steps, a half-written log
    line, an atomic write in flight."""
    r = tmp_path / "src" / "myrun"
    rng = np.random.default_rng(0)
    for step in range(4):  # keep=3: steps 1-3 stay
        checkpoint.save_tree(r / "ckpt", step, {"w": rng.normal(size=(64, 64)), "t": np.full((), step, np.int32)}, {"s": step})
    (r / "ckpt" / "4.orbax-checkpoint-tmp-17").mkdir()
    (r / "ckpt" / "4.orbax-checkpoint-tmp-17" / "junk").write_bytes(b"x")
    np.savez(r / "initial.npz", u=rng.uniform(size=(500, 40)), y=rng.normal(size=(500, 3)))
    (r / "initial.npz.abc.tmp").write_bytes(b"half")
    (r / "rounds.jsonl").write_text('{"round": 1}\n{"round": 2}\n{"rou')
    (r / "eval").mkdir()
    (r / "eval" / "report.md").write_text("# report\n")
    return r


def test_pack_keeps_what_a_resume_needs_in_checked_parts(run, tmp_path):
    m = snap.pack(run, tmp_path / "out" / "state", part_mib=0.02)
    parts = sorted((tmp_path / "out").glob("state.tgz.*"))
    assert len(parts) == len(m["parts"]) >= 3
    assert all(p.stat().st_size <= 0.02 * 2 ** 20 for p in parts)
    dest = snap.unpack(tmp_path / "out" / "state.json", tmp_path / "dst")
    assert dest == tmp_path / "dst" / "myrun"
    assert sorted(p.name for p in (dest / "ckpt").iterdir()) == ["3"]  # newest complete step only
    assert checkpoint.latest_step(dest / "ckpt") == 3
    got = checkpoint.restore_tree(dest / "ckpt", {"w": np.zeros((64, 64)), "t": np.zeros((), np.int32)}, 3)
    want = checkpoint.restore_tree(run / "ckpt", {"w": np.zeros((64, 64)), "t": np.zeros((), np.int32)}, 3)
    np.testing.assert_array_equal(got["w"], want["w"])
    assert checkpoint.restore_meta(dest / "ckpt")[1] == {"s": 3}
    a, b = np.load(run / "initial.npz"), np.load(dest / "initial.npz")
    np.testing.assert_array_equal(a["u"], b["u"])
    assert (dest / "rounds.jsonl").read_text() == '{"round": 1}\n{"round": 2}\n'  # complete lines
    assert not list(dest.glob("*.tmp")) and (dest / "eval" / "report.md").read_text() == "# report\n"


def test_a_repack_replaces_the_old_parts(run, tmp_path):
    snap.pack(run, tmp_path / "state", part_mib=0.02)
    m = snap.pack(run, tmp_path / "state", part_mib=1.0)
    assert [p.name for p in sorted(tmp_path.glob("state.tgz.*"))] == ["state.tgz.00"] == [p["name"] for p in m["parts"]]


def test_unpack_refuses_a_broken_or_mixed_set(run, tmp_path):
    snap.pack(run, tmp_path / "state", part_mib=0.02)
    man = tmp_path / "state.json"
    m = json.loads(man.read_text())
    p1 = tmp_path / m["parts"][1]["name"]
    good = p1.read_bytes()
    p1.write_bytes(good[:-10])
    with pytest.raises(ValueError, match="cut short or mixed"):
        snap.unpack(man, tmp_path / "a")
    p1.write_bytes(bytes([good[0] ^ 1]) + good[1:])
    with pytest.raises(ValueError, match="SHA-256"):
        snap.unpack(man, tmp_path / "a")
    p1.unlink()
    with pytest.raises(FileNotFoundError, match="missing"):
        snap.unpack(man, tmp_path / "a")
    p1.write_bytes(good)
    snap.unpack(man, tmp_path / "a")
    with pytest.raises(FileExistsError, match="not empty"):
        snap.unpack(man, tmp_path / "a")
    assert snap.main(["unpack", str(man), "--into", str(tmp_path / "a")]) == 2
    assert cli.main(["snapshot", "unpack", str(man), "--into", str(tmp_path / "b")]) == 0
    assert (tmp_path / "b" / "myrun" / "ckpt" / "3").is_dir()


def test_pack_rejects_bad_arguments(run, tmp_path):
    with pytest.raises(FileNotFoundError):
        snap.pack(tmp_path / "nope", tmp_path / "state")
    with pytest.raises(ValueError, match="part_mib"):
        snap.pack(run, tmp_path / "state", part_mib=0)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(NotADirectoryError, match="is not a folder"):
        snap.pack(run, tmp_path / "afile" / "state")
    snap.pack(run, tmp_path / "state")
    with pytest.raises(NotADirectoryError, match="is not a folder"):
        snap.unpack(tmp_path / "state.json", tmp_path / "afile" / "into")


def test_a_checkpoint_written_on_other_devices_restores_here(tmp_path):
    """A GPU run packed for a CPU: its checkpoints name devices this machine lacks (here: CPU device 1 of a
    2-device process). orbax refuses to restore such a tree without a target; ``checkpoint.restore_saved``
    (what ``tensegrax ik --model RUN/active`` loads the active model with) puts it on this machine's device."""
    import os
    import subprocess
    import sys
    import textwrap

    import orbax.checkpoint as ocp

    save = textwrap.dedent(f"""
        import jax, jax.numpy as jnp
        from tensegrax import checkpoint
        d = jax.devices()[1]
        tree = {{"params": {{"w": jax.device_put(jnp.arange(6.0).reshape(2, 3), d)}}, "t": jax.device_put(jnp.int32(7), d)}}
        checkpoint.save_tree({str(tmp_path / 'ck')!r}, 3, tree, {{"x": 1}})
    """)
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    subprocess.run([sys.executable, "-c", save], check=True, env=env, timeout=300)
    with pytest.raises(ValueError, match="Topology mismatch"):  # the failure restore_saved exists for
        with ocp.CheckpointManager((tmp_path / "ck").absolute()) as mgr:
            mgr.restore(3, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
    st = checkpoint.restore_saved(tmp_path / "ck", 3)
    np.testing.assert_array_equal(np.asarray(st["params"]["w"]), np.arange(6.0).reshape(2, 3))
    assert int(st["t"]) == 7 and st["t"].dtype == np.int32
