r"""CPU placement of a process (pin every thread to a set of CPUs, Linux ``sched_setaffinity``)
and the idle policy of CPUs (poll instead of halting, PM QoS resume latency).

Why: the MPC update works through arrays of the size of a core's 2 MiB L2 cache here
(the batched matrix exponential alone: ~0.8 MiB of stacked powers and blocks, twice per
update). A process the scheduler moves between cores refills that cache on the new core,
and core 0 of this VM also takes most device interrupts. Measured on this 2-vCPU
machine, the same minutes, alternating:

- ``archer bench mpc`` (300 updates): pinned to CPU 1 the update's p99 was 3.7–4.9 ms in
  8 of 8 runs; unpinned 3.7–6.2 ms (≤ 5 ms in 3 of 8); pinned to CPU 0, 4.1–6.5 ms.
- ``archer bench e2e`` (service on CPU 1, lowlevel on CPU 0, vs both unpinned; five pairs):
  the MPC's own p99 7.7–11.5 vs 9.3–16.3 ms, state → plan p99 12.9–17.4 vs 15.3–22.7 ms.
- ``archer up --profile hil`` for 90 s (service on CPU 1; plant and lowlevel on CPU 0), two
  pairs: the lowlevel entered SAFE (plan too old) 2 and 2 times vs 126 and 164 times
  unpinned; MPC solve p50 6.0/6.2 vs 7.2/7.0 ms, p99 12.4/13.2 vs 20.2/20.0 ms; 189/178 vs
  173/177 hops, no fall, no fault in any.

The profiles (``configs/profiles/*.toml``, ``cpus``) and ``archer --cpus`` use :func:`pin_process`.

**Idle polling.** An idle CPU of this VM halts (cpuidle ``haltpoll``), which hands the vCPU
back to the host: a task woken on it then runs its first milliseconds much slower (measured:
the MPC update paced at 100 Hz, as the service runs it, p50 5.0–5.7 / p99 8.5–8.8 ms against
3.2–3.3 / 4.2–6.7 ms for back-to-back updates, same minutes). With the CPU's PM QoS resume
latency at ``n/a`` (``/sys/devices/system/cpu/cpuN/power/pm_qos_resume_latency_us``) cpuidle
only polls there (its ``POLL`` state), as a real-time setup would with ``idle=poll``:
paced p50 3.2–4.3 / p99 4.9–5.5 ms; in the sim stack (both CPUs polling, 45 s) MPC solve p50
6.4 → 4.3 ms, p99 13.1 → 9.0 ms, lowlevel loop overruns 2505 → 837; ``archer bench loop``
overruns 5.1 / 3.3 % → 2.0 / 0.9 %. The price: those CPUs run at 100 % for the host while
idle. :func:`poll_when_idle` sets it (root: the files are root's) and puts the previous
values back; a process killed by SIGKILL leaves them (``echo 0 > …`` restores the default),
and a CPU found polling is left to whoever set it.

Linux applies an affinity per thread and a new thread inherits its creator's, so pinning
early (before Zenoh or a backend start their threads) places the whole process;
:func:`pin_process` also re-pins the threads that already exist.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from core.errors import CoreError

#: CPU numbers accepted at all (Linux's default ``CONFIG_NR_CPUS`` range).
MAX_CPU = 8191

#: The kernel's CPU devices (``online``, ``cpuN/power/pm_qos_resume_latency_us``).
CPU_SYSFS = Path("/sys/devices/system/cpu")
#: The resume-latency value that allows no idle state but polling.
NO_IDLE_LATENCY = "n/a"
_LIST = re.compile(r"^\d+(-\d+)?(,\d+(-\d+)?)*$")


class AffinityError(CoreError, ValueError):
    """A CPU list is malformed or names CPUs this process cannot run on (the message says which it can)."""


def available_cpus() -> frozenset[int]:
    """The machine's online CPUs (``/sys/devices/system/cpu/online``, else ``0 … cpu_count − 1``):
    those a process may be pinned to, whatever its current placement (a container's cpuset may
    allow fewer; pinning outside it fails with :class:`AffinityError`)."""
    try:
        return parse_cpus((CPU_SYSFS / "online").read_text())
    except (OSError, AffinityError):
        return frozenset(range(os.cpu_count() or 1))


def current_cpus() -> frozenset[int]:
    """The CPUs this thread runs on now (its affinity mask)."""
    return frozenset(os.sched_getaffinity(0))


def format_cpus(cpus: Iterable[int]) -> str:
    """``{0, 1, 2, 5}`` → ``"0-2,5"`` (the ``taskset -c`` / ``--cpus`` notation)."""
    parts = []
    for _, run in itertools.groupby(enumerate(sorted(set(cpus))), key=lambda ic: ic[1] - ic[0]):
        members = [c for _, c in run]
        parts.append(str(members[0]) if len(members) == 1 else f"{members[0]}-{members[-1]}")
    return ",".join(parts)


def parse_cpus(text: str) -> frozenset[int]:
    """A CPU list as ``taskset -c`` writes it: ``"1"``, ``"0,2"``, ``"0-3,6"`` (ranges inclusive)."""
    spec = text.strip()
    if not _LIST.match(spec):
        raise AffinityError(f"CPU list {text!r}: expected numbers and ranges such as 1, 0,2 or 0-3")
    cpus: set[int] = set()
    for part in spec.split(","):
        lo, _, hi = part.partition("-")
        first, last = int(lo), int(hi or lo)
        if last < first:
            raise AffinityError(f"CPU list {text!r}: range {part} runs backwards")
        if last > MAX_CPU:
            raise AffinityError(f"CPU list {text!r}: CPU {last} is beyond {MAX_CPU}")
        cpus.update(range(first, last + 1))
    return frozenset(cpus)


def check_cpus(cpus: Iterable[int]) -> frozenset[int]:
    """``cpus`` as a set, if non-empty and all online; else :class:`AffinityError` naming the online ones."""
    wanted = frozenset(cpus)
    if not wanted:
        raise AffinityError("an empty CPU set: name at least one CPU")
    have = available_cpus()
    missing = wanted - have
    if missing:
        raise AffinityError(f"CPU {format_cpus(missing)} is not on this machine (online: {format_cpus(have)})")
    return wanted


def _thread_ids() -> list[int]:
    try:
        return [int(tid) for tid in os.listdir("/proc/self/task")]
    except OSError:  # no procfs: the calling thread only
        return [0]


def pin_process(cpus: Iterable[int]) -> frozenset[int]:
    """Pin every thread of this process (and, by inheritance, the threads it starts later) to
    ``cpus``; returns them. :class:`AffinityError` if a CPU is not available."""
    wanted = check_cpus(cpus)
    for tid in _thread_ids():
        try:
            os.sched_setaffinity(tid, wanted)
        except ProcessLookupError:  # a thread that ended meanwhile
            continue
        except OSError as exc:  # EINVAL: outside this container's cpuset
            raise AffinityError(
                f"cannot run on CPU {format_cpus(wanted)}: {exc.strerror} (this process may use "
                f"{format_cpus(current_cpus())} now; a container's cpuset may allow fewer than the online CPUs)"
            ) from None
    return wanted


@contextlib.contextmanager
def pinned(cpus: Iterable[int] | None) -> Iterator[frozenset[int]]:
    """Run the block pinned to ``cpus`` (``None``: as it is), then restore the previous placement."""
    before = current_cpus()
    if cpus is None:
        yield before
        return
    now = pin_process(cpus)
    try:
        yield now
    finally:
        pin_process(before)


@dataclass(frozen=True)
class IdlePolicy:
    """What :func:`poll_when_idle` did: the CPUs now polling, and why the others are not."""

    polling: frozenset[int]
    refused: dict[int, str]

    def describe(self) -> str:
        """One line for a log."""
        parts = []
        if self.polling:
            parts.append(f"idle polling on CPU {format_cpus(self.polling)} (PM QoS resume latency n/a)")
        if self.refused:
            why = "; ".join(f"CPU {cpu}: {reason}" for cpu, reason in sorted(self.refused.items()))
            parts.append(f"no idle polling on CPU {format_cpus(self.refused)} ({why}): slower wake-ups there")
        return "; ".join(parts) if parts else "default idle"


def _resume_latency(cpu: int, root: Path) -> Path:
    return root / f"cpu{cpu}" / "power" / "pm_qos_resume_latency_us"


@contextlib.contextmanager
def poll_when_idle(cpus: Iterable[int], root: Path = CPU_SYSFS) -> Iterator[IdlePolicy]:
    """Make ``cpus`` poll instead of halting when idle for the block (module docstring), then
    put their previous PM QoS resume latency back. A CPU already polling (another ``archer up``,
    or one killed before it could restore) is left to whoever set it: neither written nor
    restored here, so overlapping holders never leave a CPU polling for good. A CPU whose
    setting cannot be changed (not root, no such file) is reported in
    :attr:`IdlePolicy.refused` and left as it is; the block runs either way. ``root``: the
    sysfs CPU directory."""
    previous: dict[int, str] = {}
    polling: set[int] = set()
    refused: dict[int, str] = {}
    for cpu in sorted(set(cpus)):
        path = _resume_latency(cpu, root)
        try:
            old = path.read_text().strip()
            if old != NO_IDLE_LATENCY:
                path.write_text(NO_IDLE_LATENCY)
                previous[cpu] = old
        except OSError as exc:
            refused[cpu] = f"{path}: {exc.strerror or exc}"
            continue
        polling.add(cpu)
    try:
        yield IdlePolicy(frozenset(polling), refused)
    finally:
        for cpu, old in previous.items():
            with contextlib.suppress(OSError):
                _resume_latency(cpu, root).write_text(old)
