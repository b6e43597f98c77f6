"""One thread policy for every process LIFT starts: how many torch intra-op threads, and why.

On a small CPU machine with other work running, torch's default (one OpenMP thread per core) makes small
training steps 10-20x slower: the threads spin at their barriers while a busy core runs something else.
Every entry point of the project calls :func:`pin_threads` once at its start; the rule
(:func:`decide`), first match wins:

1. an explicit count (a DAgger config's ``torch_threads``, a benchmark's ``--threads``);
2. the caller's ``OMP_NUM_THREADS``, if set in the environment;
3. the cores this process is given (``os.sched_getaffinity``, capped by its cgroup's CPU quota), never more than the free cores (the machine's
   cores less the 1-minute load average, rounded), at least 1. An experiment runner asks for this rule without
   the load (``use_load=False``): a count that follows the load would train another model on the same machine
   from the same seed (float sums depend on the thread count), so it says the load instead (its ``--quick``
   smoke run, whose numbers mean nothing, keeps the cap).

A process that runs ``k`` workers at once (``lift-dagger``: actor, learner and its own evaluation; an
experiment runner's ``--jobs k``) gives each ``share=k`` of rules 2 and 3: their count divided by ``k``, at
least 1 (an explicit count is per process and is not divided). :func:`apply_threads` sets torch's count and
``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` for child processes, and says in one line what it chose and which
rule fired; :func:`child_env` is the environment that makes the rule give a child exactly its share.

A bottom module: the standard library and torch only, nothing else of the package. LeRobot's own commands
(``lerobot-train --policy.type=lift``) are not pinned: importing the plugin changes nothing for them
(docs/architecture.md, "Threads").
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import NamedTuple

THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")
LOG_PREFIX = "lerobot_lift.threads:"
_UNSET = object()

_pinned: tuple[int, int] | None = None  # (pid, threads) of the last apply_threads in this process


class Threads(NamedTuple):
    """A thread count and the rule that gave it, in words."""

    n: int
    reason: str


def _cgroup_quota(text: str, v1_period: str | None = None) -> float | None:
    """Cores a cgroup's CPU quota allows: v2's ``cpu.max`` ("200000 100000", "max 100000"), or v1's
    ``cpu.cfs_quota_us`` with ``v1_period`` its ``cpu.cfs_period_us`` ("-1": none). None: no quota."""
    fields = text.split()
    try:
        if v1_period is not None:
            quota, period = int(fields[0]), int(v1_period.split()[0])
        elif fields and fields[0] != "max":
            quota, period = int(fields[0]), int(fields[1]) if len(fields) > 1 else 100000
        else:
            return None
    except (ValueError, IndexError):
        return None
    return quota / period if quota > 0 and period > 0 else None


def cpu_quota(
    root: Path = Path("/sys/fs/cgroup"), cgroup_file: Path = Path("/proc/self/cgroup")
) -> float | None:
    """The CPU quota of this process's cgroup, in cores (a container's ``--cpus``); None where there is none
    or it cannot be read. cgroup v2 (``cpu.max``) or v1 (``cpu/cpu.cfs_quota_us``), at the process's own
    cgroup, else at the root of the hierarchy (what a container sees of its own)."""
    try:
        lines = cgroup_file.read_text().splitlines()
    except OSError:
        lines = []
    v2 = next((line.split(":", 2)[2] for line in lines if line.startswith("0::")), None)
    v1 = next(
        (line.split(":", 2)[2] for line in lines if ":cpu," in line or line.split(":")[1:2] == ["cpu"]), None
    )
    candidates = []
    for sub in dict.fromkeys(p for p in (v2, "/") if p is not None):
        candidates.append((root / sub.lstrip("/") / "cpu.max", None))
    for sub in dict.fromkeys(p for p in (v1, "/") if p is not None):
        base = root / "cpu" / sub.lstrip("/")
        candidates.append((base / "cpu.cfs_quota_us", base / "cpu.cfs_period_us"))
    for path, period in candidates:
        try:
            text = path.read_text()
            period_text = period.read_text() if period is not None else None
        except OSError:
            continue
        return _cgroup_quota(text, period_text)
    return None


def given_cores() -> int:
    """The cores this process may run on: its CPU affinity (all of the machine's where that is unknown),
    no more than its cgroup's CPU quota allows (rounded up: a 1.5-core container runs 2 threads)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        cores = os.cpu_count() or 1
    quota = cpu_quota()
    return max(1, min(cores, math.ceil(quota))) if quota is not None else cores


def _load_average() -> float | None:
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return None


def _positive(value: object, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{what} must be a positive int, got {value!r}")
    return value


def _env_threads(value: str | None) -> int | None:
    """``OMP_NUM_THREADS`` as a count (its first level: OpenMP allows ``4,2``); None if unset or not one."""
    if value is None or not value.strip():
        return None
    try:
        n = int(value.split(",")[0].strip())
    except ValueError:
        return None
    return n if n >= 1 else None


def decide(
    explicit: int | None = None,
    cores: int | None = None,
    *,
    share: int = 1,
    environ: Mapping[str, str] | None = None,
    load: float | object | None = _UNSET,
    cpu_count: int | None = None,
    explicit_name: str = "torch_threads",
    use_load: bool = True,
) -> Threads:
    """The rule (module docstring), pure but for what it reads when not given: ``environ`` (default
    ``os.environ``), ``cores`` (this process's, :func:`given_cores`), ``load`` (the 1-minute load average;
    None: unknown, no cap) and ``cpu_count`` (the machine's cores, for the free cores). ``share``: the
    processes that divide rules 2 and 3's count."""
    share = _positive(share, "share")
    per = f", divided among {share} processes" if share > 1 else ""
    if explicit is not None:
        return Threads(_positive(explicit, explicit_name), f"{explicit_name}={explicit}")
    environ = os.environ if environ is None else environ
    raw = environ.get("OMP_NUM_THREADS")
    omp = _env_threads(raw)
    if omp is not None:
        return Threads(max(1, omp // share), f"OMP_NUM_THREADS={raw} in the environment{per}")
    ignored = f"; OMP_NUM_THREADS={raw!r} ignored, not a positive count" if raw and raw.strip() else ""
    given = _positive(cores if cores is not None else given_cores(), "cores")
    load = (_load_average() if use_load else None) if load is _UNSET else load
    cores_given = f"{given} core{'s' if given > 1 else ''} given to this process"
    if load is None:
        n, why = given, f"{cores_given} ({'load unknown' if use_load else 'not capped by the load'})"
    else:
        machine = cpu_count or os.cpu_count() or given
        free = max(1, int(machine - float(load) + 0.5))
        n = min(given, free)
        why = f"{cores_given}, {free} free of {machine} (load {float(load):.2f})"
    return Threads(max(1, n // share), why + per + ignored)


def decide_threads(explicit: int | None = None, cores: int | None = None, **kwargs) -> int:
    """:func:`decide`'s count alone."""
    return decide(explicit, cores, **kwargs).n


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def apply_threads(threads: Threads | int, log: Callable[[str], None] | None = None) -> int:
    """Run this process's torch at ``threads`` and give its children the same (``OMP_NUM_THREADS``,
    ``MKL_NUM_THREADS``); returns the count. Says so in one line (``log``, default stderr) the first time in
    a process, and again only if a later call changes the count."""
    import torch

    global _pinned
    n, reason = threads if isinstance(threads, Threads) else (threads, "given by the caller")
    n = _positive(n, "threads")
    torch.set_num_threads(n)
    for var in THREAD_VARS:
        os.environ[var] = str(n)
    before, _pinned = _pinned, (os.getpid(), n)
    if before is None or before[0] != os.getpid() or before[1] != n:  # a fork's first call logs too
        (log or _stderr)(f"{LOG_PREFIX} {n} torch thread{'s' if n > 1 else ''} ({reason})")
    return n


def pin_threads(
    explicit: int | None = None,
    cores: int | None = None,
    *,
    share: int = 1,
    log: Callable[[str], None] | None = None,
    explicit_name: str = "torch_threads",
    use_load: bool = True,
) -> int:
    """:func:`decide` then :func:`apply_threads`: what each entry point calls once at its start."""
    threads = decide(explicit, cores, share=share, explicit_name=explicit_name, use_load=use_load)
    if not use_load and (load := _load_average()) is not None:
        free = max(1, int((os.cpu_count() or threads.n) - load + 0.5))
        if free < threads.n * share:
            threads = Threads(
                threads.n,
                f"{threads.reason}; only about {free} free (load {load:.2f}): not capped, "
                "so the count, and the numbers, do not follow the load",
            )
    return apply_threads(threads, log)


def pinned() -> int | None:
    """The count :func:`apply_threads` set in this process (None: never called here)."""
    return _pinned[1] if _pinned is not None and _pinned[0] == os.getpid() else None


def child_env(threads: int, env: Mapping[str, str] | None = None) -> dict[str, str]:
    """``env`` (default ``os.environ``) with the variables that make the rule give a child process exactly
    ``threads`` (rule 2; the child's own explicit count, if it has one, still wins)."""
    n = _positive(threads, "threads")
    return {**(os.environ if env is None else env), **dict.fromkeys(THREAD_VARS, str(n))}
