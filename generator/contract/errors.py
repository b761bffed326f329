"""One exception type for bad user input, and keeping native libraries off stderr.

Every loader raises ``InputError`` naming the file and the problem; the CLIs print its
message on one line and exit with status 2 (atomic writing is in generator.contract.files).
"""

from __future__ import annotations

import contextlib
import os


class InputError(ValueError):
    """A user-supplied file or value is unusable. ``str(err)`` is one line: 'PATH: problem'."""

    def __init__(self, source: str | os.PathLike | None, problem: str):
        self.source = None if source is None else str(source)
        self.problem = " ".join(str(problem).split())
        super().__init__(self.problem if source is None else f"{self.source}: {self.problem}")


@contextlib.contextmanager
def quiet_native_stderr():
    """Silence file descriptor 2 for the block: native libraries (libsndfile's mp3 resync notes,
    MediaPipe's C++ logs) write there directly, which would break the one-line errors."""
    import sys

    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
