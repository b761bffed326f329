"""Atomic file writing: outputs are written under a temporary name in a private folder and
renamed only when complete, so a failure (an error, Ctrl-C, SIGTERM, a full disk) never leaves
a partial file; a killed run's leftovers are swept by the next write."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import stat
import tempfile
import threading
from pathlib import Path

from generator.contract.errors import InputError

# Temporaries of outputs being written now; whatever an interrupted command leaves in this set
# is removed by ``remove_active`` before it exits.
_ACTIVE: set[Path] = set()
_LOCK = threading.Lock()
# A temporary's private folder has a name only this project makes: ``.dance2video-partial.<pid>.<8>``
# (a user's ``.photos.2023.holidays`` must never look like one).
TEMP_PREFIX = ".dance2video-partial."
_STALE = re.compile(re.escape(TEMP_PREFIX) + r"(?P<pid>\d+)\.[A-Za-z0-9_]{8}")
STALE_SECONDS = 15 * 60  # a dead writer's temporary is swept only once it is this old


class Interrupted(SystemExit):
    """SIGTERM (or another stop signal) in the middle of a command: it unwinds like an error
    (every ``finally`` removes its partial output), and exits 128 + the signal if nobody
    catches it. Not an ``Exception``, so no ``except Exception`` swallows it."""

    def __init__(self, signum: int):
        super().__init__(128 + signum)
        self.signum = signum


def remove_active() -> None:
    """Remove the temporaries of outputs still being written (a command that is stopping)."""
    with _LOCK:
        active = list(_ACTIVE)
    for tmp in active:
        _remove(tmp)


def _remove(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True) if path.is_dir() and not path.is_symlink() else path.unlink(missing_ok=True)


stop_signal: int | None = None  # the stop signal this process received, if any


def _on_sigterm(signum, frame) -> None:
    global stop_signal
    stop_signal = signum
    # Raise, not remove first: an encoder still closing its file into the temporary would then
    # fail with an OSError and the command would end as if the input were bad (status 2).
    raise Interrupted(signum)


def install_stop_handler() -> None:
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
        return True  # someone else's process (or a number no pid can be): leave it
    return True


def _newest_mtime(folder: Path) -> float:
    newest = folder.lstat().st_mtime
    for entry in folder.iterdir():
        newest = max(newest, entry.lstat().st_mtime)
    return newest


def sweep_stale(parent: Path, min_age: float = STALE_SECONDS) -> list[Path]:
    """Remove the private temporary folders in ``parent`` that this project made
    (``.dance2video-partial.<pid>.<random>``, a real folder of this user, mode 0700) whose
    process is gone and which nothing touched for ``min_age`` seconds (a SIGKILL leaves them;
    no handler can run). Anything else is left alone. Returns what was removed."""
    import time

    removed = []
    try:
        entries = list(parent.iterdir())
    except OSError:
        return removed
    now = time.time()
    for entry in entries:
        m = _STALE.fullmatch(entry.name)
        if not m or _pid_alive(int(m.group("pid"))):
            continue
        try:
            st = entry.lstat()
            if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o777 != 0o700:
                continue  # ours are always private folders of this user
            if now - _newest_mtime(entry) < min_age:
                continue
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
    It lies in a private folder ``.dance2video-partial.<pid>.<random>`` (mode 0700, made by
    mkdtemp) beside ``path``: no other user can put a symlink where the body opens its file by
    name. On SIGTERM the command unwinds (``Interrupted``) and the temporary is removed before
    the process exits (status 143); temporaries left by a SIGKILLed run are swept by a later
    atomic write into that folder once they are old (``STALE_SECONDS``).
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
    sweep_stale(parent)  # old leftovers of killed runs: a later good run into the folder removes them
    install_stop_handler()
    private = Path(tempfile.mkdtemp(prefix=f"{TEMP_PREFIX}{os.getpid()}.", dir=parent))
    if not _STALE.fullmatch(private.name):  # mkdtemp's random part is 8 characters of [a-z0-9_]
        private.rmdir()
        raise RuntimeError(f"unexpected temporary name {private.name}")
    tmp = private / (path.name if path.name.endswith(suffix) else path.name + suffix)
    with _LOCK:
        _ACTIVE.add(private)
    try:
        yield tmp
        if path.is_dir() and not path.is_symlink():
            if not tmp.is_dir():  # never delete a folder to put a file in its place
                raise InputError(path, "is a folder; give the output file a name")
            shutil.rmtree(path)  # a folder output replaces the previous one
        os.replace(tmp, path)
    finally:
        with _LOCK:
            _ACTIVE.discard(private)
        shutil.rmtree(private, ignore_errors=True)
