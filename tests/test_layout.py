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
    """The tensegrax module files ``file`` imports (at any depth of the code, lazy imports included)."""
    pkg = file.relative_to(ROOT).parent
    out = set()
    for node in ast.walk(ast.parse(file.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = pkg
            for _ in range(node.level - 1):
                base = base.parent
            names = [node.module] if node.module else [a.name for a in node.names]
            for n in names:
                target = base.joinpath(*n.split("."))
                for cand in (target.with_suffix(".py"), target / "__init__.py"):
                    if (ROOT / cand).exists():
                        out.add(cand.as_posix())
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            mods = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module]
            for m in mods:
                if m and m.startswith("tensegrax."):
                    target = pathlib.Path(*m.split("."))
                    for cand in (target.with_suffix(".py"), target / "__init__.py"):
                        if (ROOT / cand).exists():
                            out.add(cand.as_posix())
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
