"""The ``archer hil`` process: the plant on the bus, its sensors on Zenoh, fault injection.

- :class:`hil.plant.Plant` (socketcand server, four drives, VN-100 pty, twin in real time or
  lockstep); the VN-100's port (the pty slave, linked at ``imu.link``, or the TCP transport's
  ``socket://`` URL) is announced on stdout;
- ``mocap`` (120 Hz, with latency) and ``truth`` (200 Hz) published (:mod:`hil.mocap`);
- the ``cmd/inject_fault`` queryable: a :class:`core.messages.CommandRequest` whose ``fault``
  (:class:`core.messages.FaultSpec`) goes to :class:`hil.faults.FaultInjector`; the reply is a
  :class:`core.messages.CommandReply` (``ok``, ``error``, ``detail.fault``);
- an optional fault schedule (:func:`hil.faults.load_fault_schedule`);
- ``alive/hil`` liveliness token; with ``stats_file`` a JSON object of :meth:`HilProcess.stats`
  rewritten every second (``realtime_factor`` and ``bus_load_fraction`` over the last second).
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from core import messages, topics
from core.errors import WireError
from core.params import Robot
from hil.config import HilConfig
from hil.faults import FaultError, FaultInjector, ScheduledFault, ScheduleRunner
from hil.mocap import MocapPublisher, TruthPublisher
from hil.plant import Plant

_LOG = logging.getLogger("archer.hil")


class HilProcess:
    """A plant wired to a Zenoh session for robot ``robot_id``; :meth:`run` until :meth:`stop`."""

    def __init__(
        self,
        robot: Robot,
        config: HilConfig,
        session: zenoh.Session,
        *,
        robot_id: str = topics.DEFAULT_ROBOT_ID,
        lockstep: bool = False,
        port: int | None = None,
        imu_link: str | None = None,
        seed: int | None = None,
        schedule: tuple[ScheduledFault, ...] = (),
        stats_file: str | Path | None = None,
    ) -> None:
        self.robot_id = topics.validate_robot_id(robot_id)
        self.session = session
        self.mocap = MocapPublisher(session, self.robot_id)
        self.truth = TruthPublisher(session, self.robot_id)
        self.plant = Plant(
            robot,
            config,
            lockstep=lockstep,
            port=port,
            imu_link=imu_link,
            seed=seed,
            on_mocap=self.mocap.publish,
            on_truth=self.truth.publish,
        )
        self.injector = FaultInjector(self.plant, seed=config.seed if seed is None else seed)
        self.runner = ScheduleRunner(self.injector, schedule)
        self.stats_file = Path(stats_file) if stats_file else None
        self.decode_errors = 0
        self._stop = threading.Event()
        self._queryable: Any = None
        self._token: Any = None
        self._last: tuple[float, float, int] | None = None

    def start(self) -> HilProcess:
        """Start the plant, the queryable, the liveliness token and the schedule."""
        self.plant.start()
        self._queryable = self.session.declare_queryable(
            topics.cmd_key(self.robot_id, "inject_fault"), self._on_inject, complete=True
        )
        self._token = self.session.liveliness().declare_token(topics.alive_key(self.robot_id, "hil"))
        self.runner.start()
        return self

    def announce(self) -> str:
        """The line printed on stdout once the bus is up."""
        plant = self.plant
        link = f" (link {plant.imu_link})" if plant.imu_link and plant.imu_link != plant.imu_path else ""
        return (
            f"hil: socketcand on {plant.server.host}:{plant.port} channel {plant.server.channel}; "
            f"imu {plant.config.imu.transport} {plant.imu_path}{link}; "
            f"{'lockstep' if plant.lockstep else 'real time'}; robot {self.robot_id}"
        )

    def _on_inject(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            request = messages.decode(payload, messages.CommandRequest)
        except WireError as exc:
            self.decode_errors += 1
            reply = messages.CommandReply(ok=False, error=f"bad request: {exc}")
        else:
            reply = self.inject(request)
        query.reply(query.key_expr, messages.encode(reply))

    def inject(self, request: messages.CommandRequest) -> messages.CommandReply:
        """Apply ``request.fault``; the reply says what was done or why not."""
        if request.fault is None:
            return messages.CommandReply(ok=False, error="inject_fault needs a `fault` (FaultSpec)")
        try:
            done = self.injector.apply(request.fault)
        except FaultError as exc:
            return messages.CommandReply(ok=False, error=str(exc))
        _LOG.warning("injected %s", done)
        return messages.CommandReply(ok=True, detail={"fault": done})

    def stats(self) -> dict[str, Any]:
        """Realtime factor and bus load (over the last call's interval, or since start)."""
        s = self.plant.stats()
        now = time.monotonic()
        if self._last is None:
            rtf, load = s.realtime_factor, s.bus.load_fraction
        else:
            t0, sim0, bits0 = self._last
            wall = max(now - t0, 1e-9)
            rtf = (s.sim_s - sim0) / wall
            load = (s.bus.bits - bits0) / (self.plant.server.bitrate * wall)
        self._last = (now, s.sim_s, s.bus.bits)
        return {
            "realtime_factor": rtf,
            "bus_load_fraction": load,
            "sim_s": s.sim_s,
            "wall_s": s.wall_s,
            "late_steps": s.late_steps,
            "lost_s": s.lost_s,
            "released": s.released,
            "frames": s.bus.frames,
            "error_frames": s.bus.error_frames,
            "clients": s.bus.clients,
            "imu_packets_written": self.plant.imu.packets_written,
            "imu_packets_dropped": self.plant.imu.packets_dropped,
            "faults_injected": len(self.injector.applied),
        }

    def _write_stats(self) -> None:
        if self.stats_file is None:
            return
        tmp = self.stats_file.with_suffix(self.stats_file.suffix + ".tmp")
        tmp.write_text(json.dumps(self.stats()))
        os.replace(tmp, self.stats_file)

    def stop(self) -> None:
        self._stop.set()

    def run(self, duration: float | None = None) -> None:
        """Serve until :meth:`stop` (or ``duration`` s of wall time), writing stats every second."""
        t_end = None if duration is None else time.monotonic() + duration
        while not self._stop.wait(1.0 if t_end is None else max(0.0, min(1.0, t_end - time.monotonic()))):
            self._write_stats()
            if t_end is not None and time.monotonic() >= t_end:
                break

    def close(self) -> None:
        """Undo faults, stop the plant, undeclare everything."""
        self.runner.stop()
        self.injector.clear()
        self.plant.stop()
        for entity in (self._queryable, self._token):
            if entity is not None:
                entity.undeclare()
        self.mocap.close()
        self.truth.close()
