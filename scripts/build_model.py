"""Regenerate assets/tensegrity_5stage.xml from tensegrax.geometry (deterministic)."""
import argparse
import pathlib
import sys

from tensegrax import assets


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=str(assets.MODEL_PATH))
    ap.add_argument("--check", action="store_true", help="exit 1 if the committed asset differs")
    a = ap.parse_args(argv)
    xml = assets.generate_xml()
    path = pathlib.Path(a.out)
    if a.check:
        same = path.exists() and path.read_text() == xml
        print("asset up to date" if same else f"{path} differs from the generated model")
        return 0 if same else 1
    path.write_text(xml)
    print(f"wrote {path} ({len(xml)} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
