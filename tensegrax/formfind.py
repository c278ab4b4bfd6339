"""Form-finding: the reference pose is the geometry closest (least squares) to a C4-symmetric design
target that is in *exact* static equilibrium under gravity, with cylinder forces ``p_nom * A`` at the
mid-range pressures, rigid struts of the given lengths and cable tensions >= ``min_cable_tension``.
Unknowns are the node positions, cable tensions and strut compressions; the equilibrium and strut-
length equations are enforced exactly (Gauss-Newton polish to ~1e-9), the design target only
regularises the remaining freedom (40 tensions/positions more unknowns than equations). Cable rest
lengths then follow from Hooke's law, ``L0 = L * EA / (EA + t)``.

Everything here is plain numpy/scipy (float64) and runs once, when the MJCF asset is built.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .geometry import (N_CABLES, N_CYL, N_NODES, N_STRUTS, Topology, TowerParams, build_topology, design_target,
                       node_loads, nominal_cylinder_force)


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


if __name__ == "__main__":
    p = TowerParams()
    topo = build_topology()
    ff = form_find(p, topo, verbose=True)
    print("height", ff.nodes[:, 2].max(), "cables", ff.cable_tension.min(), ff.cable_tension.max())
    print("struts", ff.strut_compression.min(), ff.strut_compression.max())
    ev = tangent_stiffness(p, topo, ff)
    print("stiffness eig min/max", ev[:5], ev[-1])
