"""The mocap bridge's reader, a child process: ``python -m lowlevel.mocap_reader SYSTEM OPTIONS_JSON RIGID_BODY``.

Why a process: ``motioncapture.connect`` holds Python's GIL while it waits for its server
(OptiTrack's and Vicon's clients wait forever when none answers: measured with a ticking thread,
which stopped), so in the bridge's own process it would freeze the status, the Zenoh callbacks
and the signal handlers. Here it can only freeze itself, and the bridge kills it.

Writes one line per event on stdout (it imports the stdlib and ``motioncapture`` only):

- ``C`` connected; ``E <text>`` a library error (connection retried after 1 s);
- ``F <t>`` a frame without the body (not tracked: the library leaves it out), ``t`` the
  ``time.monotonic()`` s it arrived (CLOCK_MONOTONIC, the same clock in the parent);
- ``F <t> <x> <y> <z> <qw> <qx> <qy> <qz>`` a frame with the body's pivot (mocap world, m) and
  orientation, floats as ``repr`` (exact).

Exits when its stdout is closed (the bridge went away), and is killed by the kernel when the
bridge's thread that started it ends (``PR_SET_PDEATHSIG``): a bridge killed while this child
waits in ``connect`` (no frame to write, so no closed pipe to notice) leaves no orphan.
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import sys
import time
from typing import Any, TextIO

#: s between connection attempts after a library error.
RETRY_S = 1.0


def _emit(out: TextIO, line: str) -> None:
    out.write(line + "\n")
    out.flush()


def frame_line(t: float, body: Any) -> str:
    """The ``F`` line of one frame (``body`` a ``motioncapture.RigidBody`` or None)."""
    if body is None:
        return f"F {t!r}"
    p, r = body.position, body.rotation
    values = (float(p[0]), float(p[1]), float(p[2]), float(r.w), float(r.x), float(r.y), float(r.z))
    return "F " + " ".join(repr(v) for v in (t, *values))


#: prctl option: the signal this process gets when its parent thread ends (linux/prctl.h).
PR_SET_PDEATHSIG = 1


#: Environment variable holding the bridge's pid (the parent this child must not outlive).
PARENT_PID_ENV = "ARCHER_MOCAP_BRIDGE_PID"


def die_with_parent(parent_pid: int | None) -> bool:
    """Ask the kernel for SIGKILL when the parent thread ends; False where that is not available.
    A parent that died before the request (a race at start-up) is caught by ``getppid``."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        ok = int(libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        ok = False
    if parent_pid is not None and os.getppid() != parent_pid:
        sys.exit(0)
    return ok


def main(argv: list[str], out: TextIO = sys.stdout) -> int:
    parent = os.environ.get(PARENT_PID_ENV)
    die_with_parent(int(parent) if parent and parent.isdigit() else None)
    import motioncapture

    system, options, name = argv[0], json.loads(argv[1]), argv[2]
    while True:
        try:
            mc = motioncapture.connect(system, {str(k): str(v) for k, v in options.items()})
        except Exception as exc:  # the library raises RuntimeError
            _emit(out, f"E connect {system}: {exc}".replace("\n", " "))
            time.sleep(RETRY_S)
            continue
        _emit(out, "C")
        try:
            while True:
                mc.waitForNextFrame()
                t = time.monotonic()
                _emit(out, frame_line(t, mc.rigidBodies.get(name)))
        except (BrokenPipeError, ValueError):  # stdout closed
            return 0
        except Exception as exc:
            _emit(out, f"E {system}: {exc}".replace("\n", " "))
            time.sleep(RETRY_S)


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except (BrokenPipeError, KeyboardInterrupt):
        sys.exit(0)
