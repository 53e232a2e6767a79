"""The errors transloc3d raises about what it is given: one base class, so that a caller (the
command line, a ROS node) can tell a problem with the input (a file, a value, a config key),
which it reports in one line, from a bug, which keeps its traceback.

``InputError`` is also a ``ValueError`` and ``MissingFileError`` a ``FileNotFoundError``, so
code that catches those keeps working.
"""

from __future__ import annotations


class Error(Exception):
    """Base of every error transloc3d raises about its input; the message names the file or
    field concerned."""


class InputError(Error, ValueError):
    """A value, a file's contents or a configuration that cannot be used."""


class MissingFileError(Error, FileNotFoundError):
    """A file or folder that is not there."""
