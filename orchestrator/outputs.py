"""Where a command may write: checked before anything is written.

Every command that writes (`run`, `compare`, `sweep`, `plot`, `scenario random`) checks
its output path first, so a bad ``--out`` is refused with exit code 2 and one line, and
no half-made directory is left behind. Writability is asked of the kernel with
``os.access`` on the nearest existing directory, which knows read-only mounts, immutable
folders and permissions, and writes nothing (a probe file would).
"""

from __future__ import annotations

import os
from pathlib import Path


class OutputError(ValueError):
    """An output path that cannot be written; the message names it and why."""


def _writable_directory(path: Path, option: str, shown: Path) -> None:
    """The nearest existing one of ``path`` and its ancestors is a writable directory."""
    anchor = path
    while not anchor.exists() and anchor != anchor.parent:
        anchor = anchor.parent
    if not anchor.is_dir():
        raise OutputError(f"{option} {shown}: {anchor} is a file, so nothing can be created "
                          "under it")
    if not os.access(anchor, os.W_OK | os.X_OK):
        raise OutputError(f"{option} {shown}: {anchor} is not writable (read-only file system, "
                          "immutable folder or permissions)")


def check_output_dir(path: str | Path, option: str = "--out") -> Path:
    """A directory the command may create or write into (OutputError otherwise)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{option} {path}: is an existing file, not a directory")
    _writable_directory(path, option, path)
    return path


def check_output_file(path: str | Path, option: str = "--out", replace: bool = False) -> Path:
    """A file the command may create (or replace, with ``replace``); OutputError otherwise."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{option} {path}: is a directory; give a file name")
    if path.exists() and not replace:
        raise OutputError(f"{option} {path}: exists; pass --force to replace it")
    _writable_directory(path.parent, option, path)
    return path
