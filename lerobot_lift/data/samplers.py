"""Batch samplers over a :class:`~lerobot_lift.data.mixing.LIFTMixedDataset`: symmetric and adaptive.

Both yield flat indices in blocks of ``batch_size`` (the DataLoader's ``batch_size``), so each batch's
offline/online composition is decided as a whole:

- :class:`SymmetricMixSampler` (RLPD): exactly ``round(online_ratio * batch_size)`` online samples per
  batch (1:1 by default); a ratio that does not divide the batch is met exactly over consecutive batches.
- :class:`AdaptiveMixSampler` (SOP): each sample is online with probability ``w_on``, with
  ``w_on = exp(a*l_on) / (exp(a*l_on) + exp(l_off))`` over sliding-window means of the per-source
  losses of the last ``window`` learner steps, clipped to ``[w_min, w_max]``. Losses arrive through
  :mod:`lerobot_lift.data.feedback`.

Shared behaviour:

- **Episode-aware** like LeRobot's ``EpisodeAwareSampler`` (which draws the offline stream: shuffled
  epochs, ``drop_n_first_frames`` / ``drop_n_last_frames``); online frames are drawn uniformly (with
  replacement, as from a replay buffer) from the valid frames of the D_f episodes loaded so far.
- **Growing D_f**: before drawing a batch, the sampler loads D_f episodes committed since the last
  batch (``refresh_every``), so a new episode can be sampled from the very next batch.
- **Deterministic**: batch ``g`` is a pure function of ``(seed, g)``, the offline cursor, the number
  of D_f episodes and ``w_on``. Every rank of a multi-GPU run draws the same global sequence, which
  accelerate's ``BatchSamplerShard`` splits disjointly.
- **Exact resume**: :meth:`state_dict` is taken at the first batch not yet consumed by training and
  records the batches already drawn ahead (DataLoader prefetch), which are redrawn identically after
  :meth:`load_state_dict`.
- **Infinite**: iteration never ends (LeRobot's loop cycles the loader anyway), so a growing D_f never
  forces a new epoch and DataLoader workers never restart.

The sampler runs in the main process (DataLoader workers only receive indices), so it always uses the
current ``w_on`` and D_f size; only batches already prefetched were drawn with slightly older values.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import OrderedDict, deque
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from lerobot.datasets.sampler import EpisodeAwareSampler

from lerobot_lift.data import feedback
from lerobot_lift.data.mixing import LIFTMixedDataset
from lerobot_lift.keys import LOSS_OFFLINE, LOSS_ONLINE, SOURCE_LOSS_KEYS

logger = logging.getLogger(__name__)

STATE_VERSION = 1
# Batches drawn ahead of training that a checkpoint can replay (prefetch depth x ranks is far below).
MAX_INFLIGHT = 4096


# ----- The adaptive ratio -----------------------------------------------------------------------------


def adaptive_online_weight(
    l_off: float, l_on: float, alpha: float = 1.5, w_min: float = 0.2, w_max: float = 0.8
) -> float:
    """SOP's ``w_on = exp(a*l_on) / (exp(a*l_on) + exp(l_off))``, clipped to ``[w_min, w_max]``.

    Computed as the equivalent ``1 / (1 + exp(l_off - a*l_on))``, which cannot overflow.
    """
    z = l_off - alpha * l_on
    w = 1.0 / (1.0 + math.exp(z)) if z < 700 else 0.0
    return min(max(w, w_min), w_max)


class SourceLossWindows:
    """Sliding-window means of ``loss_offline`` / ``loss_online`` over the last ``window`` steps.

    Losses published during a step are held as pending and committed as one step when the next batch
    is drawn (a second publication in the same step replaces the first). A step that reports only one
    source leaves a gap in the other source's window; each mean is over the values present in the last
    ``window`` steps.
    """

    def __init__(self, window: int = 200):
        if window <= 0:
            raise ValueError(f"window must be positive, got {window}")
        self.window = window
        self.step = 0
        self._values: dict[str, deque[tuple[int, float]]] = {k: deque() for k in SOURCE_LOSS_KEYS}
        self._pending: dict[str, float] = {}
        self._lock = threading.Lock()

    def publish(self, losses: Mapping[str, float]) -> None:
        with self._lock:
            self._pending.update({k: float(v) for k, v in losses.items() if k in self._values})

    def commit(self) -> bool:
        """Turn the pending losses into one step; return whether there were any."""
        with self._lock:
            if not self._pending:
                return False
            self.step += 1
            for key, value in self._pending.items():
                self._values[key].append((self.step, value))
            self._pending.clear()
            for values in self._values.values():
                while values and values[0][0] <= self.step - self.window:
                    values.popleft()
            return True

    def mean(self, key: str) -> float | None:
        values = self._values[key]
        return sum(v for _, v in values) / len(values) if values else None

    def state_dict(self) -> dict[str, Any]:
        with self._lock:
            return {
                "window": self.window,
                "step": self.step,
                "values": {k: list(map(list, v)) for k, v in self._values.items()},
                "pending": dict(self._pending),
            }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        with self._lock:
            self.step = int(state["step"])
            for key, values in state["values"].items():
                self._values[key] = deque((int(s), float(v)) for s, v in values)
            self._pending = {k: float(v) for k, v in state.get("pending", {}).items()}


# ----- D_f frames -------------------------------------------------------------------------------------


class OnlineFrames:
    """Valid frames of the D_f episodes loaded so far, extended as episodes arrive (old ones untouched)."""

    def __init__(self, drop_n_first_frames: int = 0, drop_n_last_frames: int = 0):
        self.drop_first = drop_n_first_frames
        self.drop_last = drop_n_last_frames
        self._starts = np.empty(0, dtype=np.int64)
        self._cum = np.empty(0, dtype=np.int64)  # valid frames in episodes [0, e]

    @property
    def num_episodes(self) -> int:
        return len(self._starts)

    def num_valid(self, episodes: int | None = None) -> int:
        e = self.num_episodes if episodes is None else episodes
        return int(self._cum[e - 1]) if e > 0 else 0

    def extend(self, from_index: np.ndarray, to_index: np.ndarray) -> int:
        """Add the episodes of ``from_index``/``to_index`` past the ones already known."""
        known = self.num_episodes
        new_from, new_to = np.asarray(from_index[known:]), np.asarray(to_index[known:])
        if len(new_from) == 0:
            return 0
        starts = new_from + self.drop_first
        lengths = np.maximum(new_to - self.drop_last - starts, 0)
        for i in np.flatnonzero(lengths == 0):
            logger.warning(
                f"D_f episode {known + i} is too short for the frames dropped; it is never sampled"
            )
        offset = self._cum[-1] if known else 0
        self._starts = np.concatenate([self._starts, starts])
        self._cum = np.concatenate([self._cum, offset + np.cumsum(lengths)])
        return len(new_from)

    def frames(self, positions: np.ndarray, episodes: int) -> np.ndarray:
        """Absolute D_f frame of each valid position ``p`` in ``[0, num_valid(episodes))``."""
        cum = self._cum[:episodes]
        ep = np.searchsorted(cum, positions, side="right")
        before = np.where(ep > 0, cum[np.maximum(ep - 1, 0)], 0)
        return self._starts[ep] + (positions - before)


# ----- Samplers ---------------------------------------------------------------------------------------


@dataclass
class BatchRecord:
    """What a drawn batch depended on: enough to draw it again identically."""

    batch: int
    offline_cursor: int
    online_episodes: int
    w_on: float


class _OfflineStream:
    """LeRobot's EpisodeAwareSampler as an endless stream with a seekable cursor."""

    def __init__(self, sampler: EpisodeAwareSampler):
        self._sampler = sampler
        self.size = len(sampler)
        self.cursor = 0
        self._it: Iterator[int] | None = None

    def seek(self, cursor: int) -> None:
        epoch, start = divmod(int(cursor), self.size)
        self._sampler.load_state_dict({"epoch": epoch, "start_index": start})
        self._it = iter(self._sampler)
        self.cursor = int(cursor)

    def take(self, n: int) -> list[int]:
        if self._it is None:
            self.seek(self.cursor)
        out = []
        while len(out) < n:
            try:
                out.append(next(self._it))
            except StopIteration:
                self._it = iter(self._sampler)  # the next epoch: EpisodeAwareSampler advances it
        self.cursor += n
        return out


