"""Geometry -> MJCF text. Deterministic: the same parameters give byte-identical XML.

Model layout (see docs/model.md):
* ``strut00..strut19`` bodies; sites ``n00..n39`` at the strut ends (site ``nXX`` is node ``XX``).
  Base struts 0..3 hang on a radial slide joint (carriage body ``slider0..3``) and a ball joint at
  their lower end; struts 4..19 move freely (three slide joints + a ball joint, so translation and
  rotation get their own damping).
* Tendons ``cyl00..cyl39`` (pneumatic cylinders, ctrl order = cylinder order) and ``cab00..cab39``
  (tension-only cables, ``springlength="0 L0"``). Actuators ``p00..p39``: ctrl = pressure [MPa],
  force = -ctrl * 1e6 * bore area (a pull). Cylinder end stops are tendon limits (45 mm stroke
  centred on the reference length).
* Keyframe ``reference``: the form-found pose and nominal pressures, the start of every settle.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from . import geometry as geo
from .formfind import FormFound, form_find

#: Settling parameters written into the model (chosen by measurement, see BENCHMARKS.md).
@dataclasses.dataclass(frozen=True)
class SimParams:
    timestep: float = 0.0005  # s (1 ms is unstable with the cable stiffness)
    damping_translation: float = 4.0  # N s / m, per strut slide joint
    damping_rotation: float = 0.02  # N m s / rad, per strut ball joint
    damping_slider: float = 4.0  # N s / m
    stop_timeconst: float = 0.004  # s, solref of the cylinder end stops
    spin_inertia: float = 2e-5  # kg m^2, floor on the strut's inertia about its own axis
    # Strut-strut contact: frictionless capsule pairs of the struts of one stage (the only struts that come
    # near each other, docs/model.md "Strut contact"), soft contacts of this time constant [s].
    strut_contact: bool = True
    contact_timeconst: float = 0.002


def _num(x: float) -> str:
    """Fixed-precision number (1e-10 absolute) so tiny round-off never changes the text."""
    x = round(float(x), 10)
    return f"{x + 0.0:.10g}"  # + 0.0 turns -0.0 into 0.0


def _fmt(v) -> str:
    return " ".join(_num(x) for x in np.atleast_1d(v))


def _quat_z_to(d: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) rotating +z onto direction d."""
    z = np.array([0.0, 0.0, 1.0])
    d = d / np.linalg.norm(d)
    c = float(np.dot(z, d))
    axis = np.cross(z, d)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return np.array([1.0, 0, 0, 0]) if c > 0 else np.array([0.0, 1, 0, 0])
    ang = np.arctan2(s, c)
    axis = axis / s
    return np.concatenate([[np.cos(ang / 2)], np.sin(ang / 2) * axis])


def node_mass(p: geo.TowerParams, topo: geo.Topology) -> np.ndarray:
    """Cylinder mass lumped at each node [40] kg (half of each attached cylinder)."""
    m = np.zeros(geo.N_NODES)
    for c, (a, b) in enumerate(topo.cylinders):
        m[a] += p.cylinder_mass[geo.cylinder_layer(c)] / 2
        m[b] += p.cylinder_mass[geo.cylinder_layer(c)] / 2
    return m


