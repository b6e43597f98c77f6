"""The learner-to-actor checkpoint channel: atomic publish, verified load.

A published checkpoint is a directory ``step_<n>`` holding a LeRobot ``pretrained_model`` (config,
weights, processors) and a ``manifest.json`` with every file's size and SHA-256. Publishing copies into
a hidden temporary directory, fsyncs, writes the manifest last, renames the directory into place and
then atomically replaces the ``LATEST`` pointer. A reader only trusts a directory whose manifest exists
and whose files all match it, so a partial or corrupted checkpoint is never loaded.

The layout is plain files: the same channel works across machines on a shared filesystem, or by syncing
the directory (e.g. with the hub) -- a reader never sees a half-copied checkpoint as valid.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from lerobot_lift.data.fsutil import fsync_dir, fsync_file, write_text_beside

MANIFEST = "manifest.json"
LATEST = "LATEST"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class PublishedCheckpoint:
    step: int
    path: Path  # the pretrained_model directory to load from
    published_at: float


class CheckpointChannel:
    """Checkpoints flowing from the learner (``publish``) to the actor (``latest``)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    @staticmethod
    def dirname(step: int) -> str:
        return f"step_{step:09d}"

    def publish(self, pretrained_dir: str | Path, step: int, keep: int = 3) -> PublishedCheckpoint:
        """Copy a LeRobot ``pretrained_model`` directory into the channel as the newest checkpoint."""
        src = Path(pretrained_dir)
        final = self.root / self.dirname(step)
        if final.exists():  # republishing a step (e.g. after a learner restart) is a no-op
            ckpt = self.verify(final)
            if ckpt is not None:
                self._point_latest(final)
                return ckpt
            shutil.rmtree(final)
        tmp = self.root / f".tmp_{self.dirname(step)}_{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        model_dir = tmp / "pretrained_model"
        shutil.copytree(src, model_dir)
        files = {}
        for path in sorted(p for p in model_dir.rglob("*") if p.is_file()):
            fsync_file(path)
            files[str(path.relative_to(tmp))] = {"size": path.stat().st_size, "sha256": _sha256(path)}
        manifest = {"step": step, "published_at": time.time(), "files": files}
        write_text_beside(tmp / MANIFEST, json.dumps(manifest, indent=1), durable=True)
        os.rename(tmp, final)
        fsync_dir(self.root)
        self._point_latest(final)
        self.prune(keep)
        return PublishedCheckpoint(step, final / "pretrained_model", manifest["published_at"])

    def _point_latest(self, ckpt_dir: Path) -> None:
        write_text_beside(self.root / LATEST, ckpt_dir.name, durable=True)

    def verify(self, ckpt_dir: str | Path) -> PublishedCheckpoint | None:
        """The checkpoint if its manifest is present and every file matches it, else None."""
        ckpt_dir = Path(ckpt_dir)
        try:
            manifest = json.loads((ckpt_dir / MANIFEST).read_text())
            for rel, meta in manifest["files"].items():
                path = ckpt_dir / rel
                if path.stat().st_size != meta["size"] or _sha256(path) != meta["sha256"]:
                    return None
            return PublishedCheckpoint(
                int(manifest["step"]), ckpt_dir / "pretrained_model", manifest["published_at"]
            )
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def latest(self) -> PublishedCheckpoint | None:
        """The newest *valid* checkpoint: LATEST if it verifies, else the newest step directory that does."""
        try:
            pointed = self.root / (self.root / LATEST).read_text().strip()
            ckpt = self.verify(pointed)
            if ckpt is not None:
                return ckpt
        except OSError:
            pass
        for path in sorted(self.root.glob("step_*"), reverse=True):
            ckpt = self.verify(path)
            if ckpt is not None:
                return ckpt
        return None

    def prune(self, keep: int) -> None:
        """Delete all but the newest ``keep`` step directories (and stale temporaries)."""
        steps = sorted(self.root.glob("step_*"))
        for path in steps[:-keep] if keep > 0 else []:
            shutil.rmtree(path, ignore_errors=True)
        for tmp in self.root.glob(".tmp_step_*"):
            if not tmp.name.endswith(f"_{os.getpid()}"):
                shutil.rmtree(tmp, ignore_errors=True)
