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
        diff = assets.xml_differences(xml, path.read_text()) if path.exists() else [f"{path} is missing"]
        print("asset up to date (to rounding)" if not diff else
              f"{path} differs from the generated model ({len(diff)}): " + "; ".join(diff[:5]))
        return 1 if diff else 0
    path.write_text(xml)
    print(f"wrote {path} ({len(xml)} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
