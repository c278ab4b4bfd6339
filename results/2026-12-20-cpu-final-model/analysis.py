"""Issue 41 item 2/3 on the H200 contact run's state, on CPU: where replaced D_0 points lie, ring errors of the
random / active / D_0-union-D_T models."""
import json, sys, time, pathlib
import numpy as np, jax
from tensegrax import checkpoint, evaluate, train, presets
from tensegrax.robot import SimRobot
from tensegrax.store import load_reference

R = pathlib.Path("/tmp/cstate/reproduce_paper")
P = presets.get_preset("paper")
out = {}
d0 = dict(np.load(R / "active/initial.npz")); dT = dict(np.load(R / "active/final.npz"))
ok0 = d0["settled"] & np.all(np.isfinite(d0["y"]), 1)
key = lambda u: {r.tobytes() for r in np.round(np.asarray(u, np.float32), 4)}
kT = key(dT["u"])
u0r = np.round(np.asarray(d0["u"], np.float32), 4)
kept = np.array([r.tobytes() in kT for r in u0r]) & ok0
k0 = key(d0["u"][ok0])
adopted = np.array([r.tobytes() not in k0 for r in np.round(np.asarray(dT["u"], np.float32), 4)])
with np.load(R / "eval/reference.npz") as d:
    ref = evaluate.ReferenceSet(y=d["y"], u=d["u"], kind=d["kind"])
edges, targets, ring = evaluate.ring_targets(ref, np.random.default_rng(17), P.rings, P.ring_targets)
rad = evaluate.radial
def hist(y):
    r = rad(y); return [int(((r >= lo) & (r < hi)).sum()) for lo, hi in edges]
out["edges"] = edges.tolist()
out["d0_valid"] = hist(d0["y"][ok0]); out["d0_kept"] = hist(d0["y"][kept]); out["d0_removed"] = hist(d0["y"][ok0 & ~kept])
out["dT"] = hist(dT["y"]); out["dT_adopted"] = hist(dT["y"][adopted])
out["counts"] = {"d0_valid": int(ok0.sum()), "kept": int(kept.sum()), "adopted_in_dT": int(adopted.sum()), "dT": len(dT["u"])}
print(json.dumps(out), flush=True)
json.dump(out, open("/tmp/a41/hist.json", "w"), indent=1)
robot = SimRobot("mujoco"); bounds = tuple(np.asarray(b, float) for b in robot.bounds)
def rings_of(params, u):
    inv = evaluate.vae_inverse_fn(P.vae, params, u, n_samples=P.ik_samples)
    e = evaluate.feedforward_ik(inv, targets, robot.settler, bounds, jax.random.PRNGKey(11))["error_mm"]
    return [float(np.nanmean(e[ring == i])) for i in range(len(edges))]
def load(name):
    d = R / "eval" / f"{name}_model"
    return checkpoint.restore_tree(d, {"params": checkpoint.params_template(P.vae)}, checkpoint.latest_step(d))["params"]
res = {}
for name, u in (("random", d0["u"][ok0]), ("active", dT["u"])):
    t = time.time(); res[name] = rings_of(load(name), u); print(name, res[name], round(time.time() - t), flush=True)
    json.dump(res, open("/tmp/a41/rings.json", "w"), indent=1)
uA = np.concatenate([d0["u"][ok0], dT["u"][adopted]]); yA = np.concatenate([d0["y"][ok0], dT["y"][adopted]])
epochs = int(sys.argv[1]) if len(sys.argv) > 1 else P.initial_epochs
t = time.time()
params, m = train.fit_from_scratch(P.vae, P.train, bounds, uA, yA, jax.random.PRNGKey(101), epochs)
print("trained", len(uA), epochs, round(time.time() - t), float(m["loss"][-1]), flush=True)
res[f"union_{epochs}ep"] = rings_of(params, uA); res["union_n"] = len(uA)
res["union_units"] = evaluate.active_units(np.asarray(m["kl_units"])[-1])
print(res, flush=True)
json.dump(res, open("/tmp/a41/rings.json", "w"), indent=1)
