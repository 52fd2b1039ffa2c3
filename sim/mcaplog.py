"""The MCAP log of a simulated run (``archer sim run --out DIR`` → ``DIR/run.mcap``).

Same conventions as the session recorder (``deploy/recorder.py``), so one reader
handles both: one channel per wire topic, ``topic`` = the Zenoh key
(``archer/<robot>/state`` …), ``message_encoding`` "json", schema
``archer.<Struct>`` with the JSON Schema of :func:`core.messages.json_schema`
(schema encoding "jsonschema"), ``sequence`` = the message's ``seq``. Written:

- ``state`` (the lowlevel's estimate) and ``truth`` (the twin) at the wire rate,
  200 Hz (every ``decimation``-th physics step);
- ``plan`` and ``mpc/stats`` at every MPC update (``log_time`` = the plan's
  delivery to the lowlevel, ``publish_time`` = its state's time);
- ``setpoint`` at the start of every piece of the reference.

Times are simulated robot time (s → ns), for ``log_time`` and ``publish_time``
alike (there is no wall clock in a simulated run). A metadata record
``archer.sim`` holds the scenario name, options and the metrics JSON.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import msgspec
import numpy as np
from mcap.writer import Writer

from core import messages
from core.topics import DEFAULT_ROBOT_ID, TOPICS
from sim.harness import RunLog, RunResult

#: Physics steps between logged ``state`` / ``truth`` messages (1 kHz / 5 = 200 Hz).
DEFAULT_DECIMATION = 5


def _ns(t: float) -> int:
    return max(0, round(t * 1e9))


class McapLog:
    """A small MCAP writer for wire messages: ``write(name, msg, log_t)``, then :meth:`close`."""

    def __init__(self, path: Path | str, robot_id: str = DEFAULT_ROBOT_ID) -> None:
        self.path = Path(path)
        self._stream = self.path.open("wb")
        self._writer = Writer(self._stream)
        self._writer.start(profile="", library="archer-sim")
        self._channels: dict[str, int] = {}
        for name, topic in TOPICS.items():
            schema_id = self._writer.register_schema(
                f"archer.{topic.message_type.__name__}",
                "jsonschema",
                json.dumps(messages.json_schema(topic.message_type)).encode(),
            )
            self._channels[name] = self._writer.register_channel(
                topic.key(robot_id), "json", schema_id, {"source": "sim", "topic_name": topic.name}
            )
        self.counts: dict[str, int] = dict.fromkeys(TOPICS, 0)

    def write(self, name: str, msg: messages.Message, log_t: float | None = None) -> None:
        """Write ``msg`` on topic ``name`` (a key of :data:`core.topics.TOPICS`) at ``log_t`` (default ``msg.t``) s."""
        self._writer.add_message(
            self._channels[name],
            log_time=_ns(msg.t if log_t is None else log_t),
            data=messages.encode(msg),
            publish_time=_ns(msg.t),
            sequence=msg.seq % 2**32,
        )
        self.counts[name] += 1

    def metadata(self, name: str, data: Mapping[str, object]) -> None:
        """A metadata record; values that are not strings are written as JSON."""
        self._writer.add_metadata(
            name, {k: v if isinstance(v, str) else msgspec.json.encode(v).decode() for k, v in data.items()}
        )

    def close(self) -> None:
        """Write the summary and close the file."""
        self._writer.finish()
        self._stream.close()

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _kinematics(log: RunLog, k: int, seq: int, prefix: str) -> dict[str, object]:
    def col(name: str) -> np.ndarray:
        return np.asarray(getattr(log, prefix + name)[k])

    return {
        "seq": seq,
        "t": float(log.t[k]),
        "position": messages.as_vec3(col("position")),
        "quat_wxyz": messages.as_quat_wxyz(col("quat_wxyz")),
        "velocity": messages.as_vec3(col("velocity")),
        "angular_velocity_body": messages.as_vec3(col("angular_velocity_body")),
        "contact": bool(col("contact")),
        "wheel_angles": messages.as_vec3(col("wheel_angles")),
        "wheel_speeds": messages.as_vec3(col("wheel_speeds")),
        "foot_deflection": float(np.clip(col("foot_deflection"), *messages.FOOT_DEFLECTION_RANGE_M)),
        "foot_velocity": float(col("foot_velocity")),
    }


def write_run_log(
    result: RunResult, path: Path | str, *, decimation: int = DEFAULT_DECIMATION, robot_id: str = DEFAULT_ROBOT_ID
) -> dict[str, int]:
    """Write ``result`` as MCAP at ``path`` (see the module docstring); messages written per topic."""
    log = result.log
    records = sorted(log.mpc, key=lambda r: r.t_delivered)
    with McapLog(path, robot_id) as out:
        out.metadata(
            "archer.sim",
            {
                "scenario": result.scenario.name,
                "controller": result.options.controller,
                "delay": str(result.options.delay),
                "limits": result.scenario.scenario.limits,
                "seed": str(result.scenario.scenario.seed),
                "metrics": result.metrics,
            },
        )
        for i, (t_from, setpoint) in enumerate(result.reference.segments):
            out.write("setpoint", msgspec.structs.replace(setpoint, seq=i, t=t_from, source="scenario"))
        r = 0
        for k in range(0, log.n, decimation):
            t = float(log.t[k])
            while r < len(records) and records[r].t_delivered <= t:
                out.write("plan", records[r].plan, records[r].t_delivered)
                out.write("mpc_stats", records[r].stats, records[r].t_delivered)
                r += 1
            seq = k // decimation
            out.write("state", messages.State(**_kinematics(log, k, seq, "est_")))  # type: ignore[arg-type]
            out.write("truth", messages.Truth(**_kinematics(log, k, seq, "")))  # type: ignore[arg-type]
        for record in records[r:]:
            out.write("plan", record.plan, record.t_delivered)
            out.write("mpc_stats", record.stats, record.t_delivered)
        return dict(out.counts)
