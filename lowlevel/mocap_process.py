"""The ``archer mocap`` process: a reader child running ``motioncapture``, the sample pipeline, Zenoh.

- The **reader** is a child process (:mod:`lowlevel.mocap_reader`, why: its docstring): it
  connects, loops on ``waitForNextFrame`` and writes each frame's view of the rigid body as a line.
  A thread of the bridge reads the lines, runs each through
  :class:`lowlevel.mocap_bridge.SamplePipeline` and puts accepted samples on ``mocap`` (congestion
  DROP, latest wins) at once. A library error is reported in the status (the child retries); a
  child that exits is restarted after :data:`RECONNECT_S`. :meth:`MocapBridge.close` kills it
  (SIGKILL: a child blocked in the library holding its GIL runs no signal handler), so a system
  that never answers never blocks the shutdown.
- The **caller's** thread (:meth:`MocapBridge.run`) publishes ``mocap/status`` at ``status_hz``
  and notices a stall (no frame for ``rate.stall_timeout_s``), which the reader cannot.
- Zenoh's callback keeps the latest lowlevel ``state`` (its IMU orientation, for the check).

``alive/mocap`` is declared while the bridge runs. ``t`` of every message is this process's
monotonic clock; a receiver uses ``latency`` only (no shared clock, as for the HIL's publisher).
:func:`run_check` (``archer mocap --check``) runs the same pipeline without publishing anything
and reports where the body is in archer's frame.
"""

from __future__ import annotations

import json
import logging
import math
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from core import messages, topics
from core.errors import WireError
from core.module_names import import_root, qualified
from core.publishers import declare_publisher
from lowlevel.mocap_bridge import BodyObservation, ImuReference, SamplePipeline
from lowlevel.mocap_config import MocapBridgeConfig
from lowlevel.mocap_frames import heading_rad
from lowlevel.mocap_reader import PARENT_PID_ENV

_LOG = logging.getLogger(__name__)

#: s between connection attempts after a library error.
RECONNECT_S = 1.0
#: s :meth:`MocapBridge.close` waits for the reader child and thread to end.
JOIN_TIMEOUT_S = 1.0
#: ``--check`` passes with at least this fraction of ``rate.expected_hz`` measured.
CHECK_RATE_FRACTION = 0.5


