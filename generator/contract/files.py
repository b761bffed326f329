"""Atomic file writing: outputs are written under a temporary name in a private folder and
renamed only when complete, so a failure (an error, Ctrl-C, SIGTERM, a full disk) never leaves
a partial file; a killed run's leftovers are swept by the next write."""
from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import tempfile
import threading
from pathlib import Path

from generator.contract.errors import InputError

# Temporaries of outputs being written now: a SIGTERM handler removes them before the process
# dies (SIGINT unwinds as KeyboardInterrupt through atomic_path's own cleanup).
_ACTIVE: set[Path] = set()
_LOCK = threading.Lock()
_STALE = re.compile(r"\.(?P<name>.+)\.(?P<pid>\d+)\.[A-Za-z0-9_]{8}")


def _remove(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True) if path.is_dir() and not path.is_symlink() else \
        path.unlink(missing_ok=True)


def _on_sigterm(signum, frame) -> None:
    with _LOCK:
        active = list(_ACTIVE)
    for tmp in active:
        _remove(tmp)
    raise SystemExit(128 + signum)   # unwinds: other partial outputs are removed by their finally blocks


def _install_sigterm_handler() -> None:
    """Once, from the main thread, and only where SIGTERM would kill the process outright: a
    program with its own handler (a training's StopFlag saves and stops) keeps its own."""
    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        try:
            signal.signal(signal.SIGTERM, _on_sigterm)
        except ValueError:
            pass


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True   # someone else's process (or a number no pid can be): leave it
    return True


def sweep_stale(parent: Path, name: str | None = None) -> list[Path]:
    """Remove ``.NAME.<pid>.<random>`` temporaries in ``parent`` (of output ``name`` only, if
    given) whose process is gone (a SIGKILL leaves them; no handler can run). Returns them."""
    removed = []
    try:
        entries = list(parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        m = _STALE.fullmatch(entry.name)
        if m and name in (None, m.group("name")) and not _pid_alive(int(m.group("pid"))):
            try:
                if entry.is_symlink() or not entry.is_dir():
                    continue   # ours are always private folders; anything else is not ours to remove
                shutil.rmtree(entry)
                removed.append(entry)
            except OSError:
                pass
    return removed


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None):
    """Yield a temporary path; rename it onto ``path`` on success.

    Works for files and for folders (whatever the body creates at the yielded path). The
    temporary keeps the final suffix so that tools choosing a format by extension work.
    It lies in a private folder ``.NAME.<pid>.<random>`` (mode 0700, made by mkdtemp) beside
    ``path``: no other user can put a symlink where the body opens its file by name. On
    SIGTERM the temporary is removed before the process exits (status 143); temporaries left
    by a SIGKILLed run are swept by the next atomic write into that folder.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(path, f"output folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise InputError(path, f"output folder {parent} is not writable")
    suffix = path.suffix if suffix is None else suffix
    if path.is_dir() and suffix:
        raise InputError(path, "is a folder; give the output file a name")
    sweep_stale(parent)   # any output's leftovers: a later good run into the folder removes them
    _install_sigterm_handler()
    private = Path(tempfile.mkdtemp(prefix=f".{path.name}.{os.getpid()}.", dir=parent))
    if not _STALE.fullmatch(private.name):   # mkdtemp's random part is 8 characters of [a-z0-9_]
        private.rmdir()
        raise RuntimeError(f"unexpected temporary name {private.name}")
    tmp = private / (path.name if path.name.endswith(suffix) else path.name + suffix)
    with _LOCK:
        _ACTIVE.add(private)
    try:
        yield tmp
        if path.is_dir() and not path.is_symlink():
            if not tmp.is_dir():   # never delete a folder to put a file in its place
                raise InputError(path, "is a folder; give the output file a name")
            shutil.rmtree(path)    # a folder output replaces the previous one
        os.replace(tmp, path)
    finally:
        with _LOCK:
            _ACTIVE.discard(private)
        shutil.rmtree(private, ignore_errors=True)
