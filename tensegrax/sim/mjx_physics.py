"""MJX physics of the tower: the rest force r(q, u) = qfrc_inverse(q, v=0, a=0) - qfrc_actuator(q, u) through
MJX's own pipeline, its tangent stiffness (forward mode, of MJX's residual or of the closed form), node positions
and contact forces. :class:`~tensegrax.sim.mjx.MjxSettler` adds the batched Newton solve."""
from __future__ import annotations

import contextlib
import functools
import io

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from .. import assets
from .. import geometry as geo
from .common import strut_radius_of
from .newton import Layout, integrate
from .statics import ClosedFormStatics
from .stiffness import AssembledStiffness

# mujoco-mjx prints "Failed to import warp" (an optional backend this project does not use) on stdout,
# which would break `tensegrax ik --json` and every one-line CLI message: kept out
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx
from mujoco.mjx._src import collision_driver as _collision_driver
from mujoco.mjx._src import constraint as _constraint
from mujoco.mjx._src import inverse as _inverse
from mujoco.mjx._src import passive as _passive
from mujoco.mjx._src import smooth as _smooth


def contact_pairs(m: mujoco.MjModel) -> np.ndarray:
    """Geom pairs [C, 2] that MJX's collision checks (its own filter: contype/conaffinity, welds,
    parents, excludes); none when contact is disabled."""
    if not assets.has_contact(m):
        return np.zeros((0, 2), int)
    return np.array([(g1, g2) for g1, g2, _ in _collision_driver.geom_pairs(m)], int).reshape(-1, 2)



def put_model(m: mujoco.MjModel):
    """``mjx.put_model`` with a clear error when mujoco and mujoco-mjx are releases that don't pair.

    mujoco-mjx reads every MjModel field it knows by name; a mujoco release that renamed or dropped
    one (mujoco 4.1 beside mujoco-mjx 3.17: ``geom_solmix``) fails deep inside it with an
    AttributeError. Installing the two from the same release fixes it.
    """
    try:
        return mjx.put_model(m)
    except AttributeError as e:
        from importlib.metadata import PackageNotFoundError, version
        try:
            mjx_version = version("mujoco-mjx")
        except PackageNotFoundError:
            mjx_version = "unknown"
        raise RuntimeError(
            f"mujoco {mujoco.__version__} and mujoco-mjx {mjx_version} do not pair ({e}); install both "
            f"from one release, e.g. pip install -U 'mujoco-mjx<4.2' 'mujoco<4.2'") from e


