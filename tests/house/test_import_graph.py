"""The package import graph: ``calib`` <- ``dataset`` <- ``reloc``; ``sim`` may use ``calib`` and
``dataset``; only ``tools`` and ``bench`` import everything; nothing imports them; the core package
``fusionloc`` imports none of the others; and no package imports a private name of another."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from typecheck_tree import REPO, package_dirs  # noqa: E402

ALLOWED = {
    "core": set(),
    "calib": {"core"},
    "dataset": {"core", "calib"},
    "reloc": {"core", "calib", "dataset"},
    "sim": {"core", "calib", "dataset"},
    "tools": {"core", "calib", "dataset", "reloc", "sim"},
    "bench": {"core", "calib", "dataset", "reloc", "sim", "tools"},
}


def _package_of(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "fusionloc":
        return None
    return parts[1] if len(parts) > 1 and parts[1] in ALLOWED else "core"


def _imports(path: Path) -> list[tuple[str, list[str], int]]:
    """(module, imported names, line) of every import in a source file, deferred ones included."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module:
            found.append((node.module, [a.name for a in node.names], node.lineno))
        elif isinstance(node, ast.Import):
            found.extend((a.name, [], node.lineno) for a in node.names)
    return found


def _sources() -> dict[str, list[Path]]:
    folders = {"core": REPO / "fusionloc", **package_dirs()}
    return {name: sorted(folder.glob("*.py")) for name, folder in folders.items()}


def test_every_folder_is_a_known_package() -> None:
    assert set(_sources()) == set(ALLOWED)


def test_packages_import_only_downstream() -> None:
    wrong = []
    for package, files in _sources().items():
        for path in files:
            for module, names, line in _imports(path):
                target = _package_of(module)
                if module == "fusionloc" and names:  # ``from fusionloc import calib`` and the like
                    target = next((n for n in names if n in ALLOWED), "core")
                if target not in (None, package) and target not in ALLOWED[package]:
                    wrong.append(f"{path.relative_to(REPO)}:{line}: {package} imports {module}")
    assert not wrong, "\n".join(wrong)


def test_no_private_names_across_packages() -> None:
    wrong = []
    for package, files in _sources().items():
        for path in files:
            for module, names, line in _imports(path):
                target = _package_of(module)
                private = [n for n in names if n.startswith("_") and n != "__version__"]
                if target not in (None, package) and private:
                    wrong.append(f"{path.relative_to(REPO)}:{line}: {private} from {module}")
    assert not wrong, "\n".join(wrong)


def test_package_exports_match_their_homes() -> None:
    """Every public name of a package resolves to the object of the module it names, and the names
    under TYPE_CHECKING are exactly the exported ones."""
    import importlib

    for name in ("calib", "dataset", "reloc", "sim"):
        package = importlib.import_module(f"fusionloc.{name}")
        tree = ast.parse(Path(package.__file__).read_text(encoding="utf-8"))
        checked = {a.asname or a.name for node in ast.walk(tree) if isinstance(node, ast.If)
                   for stmt in node.body if isinstance(stmt, ast.ImportFrom) for a in stmt.names}
        assert checked == set(package.__all__), name
        for public in package.__all__:
            obj = getattr(package, public)
            home = getattr(obj, "__module__", None)
            assert home is None or home.startswith(f"fusionloc.{name}"), (name, public, home)
