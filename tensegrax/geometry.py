"""Topology and parameters of the five-stage class-1 tensegrity tower.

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

Form-finding (the reference pose in exact static equilibrium) is :mod:`tensegrax.formfind`.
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


def total_mass(p: TowerParams) -> float:
    """Moving mass [kg]: struts, cylinders and the four slider carriages."""
    return float(4 * sum(p.strut_mass) + 8 * sum(p.cylinder_mass) + 4 * p.slider_mass)


def params_hash(p: TowerParams) -> str:
    return hashlib.sha256(json.dumps(dataclasses.asdict(p), sort_keys=True).encode()).hexdigest()[:16]

