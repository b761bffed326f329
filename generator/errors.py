"""One exception type for bad user input, and atomic file writing.

Every loader raises ``InputError`` naming the file and the problem; the CLIs print its
message on one line and exit with status 2. Outputs are written under a temporary name
and renamed only when complete, so a failure never leaves a partial file.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path


class InputError(ValueError):
    """A user-supplied file or value is unusable. ``str(err)`` is one line: 'PATH: problem'."""

    def __init__(self, source: str | os.PathLike | None, problem: str):
        self.source = None if source is None else str(source)
        self.problem = " ".join(str(problem).split())
        super().__init__(self.problem if source is None else f"{self.source}: {self.problem}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None):
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    Works for files and for folders (whatever the body creates at the yielded path). The
    temporary keeps the final suffix so that tools choosing a format by extension work.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(path, f"output folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise InputError(path, f"output folder {parent} is not writable")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix if suffix is not None else path.suffix,
                               dir=parent)
    os.close(fd)
    os.unlink(tmp)
    tmp = Path(tmp)
    if path.is_dir() and (suffix if suffix is not None else path.suffix):
        raise InputError(path, "is a folder; give the output file a name")
    try:
        yield tmp
        if path.is_dir() and not path.is_symlink():
            if not tmp.is_dir():   # never delete a folder to put a file in its place
                raise InputError(path, "is a folder; give the output file a name")
            shutil.rmtree(path)    # a folder output replaces the previous one
        os.replace(tmp, path)
    finally:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp.exists():
            tmp.unlink()
