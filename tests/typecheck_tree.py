"""The import tree of the installed package, as symbolic links, for mypy.

The folders install as ``fusionloc.calib`` and so on through setuptools' ``package-dir`` mapping,
which an editable install resolves with an import hook that mypy cannot follow. Linked as
``ROOT/fusionloc/{calib,dataset,...}`` beside the core package's files, mypy sees the real module
names and checks every call across packages.

Usage: ``python tests/typecheck_tree.py DEST`` (re)creates ``DEST/fusionloc``; then
``MYPYPATH=DEST mypy -p fusionloc``.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import tomllib

REPO = Path(__file__).resolve().parents[1]


def package_dirs(repo: Path = REPO) -> dict[str, Path]:
    """``{subpackage: folder}`` from pyproject's ``package-dir`` (the core package ``fusionloc`` excluded)."""
    mapping = tomllib.loads((repo / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    return {name.split(".", 1)[1]: repo / folder for name, folder in mapping.items() if "." in name}


def link_tree(dest: Path, repo: Path = REPO, replace: dict[str, Path] | None = None) -> Path:
    """``dest/fusionloc`` with a link per core module and per subpackage folder; ``replace`` maps a
    subpackage name to another folder (a patched copy, for the lint self-check). Returns the package root."""
    root = dest / "fusionloc"
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    for f in (repo / "fusionloc").iterdir():
        if f.suffix in (".py", ".typed"):
            (root / f.name).symlink_to(f)
    for name, folder in package_dirs(repo).items():
        (root / name).symlink_to((replace or {}).get(name, folder), target_is_directory=True)
    return root


if __name__ == "__main__":
    link_tree(Path(sys.argv[1]).resolve())
