"""Atomic writes: an interrupted run never leaves a half-written file or folder behind.

Everything is first written next to its destination under a temporary name, flushed to disk, and
then moved into place with ``os.replace``, which is atomic on POSIX file systems.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from transloc3d.errors import InputError


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # some platforms cannot open directories
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(dest: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary file path beside ``dest``; on success it replaces ``dest`` atomically.

    >>> with atomic_path("model.pt") as tmp:
    ...     torch.save(state, tmp)
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=temporary_prefix(dest.name), suffix=".tmp", dir=dest.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp_path, dest)
        _fsync_dir(dest.parent)
    except OSError as exc:
        if exc.errno == errno.ENOSPC:
            raise OSError(
                errno.ENOSPC,
                f"no space left on device writing {dest.name} (the previous one, if any, is kept)",
                str(dest),
            ) from None
        raise
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def temporary_prefix(name: str) -> str:
    """The prefix of the temporary files :func:`atomic_path` writes beside ``name`` (a run
    killed during a write leaves one: :func:`remove_temporaries` cleans them)."""
    return f".{name}."


def remove_temporaries(folder: str | os.PathLike, names) -> int:
    """Remove the temporary files that interrupted atomic writes of ``names`` left in
    ``folder``; returns how many. Only call it while no write of those names is running."""
    removed = 0
    for name in names:
        for p in Path(folder).glob(f"{temporary_prefix(name)}*.tmp"):
            p.unlink(missing_ok=True)
            removed += 1
    return removed


def atomic_write_bytes(dest: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``dest`` atomically."""
    with atomic_path(dest) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(dest: str | os.PathLike, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``dest`` atomically."""
    atomic_write_bytes(dest, text.encode(encoding))


def check_replaceable(dest: str | os.PathLike, written, what: str) -> None:
    """Refuse to replace the folder ``dest`` (with :func:`atomic_dir`, which deletes the old
    one) when it holds anything but entries this tool writes there (``written``: their names):
    a user's own files in it would be lost. An absent or empty folder is replaceable."""
    dest = Path(dest)
    if not dest.exists():
        return
    if not dest.is_dir():
        raise InputError(f"{dest}: exists and is not a folder; {what} is written as a folder")
    foreign = sorted(p.name for p in dest.iterdir() if p.name not in set(written))
    if foreign:
        more = f" and {len(foreign) - 5} more" if len(foreign) > 5 else ""
        raise InputError(
            f"{dest}: holds files this tool did not write ({', '.join(foreign[:5])}{more}); "
            f"replacing it with {what} would delete them: move them, or choose another folder"
        )


@contextlib.contextmanager
def atomic_dir(dest: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary folder beside ``dest``; on success it becomes ``dest`` in one rename.

    An existing ``dest`` is replaced only once the new folder is complete, so a reader sees either
    the old folder or the new one, never a partial one.
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent))
    try:
        yield tmp
        if dest.exists():
            old = dest.with_name(f".{dest.name}.old")
            if old.exists():
                shutil.rmtree(old)
            os.replace(dest, old)
            os.replace(tmp, dest)
            shutil.rmtree(old)
        else:
            os.replace(tmp, dest)
        _fsync_dir(dest.parent)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
