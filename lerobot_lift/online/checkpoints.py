"""The learner-to-actor checkpoint channel: atomic publish, verified load.

A published checkpoint is a directory ``step_<n>`` holding a LeRobot ``pretrained_model`` (config,
weights, processors) and a ``manifest.json`` with every file's size and SHA-256. Publishing copies into
a hidden temporary directory, fsyncs, writes the manifest last, renames the directory into place and
then atomically replaces the ``LATEST`` pointer. A reader only trusts a directory whose manifest exists
and whose files all match it, so a partial or corrupted checkpoint is never loaded.

The layout is plain files: the same channel works across machines on a shared filesystem, or by syncing
the directory (e.g. with the hub) -- a reader never sees a half-copied checkpoint as valid.

A synced channel is not trusted further than that: ``LATEST`` must name a ``step_<n>`` directory of the
channel, a manifest must list the checkpoint's config and be for the step its directory names. A
checkpoint the actor finds unfit (non-finite weights, other features, a failed dry run) is quarantined:
a ``QUARANTINE.json`` with the reason is written into its directory and no reader takes it again.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from lerobot_lift.data.fsutil import fsync_dir, fsync_file, write_json_beside, write_text_beside

logger = logging.getLogger(__name__)

MANIFEST = "manifest.json"
LATEST = "LATEST"
QUARANTINE = "QUARANTINE.json"
STEP_DIGITS = 9
# What LATEST may hold: a directory name of this channel, nothing with a separator or "..".
STEP_DIR = re.compile(rf"step_(\d{{{STEP_DIGITS}}})")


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
        self._warned: set[str] = set()  # refusals already logged: the actor polls the channel

    @staticmethod
    def dirname(step: int) -> str:
        if isinstance(step, bool) or not isinstance(step, int) or not 0 <= step < 10**STEP_DIGITS:
            raise ValueError(f"a checkpoint step must be an int in [0, 10**{STEP_DIGITS}), got {step!r}")
        return f"step_{step:0{STEP_DIGITS}d}"

    def _refuse(self, what: str) -> None:
        if what not in self._warned:
            self._warned.add(what)
            logger.warning("checkpoint channel %s: %s", self.root, what)

    def publish(self, pretrained_dir: str | Path, step: int, keep: int = 3) -> PublishedCheckpoint | None:
        """Copy a LeRobot ``pretrained_model`` directory into the channel as the newest checkpoint.

        None, with a warning, when ``step`` is quarantined: the same step again has the same weights.
        """
        src = Path(pretrained_dir)
        final = self.root / self.dirname(step)
        if (final / QUARANTINE).exists():
            self._refuse(f"{final.name} is quarantined; not republished")
            return None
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
        """The checkpoint if its manifest is present and every file matches it, else None.

        Also None for a quarantined checkpoint, and (logged once) for a directory or a file that is a link
        (out of the channel, perhaps), and for a manifest that lists no config, names a file outside the
        directory, or is for another step than the directory's name.
        """
        ckpt_dir = Path(ckpt_dir)
        if (ckpt_dir / QUARANTINE).exists():
            return None
        if ckpt_dir.is_symlink() or ckpt_dir.resolve().parent != self.root.resolve():
            self._refuse(f"{ckpt_dir.name}: a link out of the channel, not a checkpoint of it; refused")
            return None
        try:
            manifest = json.loads((ckpt_dir / MANIFEST).read_text())
            files = manifest["files"]
            if not isinstance(files, dict) or "pretrained_model/config.json" not in files:
                self._refuse(f"{ckpt_dir.name}: its manifest lists no pretrained_model/config.json; refused")
                return None
            step = manifest["step"]
            named = STEP_DIR.fullmatch(ckpt_dir.name)
            if isinstance(step, bool) or not isinstance(step, int) or named is None or int(named[1]) != step:
                self._refuse(f"{ckpt_dir.name}: its manifest is for step {step!r}; refused")
                return None
            for rel, meta in files.items():
                if Path(rel).is_absolute() or ".." in Path(rel).parts:
                    self._refuse(f"{ckpt_dir.name}: its manifest names {rel!r}, outside it; refused")
                    return None
                path = ckpt_dir / rel
                if any(p.is_symlink() for p in (path, *path.parents) if ckpt_dir in (p, *p.parents)):
                    self._refuse(f"{ckpt_dir.name}: {rel} is a link; refused")
                    return None
                if path.stat().st_size != meta["size"] or _sha256(path) != meta["sha256"]:
                    return None
            return PublishedCheckpoint(step, ckpt_dir / "pretrained_model", manifest["published_at"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return None

    def latest(self) -> PublishedCheckpoint | None:
        """The newest *valid* checkpoint: LATEST if it verifies, else the newest step directory that does.

        ``LATEST`` must hold the name of a ``step_<n>`` directory of this channel; anything else (a path,
        ``..``) is refused and logged.
        """
        try:
            name = (self.root / LATEST).read_text().strip()
            if STEP_DIR.fullmatch(name) is None:
                self._refuse(
                    f"LATEST holds {name[:100]!r}, not a step_<{STEP_DIGITS} digits> directory; ignored"
                )
            else:
                ckpt = self.verify(self.root / name)
                if ckpt is not None:
                    return ckpt
        except OSError:
            pass
        for path in sorted(self.root.glob("step_*"), reverse=True):
            if STEP_DIR.fullmatch(path.name) is None:
                continue
            ckpt = self.verify(path)
            if ckpt is not None:
                return ckpt
        return None

    def quarantine(self, ckpt: PublishedCheckpoint, reason: str) -> None:
        """Mark ``ckpt`` unfit, with ``reason``: no reader (a restarted actor included) takes it again."""
        ckpt_dir = self.root / self.dirname(ckpt.step)
        write_json_beside(
            ckpt_dir / QUARANTINE, {"step": ckpt.step, "reason": reason, "time": time.time()}, durable=True
        )
        logger.warning("checkpoint channel %s: quarantined %s: %s", self.root, ckpt_dir.name, reason)

    def quarantined(self, step: int) -> dict | None:
        """The quarantine record of ``step`` (its reason), or None."""
        try:
            return json.loads((self.root / self.dirname(step) / QUARANTINE).read_text())
        except (OSError, ValueError):
            return None

    def prune(self, keep: int) -> None:
        """Delete all but the newest ``keep`` step directories (and stale temporaries)."""
        steps = sorted(self.root.glob("step_*"))
        for path in steps[:-keep] if keep > 0 else []:
            shutil.rmtree(path, ignore_errors=True)
        for tmp in self.root.glob(".tmp_step_*"):
            if not tmp.name.endswith(f"_{os.getpid()}"):
                shutil.rmtree(tmp, ignore_errors=True)
