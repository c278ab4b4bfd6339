"""The README's layout table is the package's import order: a module imports only modules on its own row or below."""
import ast
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _rows() -> dict:
    """{module path or package folder: row index} from the README's layout table."""
    text = ROOT.joinpath("README.md").read_text()
    table = text.split("## Layout (imports flow downwards only)")[1].split("\n\n")[1]
    rows = {}
    for i, line in enumerate(table.splitlines()):
        first = line.split("|")[1] if line.startswith("|") else ""
        for path in re.findall(r"`(tensegrax/[\w/]*(?:\.py)?)`", first):
            rows.setdefault(path, i)
    return rows


def _row_of(rows: dict, path: str):
    """The row of a module file: its own, else its package folder's."""
    if path in rows:
        return rows[path]
    folder = path.rsplit("/", 1)[0] + "/"
    return rows.get(folder)


def _imports(file: pathlib.Path) -> set:
    """The tensegrax module files ``file`` imports (at any depth of the code, lazy imports included; ``from .x
    import y`` names x, and y where y is a module of x)."""
    pkg = file.relative_to(ROOT).parent
    dotted = []  # (folder the name is relative to, dotted name)
    for node in ast.walk(ast.parse(file.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = pkg if node.level else pathlib.Path()
            for _ in range(max(node.level - 1, 0)):
                base = base.parent
            mod = node.module or ""
            if node.level or mod.startswith("tensegrax."):
                dotted += [(base, mod)] * bool(mod) + [(base, f"{mod}.{a.name}".lstrip(".")) for a in node.names]
        elif isinstance(node, ast.Import):
            dotted += [(pathlib.Path(), a.name) for a in node.names if a.name.startswith("tensegrax.")]
    out = set()
    for base, name in dotted:
        target = base.joinpath(*name.split("."))
        out |= {c.as_posix() for c in (target.with_suffix(".py"), target / "__init__.py") if (ROOT / c).exists()}
    return out


def test_every_import_flows_down_the_readme_layout_table():
    rows = _rows()
    files = sorted(p for p in (ROOT / "tensegrax").rglob("*.py") if p.name != "__init__.py")
    missing = [f.relative_to(ROOT).as_posix() for f in files if _row_of(rows, f.relative_to(ROOT).as_posix()) is None]
    assert not missing, f"modules without a row in the README's layout table: {missing}"
    upward = []
    for f in files:
        me = f.relative_to(ROOT).as_posix()
        for dep in _imports(f):
            if dep.endswith("__init__.py"):
                continue
            if _row_of(rows, dep) < _row_of(rows, me):
                upward.append(f"{me} imports {dep}")
    assert not upward, upward
