"""The ``mocap`` check: the samples the lowlevel would get (topic ``mocap``, :class:`core.messages.Mocap`).

Over the rest window: the rate (samples / s), the largest reported ``latency``, and every marker
position inside ``preflight.mocap_box_m`` (the robot on its stand: a position outside — below the
floor, metres away — is a wrong up axis, origin or rigid body). ``canopen.mocap.source = "none"``:
skipped, passing ("no mocap configured").
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from core import messages
from core.messages import PreflightCheck
from lowlevel.mocap_source import declare_mocap_subscriber
from lowlevel.preflight.checks import failed, not_run, passed
from lowlevel.preflight.config import PreflightConfig


class MocapRecorder:
    """Every ``mocap`` sample (arrival ``time.monotonic()``, position m, latency s) from a Zenoh subscriber."""

    def __init__(self, session: Any, robot_id: str) -> None:
        self._lock = threading.Lock()
        self.samples: list[tuple[float, tuple[float, float, float], float]] = []
        self.decode_errors = 0
        self.started = time.monotonic()
        self._sub = declare_mocap_subscriber(session, robot_id, self._on_mocap, self._count_error)

    def _on_mocap(self, msg: messages.Mocap) -> None:
        with self._lock:
            self.samples.append((time.monotonic(), msg.position, msg.latency))

    def _count_error(self) -> None:
        self.decode_errors += 1

    def take(self) -> tuple[float, list[tuple[float, tuple[float, float, float], float]]]:
        """(s since the start or the last take, the samples meanwhile); restarts the window."""
        now = time.monotonic()
        with self._lock:
            samples, self.samples = self.samples, []
            span, self.started = now - self.started, now
        return span, samples

    def close(self) -> None:
        self._sub.undeclare()


def mocap_check(
    span_s: float, samples: list[tuple[float, tuple[float, float, float], float]], pf: PreflightConfig
) -> PreflightCheck:
    """``mocap`` over a window of ``span_s`` s (module docstring)."""
    lo, hi = (np.asarray(b, dtype=np.float64) for b in pf.mocap_box_m)
    expected = (
        f"≥ {pf.mocap_rate_hz:g} Hz, latency ≤ {1e3 * pf.mocap_latency_max_s:g} ms, position in "
        f"[{', '.join(f'{v:g}' for v in lo)}]..[{', '.join(f'{v:g}' for v in hi)}] m"
    )
    if not samples:
        return failed(
            "mocap",
            f"no sample in {span_s:.1f} s",
            expected,
            "nothing on archer/<robot>/mocap: start the mocap bridge (`archer mocap`) or the HIL, check the rigid "
            'body is visible to the cameras and named as configured; canopen.mocap.source = "none" runs without',
        )
    rate = len(samples) / span_s
    latency = max(s[2] for s in samples)
    positions = np.asarray([s[1] for s in samples], dtype=np.float64)
    last = positions[-1]
    value = f"{rate:.0f} Hz, latency ≤ {1e3 * latency:.0f} ms, at [{', '.join(f'{v:.3f}' for v in last)}] m"
    outside = ~np.all((positions >= lo) & (positions <= hi), axis=1)
    problems = []
    if rate < pf.mocap_rate_hz:
        problems.append(f"rate {rate:.0f} Hz: the body is occluded part of the time, or the stream is throttled")
    if latency > pf.mocap_latency_max_s:
        problems.append(f"latency {1e3 * latency:.0f} ms: the mocap host or network is slow")
    if np.any(outside):
        bad = positions[int(np.argmax(outside))]
        problems.append(
            f"position [{', '.join(f'{v:.3f}' for v in bad)}] m outside the stand's box: a wrong up axis (Motive's "
            "Up Axis: archer's world is z up), ground-plane origin or rigid body"
        )
    if problems:
        return failed("mocap", value, expected, "; ".join(problems))
    return passed("mocap", value, expected)


def no_mocap() -> PreflightCheck:
    return not_run("mocap", 'no mocap configured (canopen.mocap.source = "none")', ok=True)