class MjxPhysics:
    """The MJX model of the tower and its pure functions of one state (qpos [nq], u [40] MPa).

    stiffness: "assembled" (the Hessian of :class:`~tensegrax.sim.statics.ClosedFormStatics`' energy, element
    by element: :mod:`~tensegrax.sim.stiffness`), "closed_form" (forward mode of its rest force) or "mjx"
    (forward mode through MJX's pipeline); colored: those forward modes by one JVP a colour of the
    structural sparsity.
    """

    def __init__(self, xml: str, stiffness: str = "assembled", colored: bool = True):
        self.xml = xml
        self.model = m = mujoco.MjModel.from_xml_string(xml)
        self.strut_radius = strut_radius_of(m)
        self.contact = assets.has_contact(m)
        self.contact_pairs = contact_pairs(m)
        self.layout = Layout(m, self.contact_pairs)
        self.stiffness, self.colored = stiffness, bool(colored)
        if stiffness != "mjx":
            self.statics  # built now: a model the closed form does not describe is refused here
        self.mx = put_model(m)
        self.site_ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"n{i:02d}") for i in range(geo.N_NODES)])
        self.cyl_ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, f"cyl{i:02d}") for i in range(geo.N_CYL)])
        self._d0 = mjx.make_data(self.mx)
        # The per-sample functions each settle program vmaps, jitted: traced once a process for their one-sample
        # shapes, not again for every chunk shape, batch size and program that vmaps them.
        self.residual = jax.jit(self.residual)
        self.jacobian = jax.jit(self.jacobian, static_argnames="stiffness")

    @functools.cached_property
    def assembled(self) -> AssembledStiffness:
        """The closed form's tangent stiffness assembled element by element (``stiffness="assembled"``)."""
        return AssembledStiffness(self.model, self.statics, self.layout.keep)

    @functools.cached_property
    def statics(self) -> ClosedFormStatics:
        """The closed-form rest force of the model (built on first use with ``stiffness="mjx"``)."""
        return ClosedFormStatics(self.model, self.integrate, self.layout.nk,
                                 contact_pairs=self.contact_pairs)

    # ----------------------------------------------------------------------------- physics (pure)
    def integrate(self, qpos: jax.Array, dx: jax.Array) -> jax.Array:
        """qpos [nq] moved by a reduced tangent vector dx [nk] (m for slides, rad for balls)."""
        return integrate(self.layout, qpos, dx)

    def _data(self, qpos, u):
        d = self._d0
        return d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel), qacc=jnp.zeros_like(d.qacc),
                         ctrl=u.astype(d.ctrl.dtype))

    def residual_full(self, qpos: jax.Array, u: jax.Array) -> jax.Array:
        """Generalised rest force r [nv] (N, N m) at qpos [nq] under pressures u [40] MPa.

        ``mjx.inverse`` at v = 0, a = 0 minus the actuator force, restricted to the stages that
        matter at rest (kinematics, tendons, constraint rows, springs, inverse constraint forces,
        gravity via RNE, actuation): 2.5x cheaper than the whole ``mjx.inverse`` and equal to it
        (``residual_reference``; a test compares them).
        """
        mx, d = self.mx, self._data(qpos, u)
        d = _smooth.kinematics(mx, d)
        d = _smooth.com_pos(mx, d)
        d = _smooth.tendon(mx, d)
        if self.contact:  # the asset's strut capsule pairs (fixed shape; separated ones inactive)
            d = mjx.collision(mx, d)
        d = _constraint.make_constraint(mx, d)
        d = _smooth.transmission(mx, d)
        d = _passive.passive(mx, d)
        d = _inverse.inv_constraint(mx, d)
        d = _smooth.rne(mx, d)
        d = mjx.fwd_actuation(mx, d)
        return d.qfrc_bias - d.qfrc_passive - d.qfrc_constraint - d.qfrc_actuator

    def residual_reference(self, qpos: jax.Array, u: jax.Array) -> jax.Array:
        """The same residual through the whole public ``mjx.inverse`` (for checks)."""
        d = mjx.inverse(self.mx, self._data(qpos, u))
        d = mjx.fwd_actuation(self.mx, d)
        return d.qfrc_inverse - d.qfrc_actuator

    def residual(self, qpos: jax.Array, u: jax.Array) -> jax.Array:
        """Reduced residual [nk] (spin dofs dropped)."""
        return self.residual_full(qpos, u)[self.layout.keep]

    def jacobian(self, qpos: jax.Array, u: jax.Array, stiffness: str | None = None) -> jax.Array:
        """Symmetrised tangent stiffness [nk, nk] = d residual / d tangent at qpos: the closed form's assembled
        Hessian, or forward mode of the closed form's or MJX's residual (``stiffness``, default the settler's)."""
        mode = stiffness or self.stiffness
        if mode == "assembled":
            return self.assembled(qpos, u)
        L = self.layout
        res = self.residual if mode == "mjx" else self.statics.residual
        f = lambda dx: res(self.integrate(qpos, dx), u)
        x0 = jnp.zeros(L.nk, qpos.dtype)
        if self.colored:  # one JVP per colour, then scatter by the structural pattern
            JS = jax.vmap(lambda v: jax.jvp(f, (x0,), (v,))[1])(jnp.asarray(L.seeds.T, qpos.dtype))
            J = jnp.where(L.pattern, JS[L.color].T, 0.0)
        else:
            J = jax.jacfwd(f)(x0)
        return 0.5 * (J + J.T)

    def nodes(self, qpos: jax.Array):
        """Node positions [40, 3] m and cylinder lengths [40] m at qpos [nq]: the closed form's kinematics
        (:class:`ClosedFormStatics`' sites and tendon lengths), equal to MJX's to float32 round-off
        (:meth:`nodes_reference`; a test compares them). Every settle program traces it once: 0.07 s, where MJX's
        kinematics and tendons took 1.1 s on the 2-core dev box."""
        return self.statics.sites(qpos)[self.site_ids], self.statics.lengths(qpos)[self.cyl_ids]

    def nodes_reference(self, qpos: jax.Array):
        """The same through MJX's kinematics and tendons (for checks)."""
        d = self._d0.replace(qpos=qpos)
        d = mjx.kinematics(self.mx, d)
        d = mjx.tendon(self.mx, d)
        return d.site_xpos[self.site_ids], d.ten_length[self.cyl_ids]

    def contact_force(self, qpos: jax.Array) -> jax.Array:
        """Largest strut-strut contact force [] N at qpos [nq] (the closed-form contact law; 0 without contact)."""
        if not self.contact:
            return jnp.zeros((), qpos.dtype)
        pos, quat, _ = self.statics.frames(qpos)
        return jnp.max(self.statics.contact_force(self.statics.gaps(pos, quat)), initial=0.0)

