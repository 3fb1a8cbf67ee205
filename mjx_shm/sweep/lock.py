"""One writer per output folder: an exclusive `fcntl.flock` on ``<folder>/sweep.lock``.

Why (issue 25): two sweeps into one folder both ran and overwrote each other's tables, and a
`--restart` moved a folder aside while another sweep was writing into it. The lock is held
for the whole run; the file holds the holder's pid, host and start time for the refusal
message. A lock of a dead process is free by construction (the kernel drops a process's
flocks when it exits, SIGKILL included), so a stale file is simply taken over.
The file is removed on release; `_acquire` re-checks that the path still names the file it
locked, so a writer that locked a file just unlinked by the previous holder tries again.
The file is opened without following links and must be a regular file (issue 32).
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import stat
import time
from pathlib import Path

LOCK_NAME = "sweep.lock"


class FolderLocked(ValueError):
    """Another live process holds the output folder (a user error: exit 2, one line)."""


def _holder(text: bytes | str) -> str:
    try:
        info = json.loads(text)
        return (f"pid {info.get('pid')} on {info.get('host')}, started {info.get('started')}"
                f" ({info.get('command', '')})")
    except (ValueError, AttributeError):
        return "an unknown process"


def _open(path: Path) -> int:
    """The lock file's descriptor: created if missing, never through a link (O_NOFOLLOW: a
    planted ``sweep.lock -> ~/thesis.tex`` would otherwise be truncated, issue 32), and only
    a regular file."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise FolderLocked(f"{path} is a symbolic link; a sweep's lock is a regular file "
                               f"it creates itself: remove the link") from None
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise FolderLocked(f"{path} is not a regular file; remove it")
    return fd


class FolderLock:
    """Exclusive lock on a folder; a context manager. `acquire` raises `FolderLocked`."""

    def __init__(self, folder: str | Path, command: str = "sweep"):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.command = command
        self._fd: int | None = None
        self.took_over: str | None = None       # the previous holder's line, if stale

    def acquire(self) -> "FolderLock":
        for _ in range(10):                     # only a racing release makes it loop
            fd = _open(self.path)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = _holder(os.pread(fd, 4096, 0))
                os.close(fd)
                raise FolderLocked(
                    f"{self.folder} is in use by another sweep ({holder}); wait "
                    f"for it to finish or stop it, or use another --out folder") from None
            try:
                same = os.fstat(fd).st_ino == os.lstat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)                        # locked a file its holder just unlinked
        else:
            raise FolderLocked(f"{self.folder}: could not lock {self.path}")
        old = os.pread(fd, 4096, 0)
        if old.strip():
            self.took_over = _holder(old)
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "command": self.command}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)    # unlink while locked: see module docstring
        finally:
            os.close(self._fd)
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> "FolderLock":
        return self.acquire() if not self.held else self

    def __exit__(self, *exc) -> None:
        self.release()