class MixSampler(torch.utils.data.Sampler[int]):
    """Shared machinery of the two samplers (see the module docstring)."""

    kind = "base"

    def __init__(
        self,
        dataset: LIFTMixedDataset,
        batch_size: int,
        *,
        seed: int = 0,
        drop_n_first_frames: int = 0,
        drop_n_last_frames: int = 0,
        shuffle: bool = True,
        refresh_every: int | None = 1,
        online_episodes: int | None = None,
    ):
        """
        Args:
            dataset: the mixed dataset to draw from.
            batch_size: the DataLoader's (per-process) batch size; batches are drawn whole.
            seed: with the batch index, the only source of randomness.
            drop_n_first_frames / drop_n_last_frames: frames never drawn at each episode's ends.
            shuffle: shuffle the offline epochs (the online draws are always random).
            refresh_every: look for new D_f episodes every this many batches (None: only on
                :meth:`refresh`, e.g. when several ranks must agree on D_f's size).
            online_episodes: start with only the first this many D_f episodes (None: all loaded).
        """
        if batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        self.dataset = dataset
        self.batch_size = batch_size
        self.seed = int(seed)
        self.refresh_every = refresh_every
        offline = dataset.offline
        self._offline = _OfflineStream(
            EpisodeAwareSampler(
                offline.meta.episodes["dataset_from_index"],
                offline.meta.episodes["dataset_to_index"],
                episode_indices_to_use=offline.episodes,
                drop_n_first_frames=drop_n_first_frames,
                drop_n_last_frames=drop_n_last_frames,
                shuffle=shuffle,
                seed=self.seed,
                absolute_to_relative_idx=offline.absolute_to_relative_idx,
            )
        )
        self._online = OnlineFrames(drop_n_first_frames, drop_n_last_frames)
        self._extend_online(online_episodes)
        self._next_batch = 0
        self._records: OrderedDict[int, BatchRecord] = OrderedDict()
        self._replay: dict[int, BatchRecord] = {}
        self._warned_empty = False
        self.last_batch: dict[str, float] = {}

    # ----- Public -------------------------------------------------------------------------------------

    @property
    def next_batch(self) -> int:
        """Index of the next batch this sampler will draw (global, across ranks)."""
        return self._next_batch

    @property
    def online_episodes(self) -> int:
        return self._online.num_episodes

    @property
    def online_frames(self) -> int:
        """Valid (sampleable) D_f frames."""
        return self._online.num_valid()

    @property
    def offline_frames(self) -> int:
        """Valid (sampleable) D_v frames: the length of one offline epoch."""
        return self._offline.size

    def batch_record(self, batch: int) -> BatchRecord | None:
        """What batch ``batch`` was drawn with, if it is recent enough to be remembered."""
        return self._records.get(batch)

    def refresh(self, max_episodes: int | None = None) -> int:
        """Load D_f episodes committed since the last call (up to ``max_episodes`` in all), make them
        sampleable and return how many there were."""
        self.dataset.refresh_online(max_episodes)
        return self._extend_online(max_episodes)

    def _extend_online(self, max_episodes: int | None) -> int:
        from_index, to_index = self.dataset.online.episode_bounds
        return self._online.extend(from_index[:max_episodes], to_index[:max_episodes])

    def current_w_on(self) -> float:
        """The online probability the next batch will use."""
        raise NotImplementedError

    def __len__(self) -> int:
        # Iteration is endless; this is the number of distinct frames currently sampleable.
        return self._offline.size + self._online.num_valid()

    def __iter__(self) -> Iterator[int]:
        while True:
            yield from self._draw(self._next_batch)

    # ----- Drawing ------------------------------------------------------------------------------------

    def _before_draw(self) -> None:
        """Hook run once per batch drawn, before it is planned (the adaptive sampler commits losses)."""

    def _online_slots(self, rng: np.random.Generator, batch: int, w_on: float) -> np.ndarray:
        raise NotImplementedError

    def _draw(self, g: int) -> list[int]:
        if self.refresh_every and g % self.refresh_every == 0 and g not in self._replay:
            self.refresh()
        self._before_draw()
        record = self._replay.pop(g, None)
        if record is None:
            record = BatchRecord(g, self._offline.cursor, self._online.num_episodes, self.current_w_on())
        elif record.online_episodes > self._online.num_episodes:
            logger.warning(f"Replaying batch {g}: D_f has fewer episodes than when it was drawn")
            record.online_episodes = self._online.num_episodes
        if self._offline.cursor != record.offline_cursor:
            self._offline.seek(record.offline_cursor)
        self._records[g] = record
        while len(self._records) > MAX_INFLIGHT:
            self._records.popitem(last=False)

        # Counter-based: the randomness of batch g depends on (seed, g) only.
        rng = np.random.default_rng([self.seed, g])
        n_valid = self._online.num_valid(record.online_episodes)
        is_online = self._online_slots(rng, g, record.w_on)
        if n_valid == 0:
            if is_online.any() and not self._warned_empty:
                logger.warning("D_f has no sampleable frame yet: drawing offline samples only")
                self._warned_empty = True
            is_online[:] = False
        n_on = int(is_online.sum())
        offline_idx = self._offline.take(self.batch_size - n_on)
        online_pos = rng.integers(0, n_valid, size=n_on) if n_on else np.empty(0, dtype=np.int64)
        online_idx = self.dataset.online_offset + self._online.frames(online_pos, record.online_episodes)

        batch = np.empty(self.batch_size, dtype=np.int64)
        batch[~is_online] = offline_idx
        batch[is_online] = online_idx
        self._next_batch = g + 1
        self.last_batch = {"batch": g, "online_fraction": n_on / self.batch_size, "w_on": record.w_on}
        return batch.tolist()

    # ----- Checkpointing ------------------------------------------------------------------------------

    def state_dict(self, consumed_batches: int | None = None) -> dict[str, Any]:
        """State to resume at batch ``consumed_batches`` (default: the next batch to draw).

        Training passes the number of batches it has consumed (``step * num_processes``); batches
        drawn beyond that (prefetched, never trained on) are recorded and redrawn identically.
        ``epoch`` is the offline stream's: ``lerobot-train`` reads it on resume, as it reads
        ``EpisodeAwareSampler``'s.
        """
        g0 = self._next_batch if consumed_batches is None else int(consumed_batches)
        if g0 > self._next_batch:
            raise ValueError(f"consumed_batches={g0} but only {self._next_batch} batches were drawn")
        if g0 < self._next_batch and g0 not in self._records:
            raise ValueError(
                f"batch {g0} is too far behind the {self._next_batch} drawn to be resumed exactly"
            )
        inflight = [asdict(r) for g, r in self._records.items() if g >= g0]
        cursor = self._records[g0].offline_cursor if g0 < self._next_batch else self._offline.cursor
        return {
            "version": STATE_VERSION,
            "kind": self.kind,
            "seed": self.seed,
            "batch_size": self.batch_size,
            "next_batch": g0,
            "offline_cursor": cursor,
            "epoch": cursor // self._offline.size,
            "inflight": inflight,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"Unsupported sampler state version {state.get('version')!r}")
        for key in ("kind", "seed", "batch_size"):
            if state[key] != getattr(self, key):
                logger.warning(
                    f"Resuming a {key}={state[key]!r} sampler state with {key}={getattr(self, key)!r}: "
                    "the data order will not be the one of the original run"
                )
        self._next_batch = int(state["next_batch"])
        self._offline.seek(int(state["offline_cursor"]))
        self._replay = {int(r["batch"]): BatchRecord(**r) for r in state.get("inflight", [])}
        self._records.clear()


