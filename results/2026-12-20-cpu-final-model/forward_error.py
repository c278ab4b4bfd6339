"""Forward-model error by ring, and decode + learned-forward projection ring errors."""
import json, time, pathlib, sys
import numpy as np, jax, jax.numpy as jnp
from tensegrax import checkpoint, evaluate, presets, vae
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
cfg = P.vae
rr = evaluate.radial(ref.y)
def byring(v, r):
    return [float(np.nanmean(v[(r >= lo) & (r < hi)])) for lo, hi in edges]
def project(params, u, y, steps, lam=1e-4):
    un = vae.norm_u(params, u)
    def f(x):  # one row
        return vae.encode_n(cfg, params, x[None])[0][0]
    yn = vae.norm_y(params, y)
    def step(x, t):
        r = f(x) - t
        J = jax.jacfwd(f)(x)
        dx = -J.T @ jnp.linalg.solve(J @ J.T + lam * jnp.eye(3), r)
        return jnp.clip(x + dx, -1, 1)
    @jax.jit
    def run(x, t):
        for _ in range(steps):
            x = jax.vmap(step)(x, t)
        return x
    return vae.denorm_u(params, run(un, yn))[0]
res = {}
sets = {"random": d0["u"][ok0], "active": dT["u"]}
for name in sys.argv[1:2]:
    p = load(name)
    my, _ = vae.forward(cfg, p, jnp.asarray(ref.u, jnp.float32))
    fe = 1e3 * np.linalg.norm(np.asarray(my) - ref.y, axis=1)
    res[name + "_fwd_err"] = byring(fe, rr)
    print(name, "forward", res[name + "_fwd_err"], flush=True)
    inv0 = evaluate.vae_inverse_fn(cfg, p, sets[name], n_samples=P.ik_samples)
    for steps in (int(a) for a in sys.argv[2:3] or ["5"]):
        def inv(t, key):
            u = inv0(t, key); T, S, n = u.shape
            yy = jnp.repeat(jnp.asarray(t, jnp.float32), S, 0)
            return np.asarray(project(p, jnp.asarray(u).reshape(T * S, n), yy, steps)).reshape(T, S, n)
        t0 = time.time()
        e = evaluate.feedforward_ik(inv, targets, robot.settler, bounds, jax.random.PRNGKey(11))["error_mm"]
        res[f"{name}_proj{steps}"] = [float(np.nanmean(e[ring == i])) for i in range(len(edges))]
        print(name, steps, res[f"{name}_proj{steps}"], round(time.time() - t0), flush=True)
    json.dump(res, open(f"/tmp/s3/fwd_{name}.json", "w"), indent=1)
