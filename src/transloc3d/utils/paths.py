"""Paths that come from files or users, kept where they belong.

Two rules, applied in one place each:

- ``path_component``: a name that becomes one path component (a dataset, a run, a folder or
  CSV named in a protocol.json) is a plain name: not empty, not ``.`` or ``..``, no separator,
  not absolute. ``../../etc`` as a run name is refused before anything is read or written.
- ``inside``: a path read from a dataset's files resolves, symbolic links followed, inside the
  folder it belongs to (the dataset's folder, itself wherever the user keeps it); a link that
  leads out is refused naming the field and both paths.
"""

from __future__ import annotations

import os
from pathlib import Path

from transloc3d.errors import InputError


def path_component(name, field: str, where: str | os.PathLike = "") -> str:
    """``name`` if it is a plain file or folder name, else an ``InputError`` naming ``field``
    (and ``where`` it came from)."""
    prefix = f"{where}: " if str(where) else ""
    if not isinstance(name, str):
        raise InputError(f"{prefix}{field}: {name!r} is not a name")
    bad = (
        not name
        or name in (".", "..")
        or any(sep in name for sep in ("/", "\\", "\0"))
        or Path(name).is_absolute()
    )
    if bad:
        raise InputError(
            f"{prefix}{field}: {name!r} is not a plain name (one path component, no '/', "
            "'..' or absolute path)"
        )
    return name


def inside(root: str | os.PathLike, path: str | os.PathLike, field: str) -> Path:
    """``path`` if it resolves (links followed) inside ``root``, else an ``InputError`` naming
    ``field``, the path and where it leads."""
    path = Path(path)
    real, base = path.resolve(), Path(root).resolve()
    if real != base and base not in real.parents:
        raise InputError(
            f"{path}: {field} leads to {real}, outside {root}: a dataset's files must lie "
            "inside its root"
        )
    return path