class SymmetricMixSampler(MixSampler):
    """RLPD symmetric sampling: a fixed fraction of every batch is online (default 1:1)."""

    kind = "symmetric"

    def __init__(self, dataset: LIFTMixedDataset, batch_size: int, *, online_ratio: float = 0.5, **kwargs):
        if not 0.0 <= online_ratio <= 1.0:
            raise ValueError(f"online_ratio must be in [0, 1], got {online_ratio}")
        self.online_ratio = float(online_ratio)
        super().__init__(dataset, batch_size, **kwargs)

    def current_w_on(self) -> float:
        return self.online_ratio

    def online_count(self, batch: int) -> int:
        """Online samples in batch ``batch``: ``online_ratio * batch_size``, error-diffused over batches."""
        per_batch = self.online_ratio * self.batch_size
        return math.floor((batch + 1) * per_batch + 1e-9) - math.floor(batch * per_batch + 1e-9)

    def _online_slots(self, rng: np.random.Generator, batch: int, w_on: float) -> np.ndarray:
        slots = np.zeros(self.batch_size, dtype=bool)
        slots[rng.permutation(self.batch_size)[: self.online_count(batch)]] = True
        return slots


class AdaptiveMixSampler(MixSampler):
    """SOP adaptive sampling: online with probability ``w_on`` set by the recent per-source losses."""

    kind = "adaptive"

    def __init__(
        self,
        dataset: LIFTMixedDataset,
        batch_size: int,
        *,
        window: int = 200,
        alpha: float = 1.5,
        w_min: float = 0.2,
        w_max: float = 0.8,
        initial_w_on: float = 0.5,
        subscribe: bool = True,
        **kwargs,
    ):
        if not 0.0 <= w_min <= w_max <= 1.0:
            raise ValueError(f"need 0 <= w_min <= w_max <= 1, got w_min={w_min}, w_max={w_max}")
        self.alpha, self.w_min, self.w_max = float(alpha), float(w_min), float(w_max)
        self.initial_w_on = min(max(float(initial_w_on), self.w_min), self.w_max)
        self.windows = SourceLossWindows(window)
        super().__init__(dataset, batch_size, **kwargs)
        self._unsubscribe = feedback.subscribe(self.windows.publish) if subscribe else None

    def close(self) -> None:
        """Stop listening to the loss feed."""
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None

    def record_losses(self, loss_offline: float | None = None, loss_online: float | None = None) -> None:
        """Publish one step's losses directly (what the feed does)."""
        losses = {LOSS_OFFLINE: loss_offline, LOSS_ONLINE: loss_online}
        self.windows.publish({k: v for k, v in losses.items() if v is not None})

    def window_means(self) -> tuple[float | None, float | None]:
        return self.windows.mean(LOSS_OFFLINE), self.windows.mean(LOSS_ONLINE)

    def current_w_on(self) -> float:
        l_off, l_on = self.window_means()
        if l_off is None or l_on is None:
            return self.initial_w_on
        return adaptive_online_weight(l_off, l_on, self.alpha, self.w_min, self.w_max)

    def _before_draw(self) -> None:
        self.windows.commit()

    def _online_slots(self, rng: np.random.Generator, batch: int, w_on: float) -> np.ndarray:
        return rng.random(self.batch_size) < w_on

    def state_dict(self, consumed_batches: int | None = None) -> dict[str, Any]:
        return {**super().state_dict(consumed_batches), "windows": self.windows.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        super().load_state_dict(state)
        if "windows" in state:
            self.windows.load_state_dict(state["windows"])

    def __del__(self):
        self.close()


SAMPLERS: dict[str, type[MixSampler]] = {"symmetric": SymmetricMixSampler, "adaptive": AdaptiveMixSampler}


@dataclass
class MixSamplerConfig:
    """How a batch is split between D_v and D_f (``--sampler.*`` of ``lift-train``, ``learner.sampler``)."""

    # "symmetric" (RLPD: a fixed online fraction per batch) or "adaptive" (SOP: set by the losses).
    kind: str = "symmetric"
    # Symmetric: the fraction of each batch drawn from D_f (0.5 = 1:1).
    online_ratio: float = 0.5
    # Adaptive: w_on = exp(alpha*l_on) / (exp(alpha*l_on) + exp(l_off)) over the last `window` steps,
    # clipped to [w_min, w_max]; `initial_w_on` until both sources have reported a loss.
    window: int = 200
    alpha: float = 1.5
    w_min: float = 0.2
    w_max: float = 0.8
    initial_w_on: float = 0.5
    # Look for new D_f episodes every N steps (0: never after start-up).
    refresh_every: int = 1
    # Optional JSON-lines file of every consumed batch's (source, index) per step (debugging / audits).
    trace_path: str | None = None

    def __post_init__(self) -> None:
        # The one place the sampler kinds are checked.
        if self.kind not in SAMPLERS:
            raise ValueError(f"sampler.kind must be one of {tuple(SAMPLERS)}, got {self.kind!r}")
        if not 0.0 <= self.online_ratio <= 1.0:
            raise ValueError(f"sampler.online_ratio must be in [0, 1], got {self.online_ratio}")
        if self.window <= 0:
            raise ValueError(f"sampler.window must be positive, got {self.window}")
        if not 0.0 <= self.w_min <= self.w_max <= 1.0:
            raise ValueError(f"need 0 <= sampler.w_min <= sampler.w_max <= 1, got {self.w_min}, {self.w_max}")
        if self.refresh_every < 0:
            raise ValueError(f"sampler.refresh_every must be >= 0, got {self.refresh_every}")


def make_mix_sampler(
    config: MixSamplerConfig, dataset: LIFTMixedDataset, batch_size: int, **kwargs: Any
) -> MixSampler:
    """The sampler ``config`` names over ``dataset``; ``kwargs`` go to :class:`MixSampler` (seed, drops, ...)."""
    if config.kind == "symmetric":
        return SymmetricMixSampler(dataset, batch_size, online_ratio=config.online_ratio, **kwargs)
    return AdaptiveMixSampler(
        dataset,
        batch_size,
        window=config.window,
        alpha=config.alpha,
        w_min=config.w_min,
        w_max=config.w_max,
        initial_w_on=config.initial_w_on,
        **kwargs,
    )
