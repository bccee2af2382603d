"""Atomic outputs: write beside the target, then rename, so no half-written file is ever visible."""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from fusionloc.errors import OutputError, OutputExistsError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _chmod_default(path: Path, *, directory: bool) -> None:
    """Give a mkstemp/mkdtemp path (0600/0700) the permissions a plain open/mkdir would have."""
    os.chmod(path, (0o777 if directory else 0o666) & ~_umask())


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary file path in the target's folder; rename it onto ``path`` on success.

    On an exception the temporary file is removed and ``path`` is left untouched; an ``OSError``
    (a folder at ``path``, a full disk, no permission) becomes an :class:`OutputError` naming ``path``.
    """
    target = Path(path)
    if target.is_dir():
        raise OutputError(f"{target}: is a folder, expected a file path (a folder is never replaced by a file)")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as err:
        raise output_error(target, err) from err
    os.close(fd)
    tmp = Path(tmp_name)
    _chmod_default(tmp, directory=False)
    try:
        yield tmp
        os.replace(tmp, target)
    except OSError as err:
        raise output_error(target, err) from err
    finally:
        if tmp.exists():
            tmp.unlink()


def output_error(target: Path, err: OSError) -> OutputError:
    """The one-line error for an ``OSError`` while writing ``target`` (a full disk says so)."""
    reason = err.strerror or str(err)
    if err.errno == errno.ENOSPC:
        reason = "no space left on the device; nothing was replaced, free space and rerun"
    return OutputError(f"{target}: cannot write ({reason})")


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def replace_dir(src: Path, target: Path) -> None:
    """Move the folder ``src`` onto ``target``, replacing an existing ``target`` (renames only)."""
    if target.exists():
        old = target.with_name(f".{target.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(target, old)
        os.replace(src, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(src, target)


def refuse_existing(*paths: str | os.PathLike[str], overwrite: bool) -> None:
    """Raise :class:`OutputExistsError` for the first of ``paths`` that exists, unless ``overwrite``."""
    for path in paths:
        if Path(path).exists() and not overwrite:
            raise OutputExistsError(f"{path}: output exists (pass --overwrite to replace it)")


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike[str], *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; on success it replaces ``path`` in one rename.

    Raises :class:`OutputExistsError` when ``path`` exists and ``overwrite`` is false.
    On an exception the temporary folder is removed and ``path`` is left as it was.
    """
    target = Path(path)
    refuse_existing(target, overwrite=overwrite)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    _chmod_default(tmp, directory=True)
    try:
        yield tmp
        replace_dir(tmp, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
