"""Atomic writes: a write that fails part-way leaves the old file or folder, and no temporary."""

from __future__ import annotations

import pytest

from transloc3d.utils.io import atomic_dir, atomic_path, atomic_write_text


class Interrupted(Exception):
    pass


def test_a_failed_file_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    dest = tmp_path / "index.npz"
    atomic_write_text(dest, "old")
    with pytest.raises(Interrupted), atomic_path(dest) as tmp:
        tmp.write_text("half of the new")
        raise Interrupted
    assert dest.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index.npz"]
    atomic_write_text(dest, "new")
    assert dest.read_text() == "new" and len(list(tmp_path.iterdir())) == 1


def test_a_folder_is_replaced_whole_or_not_at_all(tmp_path):
    dest = tmp_path / "run"
    with atomic_dir(dest) as tmp:
        (tmp / "a.bin").write_text("1")
    with pytest.raises(Interrupted), atomic_dir(dest) as tmp:
        (tmp / "b.bin").write_text("2")
        raise Interrupted
    assert sorted(p.name for p in dest.iterdir()) == ["a.bin"]
    with atomic_dir(dest) as tmp:
        (tmp / "c.bin").write_text("3")
    assert sorted(p.name for p in dest.iterdir()) == ["c.bin"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no temporary, no old copy
