"""Files and directories only their owner can read (session files, recovered files, CAN exports).

Modes are set explicitly (``fchmod`` / ``chmod`` after creation), so the process's umask
can neither widen nor narrow them: files 0600 (:data:`FILE_MODE`), directories 0700
(:data:`DIR_MODE`). A directory that already exists is left as it is (it may be shared,
e.g. ``/tmp``): only the ones created here get 0700.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import BinaryIO, Literal, TextIO, cast, overload

#: Mode of a created file: read and write by the owner only.
FILE_MODE = 0o600
#: Mode of a created directory: the owner only.
DIR_MODE = 0o700


def make_private_dirs(path: Path) -> None:
    """Create ``path`` and its missing parents, each 0700; raises :class:`OSError` as ``mkdir`` does."""
    missing: list[Path] = []
    here = path
    while not here.exists():
        missing.append(here)
        if here.parent == here:
            break
        here = here.parent
    for directory in reversed(missing):
        try:
            directory.mkdir(mode=DIR_MODE)
        except FileExistsError:
            if not directory.is_dir():
                raise
            continue
        os.chmod(directory, DIR_MODE)
    if not path.is_dir():
        raise NotADirectoryError(20, "Not a directory", str(path))


@overload
def create_private(path: Path, *, text: Literal[False] = False) -> BinaryIO: ...
@overload
def create_private(path: Path, *, text: Literal[True]) -> TextIO: ...


def create_private(path: Path, *, text: bool = False) -> BinaryIO | TextIO:
    """Create ``path`` (it must not exist: ``FileExistsError``) 0600 and open it for writing.

    ``text`` opens it as ASCII text with ``\\n`` line ends (a candump log), else binary.
    """
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, FILE_MODE)
    try:
        os.fchmod(fd, FILE_MODE)
        if text:
            return cast(TextIO, os.fdopen(fd, "w", encoding="ascii", newline="\n"))
        return cast(BinaryIO, os.fdopen(fd, "wb"))
    except BaseException:
        os.close(fd)
        raise
