"""Location of the committed MJCF asset and its generator."""
from __future__ import annotations

import hashlib
import pathlib
import re


MODEL_PATH = pathlib.Path(__file__).resolve().parent.parent / "assets" / "tensegrity_5stage.xml"


def generate_xml() -> str:
    from . import geometry, mjcf

    return mjcf.build_mjcf(geometry.TowerParams())


def model_xml(path: str | pathlib.Path | None = None) -> str:
    path = pathlib.Path(path) if path else MODEL_PATH
    if not path.exists():
        raise FileNotFoundError(f"model asset {path} is missing; run `python scripts/build_model.py`")
    return path.read_text()


def model_hash(xml: str) -> str:
    return hashlib.sha256(xml.encode()).hexdigest()[:16]


def load_model(path: str | pathlib.Path | None = None):
    import mujoco

    return mujoco.MjModel.from_xml_string(model_xml(path))


_STRUT_GEOM = re.compile(r'(<geom name="g\d\d" type="capsule")')


def with_strut_contact(xml: str, timeconst: float = 0.002) -> str:
    """The model with strut-strut contact: the 20 strut capsules collide with each other (not with the
    floor), frictionless (condim 1), as stiff soft contacts (solref ``timeconst`` s, critically damped).

    The committed asset has no contact (README, "Strut clearance"); this variant measures what contact
    changes. The C MuJoCo settle includes it through ``mj_inverse``, the MJX settle through MJX's collision
    and inverse constraint forces (and its closed-form Jacobian through the same contact law).
    """
    flag = '<flag contact="disable"/>'
    if flag not in xml or len(_STRUT_GEOM.findall(xml)) != 20:
        raise ValueError("not the tensegrity asset (expected the contact-disable flag and 20 strut capsules g00..g19)")
    xml = xml.replace(flag, '<flag contact="enable"/>')
    return _STRUT_GEOM.sub(rf'\1 contype="1" conaffinity="1" condim="1" solref="{timeconst:g} 1" '
                           'solimp="0.95 0.99 0.001"', xml)


def has_contact(model) -> bool:
    """Whether a compiled MjModel can produce contacts (contact flag on and some geom colliding)."""
    import mujoco

    if model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT:
        return False
    return bool(((model.geom_contype != 0) | (model.geom_conaffinity != 0)).any())
