"""A :class:`hil.plant.Plant` in its own process, driven over pipes (tests and ``archer bench hil``).

The plant's real-time loop (1 kHz physics, drive ticks, socketcand I/O, VN-100) and a canopen
master in one interpreter compete for one GIL: on a loaded 2-core machine the master's SYNCs,
the plant's TPDOs and the master heartbeat then arrive tens of milliseconds late and detectors
fire that have nothing to do with the test. :class:`PlantProcess` keeps the plant in a child
process (``multiprocessing`` *spawn*: a fresh interpreter, no inherited threads) — the same
separation as ``archer hil`` next to ``archer lowlevel`` — while the parent still inspects the
drives (CiA 402 states, torques, object dictionary, transitions) the way an in-process test would.

One child hosts one plant at a time: :meth:`PlantProcess.open` stops the current plant (if any)
and starts a fresh one from a :class:`~hil.config.HilConfig`, so a test module pays the child's
start-up (imports of MuJoCo, python-can, canopen: seconds on a loaded machine) once.

Two pipes: requests / replies (one at a time, under a lock; an exception raised in the child
comes back as a :class:`~hil.errors.HilError` naming it) and events pushed by the child — mocap
samples and ``truth`` at ``truth_rate_hz`` — that a reader thread hands to :attr:`on_mocap` /
:attr:`on_truth`. Events of a previous plant are dropped (each carries the plant's generation).
"""

from __future__ import annotations

import multiprocessing
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from core.messages import FaultSpec
from hil.config import HilConfig
from hil.drive import ConsumerExpiry, DriveConfig, Transition
from hil.errors import HilError
from hil.plant import MocapSink, PlantStats, TruthSink
from lowlevel.drivers.cia402 import State402
from sim.twin import TruthSample

#: s to wait for the child to start (imports) or for a reply; generous, never a measurement.
DEFAULT_TIMEOUT = 120.0
#: GIL switch interval (s) in the child: its I/O threads get the interpreter within 0.5 ms
#: instead of the default 5 ms when the physics thread is busy catching up.
CHILD_SWITCH_INTERVAL = 5e-4


@dataclass(frozen=True)
class PlantInfo:
    """Where the plant in the child serves: socketcand ``port``, VN-100 ``imu_path`` (the pty slave or
    the ``socket://`` URL) and ``imu_link`` (what ``canopen.imu.path`` should name: see
    :attr:`hil.plant.Plant.imu_link`)."""

    port: int
    imu_path: str
    imu_link: str


