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


# a number standing alone (not the digits of a name like "strut00" or of a hash)
_NUMBER = re.compile(r"(?<![\w.-])-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?(?![\w.])")


def xml_differences(a: str, b: str, rtol: float = 1e-6, atol: float = 1e-8) -> list[str]:
    """Where MJCF text ``a`` differs from ``b``: [] if they are the same model.

    The text between numbers must match exactly; each number must match to ``rtol`` (relative) or ``atol``
    (absolute: 10 nm for lengths in m). Form-finding's solution moves by ~1 nm with the CPU's BLAS kernels
    (an AVX-512 EPYC against the committed file: positions <= 1.2e-9 m, stiffnesses <= 7e-8 relative), which
    the 10 printed digits show; a change of any parameter moves numbers by far more."""
    import numpy as np

    ta, tb = _NUMBER.split(a), _NUMBER.split(b)
    if ta != tb:
        i = next((k for k, (x, y) in enumerate(zip(ta, tb)) if x != y), min(len(ta), len(tb)))
        return [f"the text differs after {i} numbers: {ta[i][:60]!r} vs {tb[i][:60]!r}"
                if i < min(len(ta), len(tb)) else f"{len(ta) - 1} numbers vs {len(tb) - 1}"]
    na = np.array([float(x) for x in _NUMBER.findall(a)])
    nb = np.array([float(x) for x in _NUMBER.findall(b)])
    bad = np.flatnonzero(~np.isclose(na, nb, rtol=rtol, atol=atol))
    return [f"number {i}: {na[i]!r} vs {nb[i]!r}" for i in bad]


def model_hash(xml: str) -> str:
    return hashlib.sha256(xml.encode()).hexdigest()[:16]


def load_model(path: str | pathlib.Path | None = None):
    import mujoco

    return mujoco.MjModel.from_xml_string(model_xml(path))


_CONTACT_BLOCK = re.compile(r"  <contact>\n(?:    <pair [^\n]*/>\n)+  </contact>\n")


def without_strut_contact(xml: str) -> str:
    """The model without strut-strut contact (``--no-strut-contact``): struts pass through each other.

    The committed asset has contact (docs/model.md, "Strut contact"); this variant is kept for comparisons
    with the contact-free model (and results made with it).
    """
    flag = '<flag contact="enable"/>'
    if flag not in xml or len(_CONTACT_BLOCK.findall(xml)) != 1:
        raise ValueError("not the tensegrity asset with strut contact (expected the contact-enable flag and "
                         "one <contact> block of strut pairs)")
    return _CONTACT_BLOCK.sub("", xml.replace(flag, '<flag contact="disable"/>'))


def sim_xml(strut_contact: bool = True) -> str:
    """The simulated tower's MJCF: the committed asset (strut contact on), or without contact
    (``--no-strut-contact``)."""
    xml = model_xml()
    return xml if strut_contact else without_strut_contact(xml)


def has_contact(model) -> bool:
    """Whether a compiled MjModel can produce contacts (contact flag on, and explicit pairs or some geom
    colliding)."""
    import mujoco

    if model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT:
        return False
    return bool(model.npair > 0 or ((model.geom_contype != 0) | (model.geom_conaffinity != 0)).any())
