"""Crash-safe file primitives: write-then-rename, and one writer per dataset.

A reader must never see half a file. Everything is first written to a staging directory inside
``images/`` (LeRobot's own scratch space: its loaders never read it and ``push_to_hub`` skips it) and
then renamed into place; a rename within one filesystem is atomic, so a file is either absent or whole.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import filelock
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

STAGING_DIR = "images/.lift_staging"


def staging_dir(root: Path) -> Path:
    path = Path(root) / STAGING_DIR
    path.mkdir(parents=True, exist_ok=True)
    return path


def staging_path(root: Path, name: str) -> Path:
    """A fresh path in the staging directory (unique, so concurrent writers never collide)."""
    return staging_dir(root) / f"{uuid.uuid4().hex}-{name}"


def fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # not every filesystem allows opening a directory
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def publish(src: Path, dst: Path, durable: bool = True) -> None:
    """Atomically move a finished file ``src`` to ``dst`` (replacing it), optionally fsync'd first."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if durable:
        fsync_file(src)
    os.replace(src, dst)
    if durable:
        fsync_dir(dst.parent)


def write_bytes(root: Path, dst: Path, data: bytes, durable: bool = True) -> None:
    tmp = staging_path(root, dst.name)
    tmp.write_bytes(data)
    publish(tmp, dst, durable)


def write_json(root: Path, dst: Path, obj: Any, durable: bool = True) -> None:
    write_bytes(root, dst, json.dumps(obj, indent=4, ensure_ascii=False).encode(), durable)


def _staged_beside(dst: Path) -> Path:
    """A fresh hidden path next to ``dst`` (same filesystem, so a rename or link to ``dst`` is atomic)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    return dst.parent / f".{dst.name}.{uuid.uuid4().hex}.tmp"


def write_text_beside(dst: Path, text: str, durable: bool = False) -> None:
    """Atomically write ``text`` to ``dst`` outside a dataset, staging it in the same directory."""
    tmp = _staged_beside(dst)
    try:
        tmp.write_text(text)
        publish(tmp, dst, durable)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a full disk leaves no stray partial beside the good file
        raise


def create_text_beside(dst: Path, text: str) -> bool:
    """Create ``dst`` holding ``text`` whole, unless it exists: False then, and ``dst`` is left as it is.

    Written aside and hard-linked into place, so of two creators one wins and a kill leaves no half file.
    Where the filesystem has no hard links (FAT, some network mounts) it is an exclusive create instead,
    whole unless the process dies mid-write.
    """
    tmp = _staged_beside(dst)
    try:
        tmp.write_text(text)
        fsync_file(tmp)
        try:
            os.link(tmp, dst)
        except FileExistsError:
            return False
        except OSError as e:
            if e.errno not in NO_HARD_LINKS:
                raise
            return _create_exclusive(dst, text)
        fsync_dir(dst.parent)
        return True
    finally:
        tmp.unlink(missing_ok=True)


NO_HARD_LINKS = {errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.ENOSYS, errno.EXDEV}


def _create_exclusive(dst: Path, text: str) -> bool:
    try:
        fd = os.open(dst, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    fsync_dir(dst.parent)
    return True


def write_json_beside(dst: Path, obj: Any, durable: bool = False) -> None:
    write_text_beside(dst, json.dumps(obj, indent=4), durable)


def write_parquet(root: Path, dst: Path, table: pa.Table, durable: bool = True) -> None:
    tmp = staging_path(root, dst.name)
    pq.write_table(table, tmp, compression="snappy", use_dictionary=True)
    publish(tmp, dst, durable)


def try_flock(path: Path) -> tuple[int, bool]:
    """Open (creating) ``path`` and try an exclusive, non-blocking ``flock``: ``(fd, locked)``. When another
    process holds it, ``locked`` is False and the caller still owns ``fd`` (to read who holds it, then close)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        if e.errno in (errno.EAGAIN, errno.EACCES):
            return fd, False
        os.close(fd)
        raise
    return fd, True


@contextlib.contextmanager
def exclusive(path: Path, on_wait: Callable[[str], None] | None = None) -> Iterator[None]:
    """Hold a blocking ``flock`` on ``path`` (created) for the block: one process at a time does what it
    guards, the others wait (``on_wait`` is told once). The kernel drops it when its holder dies."""
    fd, locked = try_flock(path)
    try:
        if not locked:
            if on_wait is not None:
                on_wait(f"waiting for another process holding {path}")
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


# Inside the dataset, where huggingface_hub's uploads never look (DEFAULT_IGNORE_PATTERNS).
LOCK_FILE = Path(".cache") / "huggingface" / "lift-writer.lock"


