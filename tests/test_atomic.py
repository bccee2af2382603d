import os
import stat

import pytest

from fusionloc.atomic import atomic_dir, write_text_atomic
from fusionloc.errors import OutputExistsError


def test_atomic_file_has_default_permissions_and_no_leftovers(tmp_path):
    path = tmp_path / "out.yaml"
    write_text_atomic(path, "a: 1\n")
    mode = stat.S_IMODE(path.stat().st_mode)
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o666 & ~umask
    assert [p.name for p in tmp_path.iterdir()] == ["out.yaml"]


def test_atomic_dir_appears_only_on_success(tmp_path):
    target = tmp_path / "run"
    with pytest.raises(RuntimeError), atomic_dir(target) as tmp:
        (tmp / "half.txt").write_text("x")
        raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []
    with atomic_dir(target) as tmp:
        (tmp / "done.txt").write_text("x")
    assert (target / "done.txt").is_file()
    with pytest.raises(OutputExistsError, match="--overwrite"), atomic_dir(target):
        pass
    with atomic_dir(target, overwrite=True) as tmp:
        (tmp / "new.txt").write_text("y")
    assert sorted(p.name for p in target.iterdir()) == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
