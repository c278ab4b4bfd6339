"""Topology, parameters and form-finding of the five-stage class-1 tensegrity tower.

Everything here is plain numpy/scipy (float64) and runs once, when the MJCF asset is built.

Topology (40 nodes, 20 struts, 40 cylinders, 40 cables; every node carries one strut end and
four tensile members):

* Stage ``k`` (0 = bottom) has bottom nodes ``B_k[i] = 8k + i`` and top nodes ``T_k[j] = 8k + 4 + j``.
  All bottom nodes sit at azimuth ``90° i``, all top nodes at ``45° + 90° j``.
* Strut ``4k + i`` joins ``B_k[i]`` to the top node 135° away, turning counter-clockwise in even
  stages and clockwise in odd ones (alternating twist).
* Cylinders (8 a stage, the "layer" of the paper): the zig-zag ``B_k[i] - T_k[i±]`` joining each
  bottom node to the two top nodes 45° either side of it. Cylinder ``8k + 2i`` goes to the top node
  at ``+45° * s_k`` and ``8k + 2i + 1`` to the one at ``-45° * s_k`` (``s_k = +1`` even, ``-1`` odd).
* Cables (40): the bottom ring of stage 0 (4), the 8-member zig-zag ring joining ``T_k`` and
  ``B_{k+1}`` at each of the 4 stage interfaces (32), and the top ring of stage 4 (4).
  Stages overlap (``B_{k+1}`` hangs below ``T_k``), so the interface rings carry the weight above.
* The four base nodes ``B_0`` ride on radial sliders with ball joints.

Form-finding: the reference pose is the geometry closest (least squares) to a C4-symmetric design
target that is in *exact* static equilibrium under gravity, with cylinder forces ``p_nom * A`` at the
mid-range pressures, rigid struts of the given lengths and cable tensions >= ``min_cable_tension``.
Unknowns are the node positions, cable tensions and strut compressions; the equilibrium and strut-
length equations are enforced exactly (Gauss-Newton polish to ~1e-9), the design target only
regularises the remaining freedom (40 tensions/positions more unknowns than equations). Cable rest
lengths then follow from Hooke's law, ``L0 = L * EA / (EA + t)``.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np

N_STAGES = 5
N_NODES = 40
N_STRUTS = 20
N_CYL = 40
N_CABLES = 40
G = 9.81

#: Sampling ranges of the paper (section IV-A), MPa, one per layer from the bottom.
PAPER_LAYER_RANGES = ((0.3, 0.6), (0.2, 0.6), (0.1, 0.6), (0.1, 0.6), (0.1, 0.6))


@dataclasses.dataclass(frozen=True)
class TowerParams:
    """Physical parameters. Lengths m, masses kg, pressures MPa, forces N."""

    strut_lengths: tuple = (0.35, 0.30, 0.30, 0.30, 0.30)
    bore_mm: tuple = (16.0, 16.0, 16.0, 10.0, 10.0)
    stroke: float = 0.045
    layer_ranges: tuple = PAPER_LAYER_RANGES
    actuator_range: tuple = (0.0, 0.6)  # valve range (FESTO VEAB, 0..6 bar)
    # Masses per stage. Upper struts: 3 CFRP pipes (~6 g each) + two end fittings; base struts carry the
    # ball-joint housings. Cylinders: pen cylinders MSPCN16-45 / MSPCN10-45 with fittings and tubing.
    strut_mass: tuple = (0.15, 0.05, 0.05, 0.05, 0.05)
    cylinder_mass: tuple = (0.060, 0.060, 0.060, 0.025, 0.025)
    slider_mass: float = 0.17  # linear-guide carriage of each base slider
    # Lumped axial stiffness of a cylinder about its reference length [N/m]: the sealed-chamber air
    # spring (n p A^2 / V ~ 1.9 kN/m for the 16 mm bore with 1.5 m of tubing) that the pressure
    # regulator only corrects slowly. Without it the tower's sway mode is unstable under gravity
    # (see docs/model.md, "Stability"); set 0 to recover pure constant-force cylinders.
    cylinder_stiffness: float = 2000.0
    strut_radius: float = 0.006
    # Design target of the form-finding (regulariser only).
    radius: float = 0.085  # bottom-node radius
    top_radius_ratio: float = 1.0  # top-node radius / bottom-node radius within a stage
    overlap: float = 0.03
    # Cable axial rigidity EA [N]; stiffness per cable is EA / L0.
    cable_EA: float = 4000.0
    min_cable_tension: float = 10.0

    design_pressure: tuple | None = None  # pressure per layer of the reference pose; default mid-range

    @property
    def nominal_pressure(self) -> np.ndarray:
        """Pressure per layer [5] MPa of the form-found reference pose (mid-range by default)."""
        if self.design_pressure is not None:
            return np.asarray(self.design_pressure, dtype=float)
        return np.array([(lo + hi) / 2 for lo, hi in self.layer_ranges])

    @property
    def bore_area(self) -> np.ndarray:
        """Bore area per layer [5] m^2."""
        return np.pi * (np.asarray(self.bore_mm) * 1e-3 / 2) ** 2


@dataclasses.dataclass(frozen=True)
class Topology:
    """Index arrays of the tower (see module docstring)."""

    struts: np.ndarray  # [20, 2] node indices (bottom end first)
    cylinders: np.ndarray  # [40, 2] (bottom node, top node)
    cables: np.ndarray  # [40, 2]
    cable_kind: tuple  # 40 labels: 'base-ring', 'interface-k', 'top-ring'
    node_angle_deg: np.ndarray  # [40] design azimuth
    node_stage: np.ndarray  # [40]
    node_is_top: np.ndarray  # [40] bool


def stage_sign(k: int) -> int:
    return 1 if k % 2 == 0 else -1


def build_topology() -> Topology:
    struts, cyl, cab, kinds = [], [], [], []
    ang = np.zeros(N_NODES)
    stage = np.zeros(N_NODES, dtype=int)
    top = np.zeros(N_NODES, dtype=bool)
    B = lambda k, i: 8 * k + (i % 4)  # noqa: E731
    T = lambda k, j: 8 * k + 4 + (j % 4)  # noqa: E731
    for k in range(N_STAGES):
        s = stage_sign(k)
        for i in range(4):
            ang[B(k, i)] = 90.0 * i
            ang[T(k, i)] = 45.0 + 90.0 * i
            stage[B(k, i)] = stage[T(k, i)] = k
            top[T(k, i)] = True
        # top node T_k[j] sits at 45 + 90 j. Node at +45*s from B_k[i]:
        plus = lambda i, s=s: i if s > 0 else i - 1  # index j with 45+90j == 90i + 45 s
        minus = lambda i, s=s: i - 1 if s > 0 else i  # 45+90j == 90i - 45 s
        for i in range(4):
            # strut spans 135 deg in the direction s: 90 i + 135 s
            j = (i + 1) if s > 0 else (i - 2)
            struts.append((B(k, i), T(k, j)))
        for i in range(4):
            cyl.append((B(k, i), T(k, plus(i))))
            cyl.append((B(k, i), T(k, minus(i))))
    for i in range(4):
        cab.append((B(0, i), B(0, i + 1)))
        kinds.append("base-ring")
    for k in range(N_STAGES - 1):
        for j in range(4):
            # T_k[j] at 45 + 90 j; neighbouring bottom nodes of stage k+1 at 90 j and 90 (j+1)
            cab.append((T(k, j), B(k + 1, j)))
            cab.append((T(k, j), B(k + 1, j + 1)))
            kinds += [f"interface-{k}", f"interface-{k}"]
    for j in range(4):
        cab.append((T(4, j), T(4, j + 1)))
        kinds.append("top-ring")
    topo = Topology(
        struts=np.array(struts), cylinders=np.array(cyl), cables=np.array(cab), cable_kind=tuple(kinds),
        node_angle_deg=ang, node_stage=stage, node_is_top=top,
    )
    _check_topology(topo)
    return topo


def _check_topology(t: Topology) -> None:
    assert t.struts.shape == (N_STRUTS, 2) and t.cylinders.shape == (N_CYL, 2) and t.cables.shape == (N_CABLES, 2)
    strut_deg = np.bincount(t.struts.ravel(), minlength=N_NODES)
    tens_deg = np.bincount(np.concatenate([t.cylinders.ravel(), t.cables.ravel()]), minlength=N_NODES)
    assert np.all(strut_deg == 1), "class-1: every node carries exactly one strut end"
    assert np.all(tens_deg == 4), "every node carries four tensile members"
    members = {tuple(sorted(e)) for e in np.concatenate([t.struts, t.cylinders, t.cables])}
    assert len(members) == N_STRUTS + N_CYL + N_CABLES, "duplicate member"
    for a, b in t.struts:
        d = (t.node_angle_deg[b] - t.node_angle_deg[a]) % 360
        assert d in (135.0, 225.0)


def contact_strut_pairs() -> list[tuple[int, int]]:
    """Strut pairs [30] that can touch: every two struts of one stage (share no node in class 1).

    Struts of different stages stay >= 30 mm apart over random, acquired and one-sided inputs (measured,
    docs/model.md "Strut contact"), so the model's contact candidates are the six pairs of each stage."""
    return [(a, b) for a in range(N_STRUTS) for b in range(a + 1, N_STRUTS) if a // 4 == b // 4]


def cylinder_layer(c: int) -> int:
    return c // 8


def design_target(p: TowerParams, topo: Topology) -> np.ndarray:
    """C4-symmetric initial/target node positions [40, 3] m (not an equilibrium)."""
    x = np.zeros((N_NODES, 3))
    z0 = 0.0
    for k in range(N_STAGES):
        rb, rt = p.radius, p.radius * p.top_radius_ratio
        a135 = np.deg2rad(135.0)
        chord2 = rb**2 + rt**2 - 2 * rb * rt * np.cos(a135)
        h = np.sqrt(p.strut_lengths[k] ** 2 - chord2)
        for n in range(8 * k, 8 * k + 8):
            a = np.deg2rad(topo.node_angle_deg[n])
            r = rt if topo.node_is_top[n] else rb
            x[n] = (r * np.cos(a), r * np.sin(a), z0 + (h if topo.node_is_top[n] else 0.0))
        z0 += h - p.overlap
    return x


def node_loads(p: TowerParams, topo: Topology) -> np.ndarray:
    """Gravity load per node [40] N (downward): half of its strut and of each attached cylinder."""
    w = np.array([p.strut_mass[n // 8] / 2 * G for n in range(N_NODES)])
    for c, (a, b) in enumerate(topo.cylinders):
        m = p.cylinder_mass[cylinder_layer(c)] / 2 * G
        w[a] += m
        w[b] += m
    return w


def nominal_cylinder_force(p: TowerParams, pressure: np.ndarray | None = None) -> np.ndarray:
    """Cylinder pull [40] N at pressures [40] MPa (default: mid-range per layer)."""
    if pressure is None:
        pressure = np.repeat(p.nominal_pressure, 8)
    return np.asarray(pressure) * 1e6 * np.repeat(p.bore_area, 8)


BASE_NODES = np.arange(4)


@dataclasses.dataclass(frozen=True)
class FormFound:
    """Result of form-finding. Positions m, forces N (tension positive, strut compression positive)."""

    nodes: np.ndarray  # [40, 3]
    cable_tension: np.ndarray  # [40]
    strut_compression: np.ndarray  # [20]
    cylinder_force: np.ndarray  # [40]
    cable_rest_length: np.ndarray  # [40]
    cable_stiffness: np.ndarray  # [40] N/m
    cylinder_length: np.ndarray  # [40] nominal (mid-stroke)
    residual_force: float  # max |net force| over free directions, N
    residual_length: float  # max |strut length error|, m


class _Problem:
    def __init__(self, p: TowerParams, topo: Topology):
        self.p, self.t = p, topo
        self.target = design_target(p, topo)
        self.load = node_loads(p, topo)
        self.fcyl = nominal_cylinder_force(p)
        self.base_dir = self.target[BASE_NODES] / np.linalg.norm(self.target[BASE_NODES], axis=1, keepdims=True)
        self.free = np.arange(4, N_NODES)
        self.n_x = len(self.free) * 3 + 4

    def unpack(self, v):
        x = np.zeros((N_NODES, 3))
        x[self.free] = v[: len(self.free) * 3].reshape(-1, 3)
        s = v[len(self.free) * 3 : self.n_x]
        x[BASE_NODES] = s[:, None] * self.base_dir
        tc = v[self.n_x : self.n_x + N_CABLES]
        cs = v[self.n_x + N_CABLES :]
        return x, tc, cs

    def pack(self, x, tc, cs):
        s = np.sum(x[BASE_NODES] * self.base_dir, axis=1)
        return np.concatenate([x[self.free].ravel(), s, tc, cs])

    def net_force(self, x, tc, cs):
        """Net force on every node [40, 3] N."""
        t = self.t
        f = np.zeros((N_NODES, 3))
        f[:, 2] -= self.load

        def add(edges, tension):
            d = x[edges[:, 1]] - x[edges[:, 0]]
            n = d / np.linalg.norm(d, axis=1, keepdims=True)
            np.add.at(f, edges[:, 0], tension[:, None] * n)
            np.add.at(f, edges[:, 1], -tension[:, None] * n)

        add(t.cables, tc)
        add(t.cylinders, self.fcyl)
        add(t.struts, -cs)
        return f

    def hard(self, v):
        x, tc, cs = self.unpack(v)
        f = self.net_force(x, tc, cs)
        fr = np.sum(f[BASE_NODES] * self.base_dir, axis=1)
        L = np.linalg.norm(x[self.t.struts[:, 1]] - x[self.t.struts[:, 0]], axis=1)
        dl = L - np.asarray([self.p.strut_lengths[i // 4] for i in range(N_STRUTS)])
        return np.concatenate([f[self.free].ravel(), fr, dl * 1e3])  # N and mm

    def hard_jac(self, v):
        """Analytic Jacobian of :meth:`hard`."""
        x, tc, cs = self.unpack(v)
        t = self.t
        nX = N_NODES * 3
        JF = np.zeros((nX, nX + N_CABLES + N_STRUTS))  # d net force / d (X, tc, cs)
        JL = np.zeros((N_STRUTS, nX + N_CABLES + N_STRUTS))

        def add(edges, force, col0, sign):
            d = x[edges[:, 1]] - x[edges[:, 0]]
            L = np.linalg.norm(d, axis=1)
            n = d / L[:, None]
            P = (np.eye(3)[None] - n[:, :, None] * n[:, None, :]) * (force / L)[:, None, None]
            for e, (a, b) in enumerate(edges):
                ia, ib = slice(3 * a, 3 * a + 3), slice(3 * b, 3 * b + 3)
                JF[ia, ib] += P[e]
                JF[ia, ia] -= P[e]
                JF[ib, ib] -= P[e]
                JF[ib, ia] += P[e]
                if col0 is not None:
                    JF[ia, col0 + e] += sign * n[e]
                    JF[ib, col0 + e] -= sign * n[e]
            return n

        add(t.cables, tc, nX, 1.0)
        add(t.cylinders, self.fcyl, None, 1.0)
        ns = add(t.struts, -cs, nX + N_CABLES, -1.0)
        for e, (a, b) in enumerate(t.struts):
            JL[e, 3 * b : 3 * b + 3] = ns[e]
            JL[e, 3 * a : 3 * a + 3] = -ns[e]
        # chain rule to the packed variables
        D = np.zeros((nX + N_CABLES + N_STRUTS, v.size))
        nf = len(self.free) * 3
        for r, node in enumerate(self.free):
            D[3 * node : 3 * node + 3, 3 * r : 3 * r + 3] = np.eye(3)
        for i in BASE_NODES:
            D[3 * i : 3 * i + 3, nf + i] = self.base_dir[i]
        D[nX:, self.n_x :] = np.eye(N_CABLES + N_STRUTS)
        JFv, JLv = JF @ D, JL @ D
        rows_free = np.concatenate([np.arange(3 * n, 3 * n + 3) for n in self.free])
        base_rows = np.stack([self.base_dir[i] @ JFv[3 * i : 3 * i + 3] for i in BASE_NODES])
        return np.concatenate([JFv[rows_free], base_rows, JLv * 1e3])

    def soft_jac(self, v):
        J = np.zeros((N_NODES * 3 + N_CABLES, v.size))
        nf = len(self.free) * 3
        for r, node in enumerate(self.free):
            J[3 * node : 3 * node + 3, 3 * r : 3 * r + 3] = 1e3 * np.eye(3)
        for i in BASE_NODES:
            J[3 * i : 3 * i + 3, nf + i] = 1e3 * self.base_dir[i]
        J[N_NODES * 3 :, self.n_x : self.n_x + N_CABLES] = 0.1 * (np.eye(N_CABLES) - 1.0 / N_CABLES)
        return J

    def soft(self, v):
        x, tc, cs = self.unpack(v)
        # millimetres of deviation from the design target; 1 N of tension deviation ~ 0.1 mm
        return np.concatenate([(x - self.target).ravel() * 1e3, 0.1 * (tc - tc.mean())])


def _jac(fun, v, h=1e-7):
    f0 = fun(v)
    J = np.empty((f0.size, v.size))
    for i in range(v.size):
        e = np.zeros_like(v)
        e[i] = h
        J[:, i] = (fun(v + e) - fun(v - e)) / (2 * h)
    return J


def form_find(p: TowerParams | None = None, topo: Topology | None = None, verbose: bool = False) -> FormFound:
    """Find the reference equilibrium (see module docstring). Deterministic."""
    from scipy.optimize import least_squares

    p = p or TowerParams()
    topo = topo or build_topology()
    pr = _Problem(p, topo)
    x0 = pr.target
    v0 = pr.pack(x0, np.full(N_CABLES, 3 * p.min_cable_tension), np.full(N_STRUTS, 100.0))
    n = v0.size
    lo = np.full(n, -np.inf)
    lo[pr.n_x : pr.n_x + N_CABLES] = p.min_cable_tension
    lo[pr.n_x + N_CABLES :] = 0.0
    w_hard = 1e3

    def res(v):
        return np.concatenate([w_hard * pr.hard(v), pr.soft(v)])

    sol = least_squares(res, v0, bounds=(lo, np.full(n, np.inf)), jac=lambda v: np.concatenate([w_hard * pr.hard_jac(v), pr.soft_jac(v)]), method="trf",
                        x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=2000)
    # Unconverged, the result would be wherever the solver's path stopped, which depends on the CPU's
    # BLAS kernels (max_nfev=200 stopped 9 evaluations short: an AMD box then built another asset).
    if sol.status <= 0:
        raise RuntimeError(f"form-finding did not converge: {sol.message} ({sol.nfev} evaluations)")
    v = sol.x
    # Polish: minimum-norm Gauss-Newton on the hard equations alone (keeps the soft optimum nearly).
    for _ in range(20):
        r = pr.hard(v)
        if np.max(np.abs(r)) < 1e-10:
            break
        J = pr.hard_jac(v)
        v = v - np.linalg.lstsq(J, r, rcond=None)[0]
    x, tc, cs = pr.unpack(v)
    r = pr.hard(v)
    nfree = len(pr.free) * 3 + 4
    if verbose:
        print(f"form-finding: cost={sol.cost:.3e} max|F|={np.max(np.abs(r[:nfree])):.2e} N")
    if np.min(tc) < p.min_cable_tension * 0.99 or np.min(cs) <= 0:
        raise RuntimeError(f"form-finding lost feasibility: min cable {tc.min():.3f} N, min strut {cs.min():.3f} N")
    Lc = np.linalg.norm(x[topo.cables[:, 1]] - x[topo.cables[:, 0]], axis=1)
    L0 = Lc * p.cable_EA / (p.cable_EA + tc)
    Lcyl = np.linalg.norm(x[topo.cylinders[:, 1]] - x[topo.cylinders[:, 0]], axis=1)
    return FormFound(
        nodes=x, cable_tension=tc, strut_compression=cs, cylinder_force=pr.fcyl.copy(),
        cable_rest_length=L0, cable_stiffness=p.cable_EA / L0, cylinder_length=Lcyl,
        residual_force=float(np.max(np.abs(r[:nfree]))), residual_length=float(np.max(np.abs(r[nfree:])) * 1e-3),
    )


def tangent_stiffness(p: TowerParams, topo: Topology, ff: FormFound) -> np.ndarray:
    """Eigenvalues [N/m] of the tangent stiffness of the node model, restricted to motions that
    keep strut lengths and respect the base sliders (strut spin is not a node motion).

    K = sum_cables k n n^T + sum_cyl k_c n n^T + sum_members (t/L)(I - n n^T), t < 0 for struts.
    """
    x = ff.nodes
    K = np.zeros((N_NODES * 3, N_NODES * 3))

    def add(edges, tension, k_axial):
        for (a, b), t, k in zip(edges, tension, k_axial):
            d = x[b] - x[a]
            L = np.linalg.norm(d)
            n = d / L
            Ke = k * np.outer(n, n) + t / L * (np.eye(3) - np.outer(n, n))
            for i, j, s in ((a, a, 1), (b, b, 1), (a, b, -1), (b, a, -1)):
                K[3 * i : 3 * i + 3, 3 * j : 3 * j + 3] += s * Ke

    add(topo.cables, ff.cable_tension, ff.cable_stiffness)
    add(topo.cylinders, ff.cylinder_force, np.full(N_CYL, p.cylinder_stiffness))
    add(topo.struts, -ff.strut_compression, np.zeros(N_STRUTS))
    # constraints: strut lengths and base nodes moving only radially
    C = []
    for a, b in topo.struts:
        row = np.zeros(N_NODES * 3)
        d = x[b] - x[a]
        row[3 * b : 3 * b + 3] = d
        row[3 * a : 3 * a + 3] = -d
        C.append(row)
    for i in BASE_NODES:
        r = x[i] / np.linalg.norm(x[i])
        for e in (np.cross(r, [0, 0, 1.0]), np.array([0, 0, 1.0])):
            row = np.zeros(N_NODES * 3)
            row[3 * i : 3 * i + 3] = e / np.linalg.norm(e)
            C.append(row)
    C = np.array(C)
    _, s, vt = np.linalg.svd(C)
    null = vt[np.sum(s > 1e-10) :].T  # basis of admissible motions
    Kr = null.T @ K @ null
    return np.linalg.eigvalsh(0.5 * (Kr + Kr.T))


def total_mass(p: TowerParams) -> float:
    """Moving mass [kg]: struts, cylinders and the four slider carriages."""
    return float(4 * sum(p.strut_mass) + 8 * sum(p.cylinder_mass) + 4 * p.slider_mass)


def params_hash(p: TowerParams) -> str:
    return hashlib.sha256(json.dumps(dataclasses.asdict(p), sort_keys=True).encode()).hexdigest()[:16]


if __name__ == "__main__":
    p = TowerParams()
    topo = build_topology()
    ff = form_find(p, topo, verbose=True)
    print("height", ff.nodes[:, 2].max(), "cables", ff.cable_tension.min(), ff.cable_tension.max())
    print("struts", ff.strut_compression.min(), ff.strut_compression.max())
    ev = tangent_stiffness(p, topo, ff)
    print("stiffness eig min/max", ev[:5], ev[-1])