class WriterLock:
    """An exclusive, non-blocking lock that says "a recorder is writing this dataset".

    It is an ``flock`` (``filelock.FileLock``, timeout 0) on a file inside the dataset,
    ``.cache/huggingface/lift-writer.lock`` (a folder the hub's uploads skip), so every path to the dataset (a bind
    mount of its root, a symlink, another container's mount) locks the same file. The kernel drops it when the
    holder dies, so a killed recorder never blocks its restart. The holder writes its pid into the file, for the
    refusal's message. No soft-lock fallback where the filesystem has no ``flock``: a marker file would outlive a
    killed recorder, so the lock fails there instead.
    """

    def __init__(self, root: Path):
        self.root = Path(root)
        self.path = self.root / LOCK_FILE
        self._lock = filelock.FileLock(
            self.path,
            timeout=0,
            thread_local=False,  # a recorder may be finalized from another thread than the one that opened it
            fallback_to_soft=False,
            on_acquired=_write_pid,
        )

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not self._lock.is_locked:  # filelock's locks are reentrant: a second acquire here is refused too
            with contextlib.suppress(filelock.Timeout):
                self._lock.acquire()
                return
        holder = _read_pid(self.path)
        held = f"is held by pid {holder}" if holder is not None else "is held"
        raise RuntimeError(
            f"Another process is already recording into this dataset (lock {self.path} {held}). "
            "Only one ForceEpisodeRecorder may write a dataset at a time."
        )

    def release(self) -> None:
        with contextlib.suppress(OSError):
            self._lock.release(force=True)

    @property
    def held(self) -> bool:
        return self._lock.is_locked


def _write_pid(fd: int) -> None:
    """The new holder's pid into the lock file, through the locked descriptor."""
    os.ftruncate(fd, 0)
    os.pwrite(fd, str(os.getpid()).encode(), 0)


def _read_pid(path: Path) -> int | None:
    try:
        text = path.read_text().strip()
        return int(text) if text else None
    except (OSError, ValueError):
        return None


class ImageWriteError(OSError):
    """A camera frame could not be written; ``errno`` and ``filename`` are the failed write's."""


class ImageFiles:
    """Camera frames written as image files, in background threads, with no failure swallowed.

    LeRobot's ``write_image`` (and so its ``AsyncImageWriter``) logs a failed write and goes on, so a full
    disk leaves an episode with missing frames. Here a failed write is kept (its image in memory) and
    raised as :class:`ImageWriteError` naming the frame and the path, from the next :meth:`check` (the
    recorder's next ``add_frame`` or ``save_episode``); every check first retries the kept writes, so once
    space is freed the same call goes through and nothing is lost.
    """

    def __init__(self, threads: int = 4):
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="lift-images") if threads > 0 else None
        self._pending: dict[Path, tuple[Future, Any, int, str]] = {}
        self._failed: dict[Path, tuple[Any, int, str, OSError]] = {}

    def save(self, image: Any, path: Path, compress_level: int, where: str) -> None:
        """Write ``image`` to ``path``; ``where`` (e.g. "frame 3 of episode 0") names it in an error."""
        if self._pool is None:
            try:
                _write_image(image, path, compress_level)
            except OSError as e:  # raised at this very frame: the caller does not add it
                raise _write_error(e, where, path) from e
            return
        self._pending[path] = (
            self._pool.submit(_write_image, image, path, compress_level),
            image,
            compress_level,
            where,
        )

    def check(self) -> None:
        """Retry the failed writes; raise :class:`ImageWriteError` for the first that fails again."""
        for path, (future, image, level, where) in list(self._pending.items()):
            if future.done():
                del self._pending[path]
                error = future.exception()
                if error is not None:
                    if not isinstance(error, OSError):
                        raise error
                    self._failed[path] = (image, level, where, error)
        for path, (image, level, where, _) in list(self._failed.items()):
            try:
                _write_image(image, path, level)
            except OSError as e:
                self._failed[path] = (image, level, where, e)
                raise _write_error(e, where, path) from e
            del self._failed[path]

    def wait(self) -> None:
        """Every write done (or raised, as :meth:`check`)."""
        for future, *_ in list(self._pending.values()):
            with contextlib.suppress(Exception):  # collected by check()
                future.result()
        self.check()

    def cancel(self) -> None:
        """Forget every write (the episode is discarded): wait for those running, keep no failure."""
        for future, *_ in list(self._pending.values()):
            with contextlib.suppress(Exception):
                future.result()
        self._pending.clear()
        self._failed.clear()

    def stop(self) -> None:
        self.cancel()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


def _write_error(error: OSError, where: str, path: Path) -> ImageWriteError:
    return ImageWriteError(
        error.errno,
        f"{where}: could not write its image ({error.strerror or error}); the episode is kept: free the "
        "space and call add_frame() or save_episode() again",
        str(path),
    )


def _write_image(image: Any, path: Path, compress_level: int) -> None:
    """LeRobot's png/tiff encoding (``write_image``), with errors raised instead of logged."""
    from lerobot.datasets.image_writer import image_array_to_pil_image, save_kwargs_for_path

    img = image_array_to_pil_image(image) if isinstance(image, np.ndarray) else image
    img.save(path, **save_kwargs_for_path(Path(path), compress_level))