class MocapBridge:
    """One rigid body of one system → ``archer/<robot_id>/mocap`` (``publish`` False: observe only)."""

    def __init__(
        self,
        config: MocapBridgeConfig,
        marker_offset_torso_m: Any,
        session: zenoh.Session,
        *,
        robot_id: str = topics.DEFAULT_ROBOT_ID,
        publish: bool = True,
    ) -> None:
        self.config = config
        self.session = session
        self.robot_id = robot_id
        self.publish = publish
        self.pipeline = SamplePipeline(config, np.asarray(marker_offset_torso_m, dtype=np.float64))
        self.state_decode_errors = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._imu: ImuReference | None = None
        self._error = ""
        self._seq = 0
        self._status_seq = 0
        self._thread = threading.Thread(target=self._read, name="mocap-reader", daemon=True)
        #: The reader child process (None before :meth:`start`).
        self.reader: subprocess.Popen[str] | None = None
        self._entities: list[Any] = []
        self._mocap_pub: Any = None
        self._status_pub: Any = None

    def start(self) -> MocapBridge:
        """Declare the publishers, the ``state`` subscriber and ``alive/mocap``; start the reader."""
        self._entities.append(self.session.declare_subscriber(topics.key(self.robot_id, "state"), self._on_state))
        if self.publish:
            self._mocap_pub = declare_publisher(self.session, self.robot_id, "mocap")
            self._status_pub = declare_publisher(self.session, self.robot_id, "mocap_status")
            self._entities += [
                self._mocap_pub,
                self._status_pub,
                self.session.liveliness().declare_token(topics.alive_key(self.robot_id, "mocap")),
            ]
        self._thread.start()
        return self

    def announce(self) -> str:
        c = self.config
        where = "" if c.system == "mock" else f" at {c.hostname}"
        return (
            f"mocap: {c.system}{where}, rigid body {c.rigid_body!r}, up axis {c.frame.up_axis}, "
            f"yaw offset {c.frame.yaw_offset_deg:g} deg, robot {self.robot_id}"
        )

    # ------------------------------------------------------------------ threads

    def _on_state(self, sample: Any) -> None:
        try:
            msg = messages.decode(sample.payload.to_bytes(), messages.State, key=str(sample.key_expr))
        except WireError:
            self.state_decode_errors += 1
            return
        self._imu = ImuReference(np.asarray(msg.quat_wxyz, dtype=np.float64), time.monotonic())

    def _read(self) -> None:
        """Start the reader child (:mod:`lowlevel.mocap_reader`) and handle its lines until it ends."""
        argv = [
            sys.executable,
            "-m",
            qualified("lowlevel.mocap_reader"),
            self.config.system,
            json.dumps(self.config.connect_options()),
            self.config.rigid_body,
        ]
        while not self._stop.is_set():
            try:
                child = subprocess.Popen(
                    argv,
                    cwd=import_root(),  # where the packages are importable from
                    env={**os.environ, PARENT_PID_ENV: str(os.getpid())},
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.PIPE,
                    text=True,
                )
            except OSError as exc:
                self._set_error(f"cannot start the reader: {exc}")
                self._stop.wait(RECONNECT_S)
                continue
            self.reader = child
            if self._stop.is_set():  # close() ran while it started
                child.kill()
            assert child.stdout is not None
            for line in child.stdout:
                self.handle_line(line)
            child.wait()
            if not self._stop.is_set():
                self._set_error(f"the reader exited with status {child.returncode}")
                self._stop.wait(RECONNECT_S)

    def handle_line(self, line: str) -> None:
        """One line of the reader (see :mod:`lowlevel.mocap_reader`)."""
        fields = line.split()
        if not fields:
            return
        if fields[0] == "F":
            try:
                values = [float(v) for v in fields[1:]]
            except ValueError:
                values = []
            if len(values) == 1:
                self.handle_observation(BodyObservation(t=values[0]))
            elif len(values) == 8:
                t, position, quat = values[0], np.array(values[1:4]), np.array(values[4:8])
                self.handle_observation(BodyObservation(t=t, position_m=position, quat_wxyz=quat))
            else:
                self._set_error(f"unreadable line from the reader: {line.strip()[:80]!r}")
        elif fields[0] == "C":
            self._set_error("")
        elif fields[0] == "E":
            self._set_error(line[2:].strip())

    def _set_error(self, text: str) -> None:
        if text and text != self._error:
            _LOG.warning("mocap: %s", text)
        self._error = text

    @property
    def error(self) -> str:
        """The last library / reader error ("" since the last connection)."""
        return self._error

    def handle_observation(self, obs: BodyObservation) -> None:
        with self._lock:
            verdict = self.pipeline.process(obs, self._imu)
        if not verdict.accepted or verdict.marker_m is None:
            return
        now = time.monotonic()
        latency = self.config.rate.system_latency_s + max(0.0, now - obs.t)
        if self._mocap_pub is None:  # --check: measured, not published
            with self._lock:
                self.pipeline.record_latency(latency)
            return
        self._seq += 1
        try:
            payload = messages.encode(
                messages.Mocap(
                    t=now,
                    seq=self._seq,
                    position=messages.as_vec3(verdict.marker_m),
                    latency=latency,
                    flags=verdict.flags,
                )
            )
        except WireError as exc:  # a position beyond the wire's ±1000 m: a frame alignment far off
            self._set_error(f"sample not publishable: {exc}")
            return
        self._mocap_pub.put(payload)
        with self._lock:
            self.pipeline.record_latency(latency)

    def status(self) -> messages.MocapStatus:
        """The current ``mocap/status`` message."""
        self._status_seq += 1
        now = time.monotonic()
        with self._lock:
            return self.pipeline.status(now, t=now, seq=self._status_seq, error=self._error)

    def run(self, duration: float | None = None) -> None:
        """Publish the status at ``status_hz`` until :meth:`stop` or ``duration`` s."""
        period = 1.0 / self.config.status_hz
        end = None if duration is None else time.monotonic() + duration
        while not self._stop.is_set():
            status = self.status()
            if self._status_pub is not None:
                self._status_pub.put(messages.encode(status))
            if end is not None and time.monotonic() >= end:
                break
            self._stop.wait(period if end is None else max(0.0, min(period, end - time.monotonic())))

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        """Stop the reader (waiting at most :data:`JOIN_TIMEOUT_S`) and undeclare everything."""
        self._stop.set()
        child = self.reader
        if child is not None and child.poll() is None:
            child.kill()  # it may hold its GIL in the library (module docstring): no polite signal would run
            try:
                child.wait(JOIN_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                _LOG.warning("mocap: the reader (pid %d) did not exit after SIGKILL", child.pid)
        if self._thread.is_alive():
            self._thread.join(JOIN_TIMEOUT_S)
        if self.reader is not None and self.reader.poll() is None:
            self.reader.kill()
            self.reader.wait(JOIN_TIMEOUT_S)
        for entity in reversed(self._entities):
            entity.undeclare()
        self._entities.clear()
        self._mocap_pub = self._status_pub = None


def _describe(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    if "Unknown motion capture type" in text:
        text += " (this build of motioncapture does not include that system)"
    return text


# --------------------------------------------------------------------------- --check


@dataclass
class CheckReport:
    """What ``archer mocap --check`` found; ``lines`` to print, ``passed`` its exit status."""

    passed: bool
    lines: list[str] = field(default_factory=list)

    def text(self) -> str:
        return "\n".join(self.lines)


def check_report(bridge: MocapBridge, status: messages.MocapStatus, *, require_imu: bool = False) -> CheckReport:
    """Judge a bridge that ran for a while: the body seen, rate, latency, orientation vs the IMU."""
    cfg = bridge.config
    lines = [f"mocap check: {cfg.system} rigid body {cfg.rigid_body!r}, state {status.state}"]
    failures: list[str] = []
    if status.error:
        failures.append(f"library error: {status.error}")
    last = bridge.pipeline.last
    if status.frames == 0:
        where = "" if cfg.system == "mock" else f" at {cfg.hostname}"
        failures.append(f"no frame from {cfg.system}{where}: is it running and streaming to this machine?")
    elif last is None or last.torso_m is None or last.quat_wxyz is None:
        failures.append(f"the body {cfg.rigid_body!r} was never seen ({status.frames} frames)")
    else:
        x, y, z = (float(v) for v in last.torso_m)
        lines.append(f"  torso origin (archer world): x {x:+.3f} m, y {y:+.3f} m, z {z:+.3f} m")
        heading = math.degrees(heading_rad(last.quat_wxyz))
        lines.append(f"  tilt from vertical {status.tilt_deg or 0.0:.1f} deg, heading {heading:+.1f} deg")
        if last.marker_m is not None:
            mx, my, mz = (float(v) for v in last.marker_m)
            lines.append(f"  marker point on the wire: x {mx:+.3f} m, y {my:+.3f} m, z {mz:+.3f} m")
    expected = cfg.rate.expected_hz
    lines.append(
        f"  rate {status.rate_hz:.1f} Hz (expected {expected:g}), latency p50 {status.latency_ms_p50:.2f} ms, "
        f"p99 {status.latency_ms_p99:.2f} ms (includes system_latency_s {1e3 * cfg.rate.system_latency_s:g} ms)"
    )
    if status.rate_hz < CHECK_RATE_FRACTION * expected:
        failures.append(f"rate {status.rate_hz:.1f} Hz below {CHECK_RATE_FRACTION:g} × the expected {expected:g} Hz")
    counts = ", ".join(f"{k} {v}" for k, v in {**status.dropped, **status.flagged}.items() if v)
    lines.append(f"  frames {status.frames}, accepted {status.published}" + (f"; {counts}" if counts else ""))
    if status.imu_check == "no_state":
        lines.append("  orientation vs IMU: NOT CHECKED (no lowlevel `state`: start `archer lowlevel` to check it)")
        if require_imu:
            failures.append("the orientation could not be checked against the IMU (--require-imu)")
    else:
        err = status.tilt_error_deg
        err_text = "?" if err is None else f"{err:.1f}"
        verdict = "agrees" if status.imu_check == "agrees" else "DISAGREES"
        lines.append(
            f"  orientation vs IMU gravity: {verdict} ({err_text} deg apart, bound {cfg.checks.tilt_max_deg:g} deg)"
        )
    if status.dropped.get("orientation", 0) or status.imu_check == "disagrees":
        failures.append(
            "the orientation disagrees with the IMU's gravity direction: check frame.up_axis and frame.body_axes"
        )
    for reason in ("jump", "invalid"):
        if status.dropped.get(reason, 0):
            failures.append(f"{status.dropped[reason]} samples dropped for {reason}")
    lines += [f"  FAIL: {f}" for f in failures] or ["  OK"]
    return CheckReport(passed=not failures, lines=lines)


def run_check(
    config: MocapBridgeConfig,
    marker_offset_torso_m: Any,
    session: zenoh.Session,
    *,
    seconds: float,
    robot_id: str = topics.DEFAULT_ROBOT_ID,
    require_imu: bool = False,
) -> CheckReport:
    """Run the pipeline for ``seconds`` without publishing, then judge it (:func:`check_report`)."""
    bridge = MocapBridge(config, marker_offset_torso_m, session, robot_id=robot_id, publish=False)
    bridge.start()
    try:
        bridge.run(seconds)
        status = bridge.status()
    finally:
        bridge.close()
    return check_report(bridge, status, require_imu=require_imu)
