"""z* from the k nearest training tips' encoder means (a y-conditioned prior) vs the global fitted normal."""
import json, time, pathlib, sys
import numpy as np, jax, jax.numpy as jnp
from tensegrax import checkpoint, evaluate, presets, vae
from tensegrax.data import measured
from tensegrax.robot import SimRobot
R = pathlib.Path("/tmp/cstate/reproduce_paper")
P = presets.get_preset("paper")
d0 = dict(np.load(R / "active/initial.npz")); dT = dict(np.load(R / "active/final.npz"))
ok0 = d0["settled"] & np.all(np.isfinite(d0["y"]), 1)
with np.load(R / "eval/reference.npz") as d:
    ref = evaluate.ReferenceSet(y=d["y"], u=d["u"], kind=d["kind"])
edges, targets, ring = evaluate.ring_targets(ref, np.random.default_rng(17), P.rings, P.ring_targets)
robot = SimRobot("mujoco"); bounds = tuple(np.asarray(b, float) for b in robot.bounds)
def load(name):
    d = R / "eval" / f"{name}_model"
    return checkpoint.restore_tree(d, {"params": checkpoint.params_template(P.vae)}, checkpoint.latest_step(d))["params"]
def local_inverse(params, u, y, k):
    _, _, mz, _ = vae.encode(P.vae, params, jnp.asarray(u, jnp.float32))
    mz = np.asarray(mz)
    def f(t, key):
        d = np.linalg.norm(y[None] - t[:, None], axis=-1)  # [T, N]
        nn = np.argsort(d, axis=1)[:, :k]
        z = mz[nn]  # [T, k, d]
        out = vae.inverse(P.vae, params, jnp.repeat(jnp.asarray(t, jnp.float32), k, 0), jnp.asarray(z.reshape(-1, z.shape[-1])))[0]
        return np.asarray(out).reshape(len(t), k, -1)
    return f
res = {}
sets = {"random": (d0["u"][ok0], d0["y"][ok0]), "active": (dT["u"], dT["y"])}
for name in sys.argv[1:]:
    u, y = sets[name]
    t0 = time.time()
    e = evaluate.feedforward_ik(local_inverse(load(name), u, y, P.ik_samples), targets, robot.settler, bounds, None)["error_mm"]
    res[name + "_local100"] = [float(np.nanmean(e[ring == i])) for i in range(len(edges))]
    print(name, res[name + "_local100"], round(time.time() - t0), flush=True)
    json.dump(res, open(f"/tmp/a41/local_{'_'.join(sys.argv[1:])}.json", "w"), indent=1)
