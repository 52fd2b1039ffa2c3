"""The parts of a supervised child that need no supervisor, for :mod:`deploy.procman`.

Its session's autogroup niceness (Linux ``/proc/<pid>/autogroup``: with autogroup scheduling
each session is one scheduling group; the nice value of a process only ranks it within its
session, the autogroup's nice ranks the sessions), the reader thread of its output lines,
its command line and its exit as text.
"""

from __future__ import annotations

import queue
import re
import shlex
import signal
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, TextIO


def autogroup_nice(pid: int) -> int | None:
    """The nice value of ``pid``'s autogroup, or None without autogroup scheduling."""
    try:
        text = Path(f"/proc/{pid}/autogroup").read_text()
    except OSError:
        return None
    match = re.search(r"nice\s+(-?\d+)", text)
    return int(match.group(1)) if match else None


def set_autogroup_nice(pid: int, nice: int, *, attempts: int = 6) -> str:
    """Give ``pid``'s autogroup (its session's) the nice value ``nice``; "" when done or when there is
    no autogroup to set (no ``/proc``, autogroup scheduling off), else what went wrong.

    Without ``CAP_SYS_ADMIN`` the kernel takes one autogroup change per 100 ms (``EAGAIN``
    otherwise): retried ``attempts`` times, 0.11 s apart."""
    path = Path(f"/proc/{pid}/autogroup")
    if not path.exists() or not _autogroup_enabled():
        return ""
    for attempt in range(attempts):
        try:
            path.write_text(f"{nice}\n")
        except BlockingIOError as exc:  # EAGAIN: the rate limit
            if attempt == attempts - 1:
                return str(exc)
            time.sleep(0.11)
        except OSError as exc:
            return str(exc)
        else:
            return ""
    return ""


def _autogroup_enabled() -> bool:
    try:
        return Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1"
    except OSError:
        return False


def show_command(argv: Sequence[str]) -> str:
    """``argv`` as one shell-quoted line; multi-line arguments (``-c`` scripts) are abbreviated."""
    return shlex.join(a if "\n" not in a else f"<{len(a.splitlines())}-line script>" for a in argv)


def describe_exit(returncode: int | None) -> str:
    """ "exit code N", "killed by SIGNAME" or "no exit code"."""
    if returncode is None:
        return "no exit code"
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exit code {returncode}"


def read_lines(index: int, pipe: IO[bytes], lines: queue.Queue[tuple[int, str | None]]) -> None:
    """Reader thread: queue each line of ``pipe`` (decoded, without its newline), then ``None`` at EOF."""
    try:
        for raw in iter(pipe.readline, b""):
            lines.put((index, raw.decode("utf-8", errors="replace").rstrip("\r\n")))
    finally:
        pipe.close()
        lines.put((index, None))


def isatty(stream: TextIO) -> bool:
    """``stream.isatty()``, False for a stream without one or closed."""
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
