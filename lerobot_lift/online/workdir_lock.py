"""``<workdir>/lift-dagger.<role>.lock``: one ``lift-dagger`` run per process role and workdir.

Two runs on one workdir overwrite each other's state (the second learner's resume step deleted the first
one's trace). Its own imports are the standard library and fsutil's flock (no torch, no LeRobot): a process
that loads it without the package root (whose import brings in both) takes or tests the lock cheaply.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

from lerobot_lift.data.fsutil import try_flock

logger = logging.getLogger(__name__)


class WorkdirLockedError(RuntimeError):
    """Another ``lift-dagger`` run already drives this process (actor or learner) in the workdir."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by another user
        return True
    return True


class WorkdirLock:
    """``<workdir>/lift-dagger.<role>.lock``: one run per process role (actor, learner) and workdir.

    An exclusive ``flock`` on the file is the lock, the holder's pid inside it is for the messages. The
    kernel drops the ``flock`` when every holder is gone (the run's actor and learner inherit it), so a
    killed run never blocks its restart: its lock is stale and is taken over with a log line. One lock
    per role, so that ``--only actor`` and ``--only learner`` can still run side by side.

    Raw ``flock`` on purpose, not ``filelock`` (which the dataset's :class:`~lerobot_lift.data.fsutil.WriterLock`
    uses): the locked descriptor :attr:`fd` is handed to the spawned actor and learner (``subprocess.Popen``'s
    ``pass_fds`` in :func:`lerobot_lift.online.dagger.run`), so the lock outlives a killed ``lift-dagger`` for as
    long as its children run. ``filelock`` keeps its descriptor private and closes it on release or garbage
    collection; it has no descriptor to pass down.
    """

    def __init__(self, root: Path, role: str):
        self.path = Path(root) / f"lift-dagger.{role}.lock"
        self.role = role
        self.fd: int | None = None

    def acquire(self) -> None:
        fd, locked = try_flock(self.path)
        if not locked:
            holder = _read_pid(fd)
            os.close(fd)
            raise WorkdirLockedError(
                f"{self.path.parent} is in use: lift-dagger pid {holder if holder is not None else '?'} "
                f"(or the {self.role} it started) runs its {self.role} (lock {self.path}). Two runs on "
                "one workdir would overwrite each other's state; stop that run first or use another workdir."
            )
        previous = _read_pid(fd)
        if previous is not None and previous != os.getpid():
            state = "not running" if not _pid_alive(previous) else "running, but no longer holding it"
            logger.warning(f"Taking over the stale lock {self.path} of pid {previous} ({state})")
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.fd = fd

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            os.ftruncate(self.fd, 0)  # an empty lock file: released cleanly, nothing stale
            fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)
        self.fd = None


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 64, 0).decode().strip()
        return int(text) if text else None
    except (OSError, ValueError):
        return None


@contextlib.contextmanager
def workdir_locks(root: Path, roles: Sequence[str]) -> Iterator[list[WorkdirLock]]:
    """Hold the locks of ``roles`` (all or none), released on exit."""
    locks: list[WorkdirLock] = []
    try:
        for role in roles:
            lock = WorkdirLock(root, role)
            lock.acquire()
            locks.append(lock)
        yield locks
    finally:
        for lock in reversed(locks):
            lock.release()