class PlantProcess:
    """A child process hosting one plant at a time; see the module docstring.

    :param timeout: s to wait for the child's start and each reply (then :class:`HilError`).
    """

    def __init__(self, *, timeout: float = DEFAULT_TIMEOUT) -> None:
        self.timeout = timeout
        self.on_mocap: MocapSink | None = None
        self.on_truth: TruthSink | None = None
        self.info: PlantInfo | None = None
        self._ctx = multiprocessing.get_context("spawn")
        self._process: Any = None
        self._requests: Connection | None = None
        self._events: Connection | None = None
        self._reader: threading.Thread | None = None
        self._lock = threading.Lock()
        self._generation = 0

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> PlantProcess:
        """Spawn the child and wait until it can take requests."""
        if self._process is not None:
            return self
        parent_req, child_req = self._ctx.Pipe()
        parent_ev, child_ev = self._ctx.Pipe(duplex=False)
        process = self._ctx.Process(target=_child_main, args=(child_req, child_ev), name="hil-plant", daemon=True)
        process.start()
        child_req.close()
        child_ev.close()
        self._process, self._requests, self._events = process, parent_req, parent_ev
        if not parent_req.poll(self.timeout):
            self.stop()
            raise HilError(f"the plant process did not start within {self.timeout:g} s")
        parent_req.recv()
        self._reader = threading.Thread(target=self._read_events, name="hil-plant-events", daemon=True)
        self._reader.start()
        return self

    def open(
        self,
        config: HilConfig,
        *,
        lockstep: bool = False,
        drives: Sequence[DriveConfig] | None = None,
        port: int = 0,
        imu_link: str = "",
        imu_port: int = 0,
        seed: int | None = None,
    ) -> PlantInfo:
        """Stop the current plant and start a fresh one (robot from ``config.limits``); the bus ``port``
        and the TCP transport's ``imu_port`` are ephemeral by default (read them in the :class:`PlantInfo`)."""
        self.start()
        with self._lock:
            self._generation += 1
            generation = self._generation
        options = {
            "lockstep": lockstep,
            "drives": drives,
            "port": port,
            "imu_link": imu_link,
            "imu_port": imu_port,
            "seed": seed,
        }
        port_, imu_path, link = self._call("open", config, generation, options)
        self.info = PlantInfo(port_, imu_path, link)
        return self.info

    def close_plant(self) -> None:
        """Stop the current plant (the child stays)."""
        if self._process is not None and self._process.is_alive():
            self._call("close")
        self.info = None

    def stop(self) -> None:
        """Stop the plant and end the child."""
        if self._requests is not None:
            try:
                if self._process is not None and self._process.is_alive():
                    self._call("exit")
            except (HilError, OSError, EOFError):
                pass
            self._requests.close()
            self._requests = None
        if self._process is not None:
            self._process.join(timeout=10.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join()
            self._process = None
        if self._reader is not None:
            self._reader.join(timeout=5.0)
            self._reader = None
        if self._events is not None:
            self._events.close()
            self._events = None
        self.info = None

    def __enter__(self) -> PlantProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ queries of the current plant

    @property
    def port(self) -> int:
        """The socketcand port of the current plant."""
        return self._info().port

    @property
    def imu_link(self) -> str:
        """The VN-100 pty symlink of the current plant."""
        return self._info().imu_link

    def drive_states(self) -> dict[int, State402]:
        """The CiA 402 state of every drive, by node id."""
        return dict(self._call("drive_states"))

    def nmt_states(self) -> dict[int, str | None]:
        """The NMT state name of every drive (None before power-on), by node id."""
        return dict(self._call("nmt_states"))

    def torque_commands(self) -> dict[int, float]:
        """Motor torque (N·m) each drive produces now, by node id."""
        return dict(self._call("torque_commands"))

    def od_get(self, node: int, index: int, sub: int = 0) -> Any:
        """Object ``index:sub`` of drive ``node``'s object dictionary."""
        return self._call("od_get", node, index, sub)

    def transitions(self, node: int) -> list[Transition]:
        """The CiA 402 transitions of drive ``node`` so far (drive time, old, new, reason)."""
        return list(self._call("transitions", node))

    def consumer_expiries(self, node: int) -> list[ConsumerExpiry]:
        """Every heartbeat-consumer timeout drive ``node`` detected (drive times; see :class:`ConsumerExpiry`)."""
        return list(self._call("consumer_expiries", node))

    def stats(self) -> PlantStats:
        """Times, realtime factor and the bus counters now."""
        result: PlantStats = self._call("stats")
        return result

    def truth(self) -> TruthSample:
        """The twin's exact state now."""
        result: TruthSample = self._call("truth")
        return result

    def inject(self, spec: FaultSpec) -> str:
        """Apply a fault (:class:`hil.faults.FaultInjector`); what was done."""
        return str(self._call("inject", spec))

    def clear_faults(self) -> None:
        """Undo every injected fault."""
        self._call("clear_faults")

    # ------------------------------------------------------------------ plumbing

    def _info(self) -> PlantInfo:
        if self.info is None:
            raise HilError("no plant open in the plant process (call open())")
        return self.info

    def _call(self, method: str, *args: Any) -> Any:
        with self._lock:
            conn = self._requests
            if conn is None:
                raise HilError(f"plant process not started (request {method})")
            conn.send((method, args))
            if not conn.poll(self.timeout):
                raise HilError(f"the plant process did not answer {method} within {self.timeout:g} s")
            ok, value = conn.recv()
        if not ok:
            raise HilError(f"plant process: {method} failed: {value}")
        return value

    def _read_events(self) -> None:
        events = self._events
        assert events is not None
        while True:
            try:
                generation, kind, payload = events.recv()
            except (EOFError, OSError):
                return
            if generation != self._generation:
                continue
            if kind == "mocap" and self.on_mocap is not None:
                self.on_mocap(*payload)
            elif kind == "truth" and self.on_truth is not None:
                self.on_truth(payload)


# --------------------------------------------------------------------------- the child


class _Host:
    """The child's side: one plant at a time, events to the parent."""

    def __init__(self, events: Connection) -> None:
        self._events = events
        self._events_lock = threading.Lock()
        self._plant: Any = None
        self._injector: Any = None

    def _emit(self, generation: int, kind: str) -> Callable[..., None]:
        def send(*payload: Any) -> None:
            with self._events_lock:
                self._events.send((generation, kind, payload if kind == "mocap" else payload[0]))

        return send

    def open(self, config: HilConfig, generation: int, options: dict[str, Any]) -> tuple[int, str, str]:
        from core.params import load_robot
        from hil.faults import FaultInjector
        from hil.plant import Plant

        self.close()
        robot = load_robot(config.limits)
        plant = Plant(
            robot,
            config,
            lockstep=options["lockstep"],
            drives=options["drives"],
            port=options["port"],
            imu_link=options["imu_link"],
            imu_port=options["imu_port"],
            seed=options["seed"],
            on_mocap=self._emit(generation, "mocap"),
            on_truth=self._emit(generation, "truth"),
        )
        plant.start()
        self._plant = plant
        self._injector = FaultInjector(plant, seed=config.seed if options["seed"] is None else options["seed"])
        return plant.port, plant.imu_path, plant.imu_link

    def close(self) -> None:
        if self._injector is not None:
            self._injector.clear()
            self._injector = None
        if self._plant is not None:
            self._plant.stop()
            self._plant = None

    def plant(self) -> Any:
        if self._plant is None:
            raise HilError("no plant open")
        return self._plant

    def drive_states(self) -> dict[int, State402]:
        return dict(self.plant().drive_states())

    def nmt_states(self) -> dict[int, str | None]:
        plant = self.plant()
        with plant.bus.lock:
            return {d.node_id: None if d.nmt_state is None else d.nmt_state.name for d in plant.drives}

    def torque_commands(self) -> dict[int, float]:
        return dict(self.plant().bus.torque_commands())

    def od_get(self, node: int, index: int, sub: int) -> Any:
        bus = self.plant().bus
        with bus.lock:
            return bus.drive(node).store.get(index, sub)

    def transitions(self, node: int) -> list[Transition]:
        bus = self.plant().bus
        with bus.lock:
            return list(bus.drive(node).transitions)

    def consumer_expiries(self, node: int) -> list[ConsumerExpiry]:
        bus = self.plant().bus
        with bus.lock:
            return list(bus.drive(node).consumer_expiries)

    def stats(self) -> PlantStats:
        result: PlantStats = self.plant().stats()
        return result

    def truth(self) -> TruthSample:
        result: TruthSample = self.plant().truth()
        return result

    def inject(self, spec: FaultSpec) -> str:
        self.plant()
        return str(self._injector.apply(spec))

    def clear_faults(self) -> None:
        if self._injector is not None:
            self._injector.clear()


def _child_main(requests: Connection, events: Connection) -> None:
    """The child process: serve requests until ``exit`` or the parent goes away."""
    import logging
    import sys

    sys.setswitchinterval(CHILD_SWITCH_INTERVAL)
    logging.getLogger("can").setLevel(logging.ERROR)
    host = _Host(events)
    requests.send((True, None))
    try:
        while True:
            try:
                method, args = requests.recv()
            except (EOFError, OSError):
                return
            if method == "exit":
                host.close()
                requests.send((True, None))
                return
            try:
                result = getattr(host, method)(*args)
            except Exception as exc:  # every failure goes back to the parent, named
                requests.send((False, f"{type(exc).__name__}: {exc}"))
            else:
                requests.send((True, result))
    finally:
        host.close()
        events.close()