def _strut(w, s: int, a: int, b: int, p: geo.TowerParams, sim: SimParams, x: np.ndarray, mnode: np.ndarray) -> None:
    """The body of strut s (nodes a -> b): a base strut on its radial slider with a ball joint at the lower end,
    an upper strut free (3 slides and a ball); capsule, end sites and inertia."""
    L = p.strut_lengths[s // 4]
    d = x[b] - x[a]
    q = _quat_z_to(d)
    m_strut = p.strut_mass[s // 4]
    rgba = ".8 .1 .1 1" if (s // 4) % 2 == 0 else ".1 .3 .8 1"
    if s < 4:  # base strut: radial slider + ball joint at the lower end
        r = x[a, :2] / np.linalg.norm(x[a, :2])
        w(f'    <body name="slider{s}" pos="{_fmt(x[a])}">')
        w(f'      <joint name="slide{s}" type="slide" axis="{_fmt([r[0], r[1], 0.0])}" damping="{sim.damping_slider:g}"/>')
        w(f'      <geom name="carriage{s}" type="box" size="0.02 0.02 0.01" mass="{p.slider_mass:g}" rgba=".5 .5 .5 1"/>')
        w(f'      <body name="strut{s:02d}" quat="{_fmt(q)}">')
        w(f'        <joint name="ball{s:02d}" type="ball" damping="{sim.damping_rotation:g}"/>')
        z0, z1, ind = 0.0, L, "        "
    else:
        w(f'    <body name="strut{s:02d}" pos="{_fmt(0.5 * (x[a] + x[b]))}" quat="{_fmt(q)}">')
        for ax, name in ((("1 0 0"), "x"), (("0 1 0"), "y"), (("0 0 1"), "z")):
            w(f'      <joint name="s{s:02d}{name}" type="slide" axis="{ax}" damping="{sim.damping_translation:g}"/>')
        w(f'      <joint name="ball{s:02d}" type="ball" damping="{sim.damping_rotation:g}"/>')
        z0, z1, ind = -L / 2, L / 2, "      "
    # inertia: capsule + point masses at both ends; spin inertia floored (a zero-stiffness mode)
    me = (mnode[a], mnode[b])
    mt = m_strut + me[0] + me[1]
    com = (m_strut * (z0 + z1) / 2 + me[0] * z0 + me[1] * z1) / mt
    It = m_strut * L**2 / 12 + m_strut * ((z0 + z1) / 2 - com) ** 2 + me[0] * (z0 - com) ** 2 + me[1] * (z1 - com) ** 2
    w(f'{ind}<inertial pos="0 0 {_num(com)}" mass="{_num(mt)}" diaginertia="{_num(It)} {_num(It)} {sim.spin_inertia:g}"/>')
    w(f'{ind}<geom name="g{s:02d}" type="capsule" fromto="0 0 {_num(z0)} 0 0 {_num(z1)}" size="{p.strut_radius:g}" rgba="{rgba}"/>')
    w(f'{ind}<site name="n{a:02d}" pos="0 0 {_num(z0)}" size="0.008"/>')
    w(f'{ind}<site name="n{b:02d}" pos="0 0 {_num(z1)}" size="0.008"/>')
    if s < 4:
        w("      </body>")
        w("    </body>")
    else:
        w("    </body>")


def _tendons_and_actuators(w, p: geo.TowerParams, topo: geo.Topology, ff: FormFound) -> None:
    """The 40 cylinders (limited to the stroke) and the cables as spatial tendons, and the cylinders' pressure
    actuators."""
    w("  <tendon>")
    half = p.stroke / 2
    for c, (a, b) in enumerate(topo.cylinders):
        L = ff.cylinder_length[c]
        w(f'    <spatial name="cyl{c:02d}" limited="true" range="{_num(L - half)} {_num(L + half)}" '
          f'stiffness="{p.cylinder_stiffness:g}" springlength="{_num(L)}" width="0.006" rgba=".9 .7 .1 1">')
        w(f'      <site site="n{a:02d}"/><site site="n{b:02d}"/>')
        w("    </spatial>")
    for c, (a, b) in enumerate(topo.cables):
        w(f'    <spatial name="cab{c:02d}" stiffness="{_num(ff.cable_stiffness[c])}" '
          f'springlength="0 {_num(ff.cable_rest_length[c])}" width="0.002">')
        w(f'      <site site="n{a:02d}"/><site site="n{b:02d}"/>')
        w("    </spatial>")
    w("  </tendon>")
    w("  <actuator>")
    lo, hi = p.actuator_range
    area = np.repeat(p.bore_area, 8)
    for c in range(geo.N_CYL):
        w(f'    <general name="p{c:02d}" tendon="cyl{c:02d}" ctrlrange="{lo:g} {hi:g}" '
          f'gainprm="{_num(-area[c] * 1e6)}" biastype="none"/>')
    w("  </actuator>")


def build_mjcf(p: geo.TowerParams | None = None, sim: SimParams | None = None,
               topo: geo.Topology | None = None, ff: FormFound | None = None) -> str:
    """Return the MJCF text of the tower."""
    p = p or geo.TowerParams()
    sim = sim or SimParams()
    topo = topo or geo.build_topology()
    ff = ff or form_find(p, topo)
    x = ff.nodes
    mnode = node_mass(p, topo)
    ctrl0 = np.repeat(p.nominal_pressure, 8)
    out = []
    w = out.append
    w('<mujoco model="tensegrity_5stage">')
    w(f"  <!-- generated by scripts/build_model.py from tensegrax.geometry (params hash {geo.params_hash(p)}); do not edit -->")
    w('  <compiler angle="radian" autolimits="true"/>')
    w(f'  <option timestep="{sim.timestep:g}" integrator="Euler" gravity="0 0 {-geo.G:g}">')
    w('    <flag contact="%s"/>' % ("enable" if sim.strut_contact else "disable"))
    w("  </option>")
    w("  <default>")
    w('    <geom contype="0" conaffinity="0"/>')
    w(f'    <tendon solreflimit="{sim.stop_timeconst:g} 1" solimplimit="0.95 0.99 0.001" rgba=".2 .2 .2 1"/>')
    w("  </default>")
    w("  <worldbody>")
    w('    <light pos="0 -1.5 3" dir="0 0.5 -1"/>')
    w('    <geom name="floor" type="plane" size="1 1 0.01" rgba=".8 .8 .8 1"/>')
    for s, (a, b) in enumerate(topo.struts):
        _strut(w, s, a, b, p, sim, x, mnode)
    w("  </worldbody>")
    if sim.strut_contact:
        w("  <contact>")
        for a, b in geo.contact_strut_pairs():
            w(f'    <pair geom1="g{a:02d}" geom2="g{b:02d}" condim="1" solref="{sim.contact_timeconst:g} 1" '
              'solimp="0.95 0.99 0.001"/>')
        w("  </contact>")
    _tendons_and_actuators(w, p, topo, ff)
    w("  <keyframe>")
    w(f'    <key name="reference" ctrl="{_fmt(ctrl0)}"/>')
    w("  </keyframe>")
    w("</mujoco>")
    return "\n".join(out) + "\n"
