"""Location of the committed MJCF asset and its generator."""
from __future__ import annotations

import hashlib
import pathlib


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


