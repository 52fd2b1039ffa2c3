"""Fault injection into the HIL plant: ``cmd/inject_fault`` requests and scenario-style schedules.

A fault is a :class:`core.messages.FaultSpec` (``kind``, ``node``, ``code``, ``probability``,
``duration`` s; 0 = until ``clear``, or one shot). :func:`validate_fault` checks one against the
plant's drives (pure); :class:`FaultInjector` applies it and undoes it after ``duration``;
:func:`load_fault_schedule` reads ``[[faults]]`` tables (``at`` = s after the robot left its
stand) that :class:`ScheduleRunner` injects on time.

Kinds, what the plant does, and the lowlevel supervisor's expected reaction with the canopen
backend (its defaults: 500 Hz, TPDO wait 1.5 ms, ``missed_cycles_fault`` 25, drive heartbeat
timeout 150 ms, IMU timeout 20 ms, mocap timeout 250 ms; drives' consumer 100 ms):

==================  ====================================================  ==========================================
kind                plant effect                                          supervisor
==================  ====================================================  ==========================================
``frame_drop``      every frame to / from the drives dropped with         p ≲ 0.05: tolerated (missing TPDOs counted);
                    ``probability`` for ``duration``                      p = 1: FAULT ``tpdo_timeout`` (the drives
                                                                          also fault on the master heartbeat, 0x8130)
``frame_delay``     frames delayed by ``code`` ms (default 5) with        TPDOs carry no SYNC counter: a late one is
                    ``probability``                                       taken as current (feedback latency), so
                                                                          delays below the drives' consumer timeout
                                                                          are tolerated; p = 1 beyond it (150 ms):
                                                                          the drives lose the master heartbeat →
                                                                          FAULT ``emcy_0x8130`` or ``drive_state``
                                                                          (``tpdo_timeout`` first with 25 missed
                                                                          cycles)
``frame_corrupt``   one payload bit flipped with ``probability`` (a       rare: mostly tolerated; p = 1: FAULT
                    fault CAN's CRC would catch; exercises validation)    ``drive_state`` (a corrupted controlword
                                                                          leaves OPERATION ENABLED), ``emcy_*``,
                                                                          ``nmt_state`` or ``tpdo_timeout``
``heartbeat_stop``  drive ``node`` stops its heartbeat producer           FAULT ``heartbeat_lost`` after 150 ms
``drive_fault``     drive ``node`` faults with EMCY ``code`` (0x8311      FAULT ``emcy_0x8311`` ("node 2
                    over-current, 0x3120 under-voltage, 0x7300            over-current"), ``emcy_0x3120``,
                    feedback, …); persistent for ``duration`` if > 0      ``emcy_0x7300``
``imu_dropout``     no VN-100 packet for ``duration``                     > 20 ms: FAULT ``imu_lost``; else tolerated
``imu_garbage``     ``code`` random bytes (default 64) before the next    tolerated (the parser resynchronises)
                    packet
``mocap_dropout``   each mocap sample dropped with ``probability`` (1:    p = 1 > 250 ms: FAULT ``mocap_lost`` (also
                    none) for ``duration``: the ``mocap`` topic and the   when no sample came since arming; disarmed, a
                    NatNet frames                                         mocap not yet up is a warning); > 100 ms
                                                                          (``mocap_timeout``) while RUNNING: SAFE first
                                                                          ("position invalid"); shorter: tolerated
                                                                          (position extrapolated); p = 0.2: tolerated
                                                                          (bridge: dropouts counted)
``mocap_occlusion`` NatNet: the body reported not tracked (params bit 0   bridge: the samples dropped, counted as not
                    clear; ``motioncapture`` omits it)                    visible; > 250 ms: FAULT ``mocap_lost``
``mocap_latency``   NatNet: frames sent ``code`` ms later (default 50;    bridge: tolerated, its latency reported;
                    a network delay, not stamped)                         the lowlevel dates samples by the latency
``mocap_stop``      NatNet: no frame at all                               bridge: stream stopped; FAULT ``mocap_lost``
                                                                          after 250 ms
``mocap_jump``      NatNet: position offset ``code`` mm (default 500) in  bridge: a jump beyond its bound, the samples
                    archer's +x                                           flagged or dropped, counted
``mocap_up_axis_``  NatNet: the pose published with the other up axis     bridge: orientation disagrees with the IMU's
``flipped``         (Y ↔ Z: a mis-set Motive "Up Axis")                   gravity, samples flagged or dropped
``bus_off``         error frame (bus-off) to every client, no frame for   FAULT ``bus_off`` at once; the drives take
                    ``duration``, the drives' connection-lost reaction    their 0x6007 reaction (fault); after a
                                                                          ``reset`` a new bus-off faults again
``clear``           every active fault undone                             —
==================  ====================================================  ==========================================

The NatNet kinds (``mocap_occlusion`` … ``mocap_up_axis_flipped``) act on
:class:`hil.natnet.NatNetStream` alone, for ``duration`` (0: until ``clear``); ``mocap_dropout``
acts on it and on the plant's own ``mocap`` topic (``hil.mocap.zenoh_topic``, off in the ``hil``
profile). Their reactions are the bridge's (``archer mocap``, which the ``hil`` profile reads mocap
through: tests/test_hil_mocap.py); a plant without the NatNet stream (``hil.mocap.enabled = false``)
refuses them.

The miswiring kinds (:data:`WIRING_KINDS`; ``[hil.wiring]`` in ``configs/hil.toml`` sets them from
the start, :class:`hil.config.WiringSettings`) change how the robot is wired, not the traffic, and are
what ``archer preflight`` (:mod:`lowlevel.preflight`) must catch, each on one check:
``wheel_nodes_swapped`` (``node`` and ``code`` = the other node: their motors and encoders
exchanged) → ``wheels``; ``wheel_reversed`` (``node``: motor and encoder polarity reversed) →
``wheels``; ``imu_upside_down`` (the VN-100 rotated 180° about the torso x axis) → ``imu``;
``wrong_identity`` (``node`` reports product code ``code``, default 0x00020000, in 0x1018:2) →
``bus``; ``low_supply`` (0x6079 of every drive = ``code`` mV, default 30000) → ``supply``; and
``mocap_up_axis_flipped`` (above; with ``[hil.wiring]`` the ``mocap`` topic too) → ``mocap``.
The lowlevel does not react to them: its commissioning checks the vendor id and rated data only.

The IMU faults act above the VN-100's transport (:class:`hil.imu.ImuSimulator`), so they and their
reactions are the same on the pty and over TCP (tests/test_hil_faults.py runs both).

After any FAULT the backend quick-stops the drives; none is left in OPERATION ENABLED with torque.
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated

import msgspec

from core import config as core_config
from core.messages import FaultSpec
from hil.bus import BusFaults
from hil.errors import HilError
from hil.plant import Plant

#: Every fault kind :class:`FaultInjector` understands.
KINDS = (
    "frame_drop",
    "frame_delay",
    "frame_corrupt",
    "heartbeat_stop",
    "drive_fault",
    "imu_dropout",
    "imu_garbage",
    "mocap_dropout",
    "mocap_occlusion",
    "mocap_latency",
    "mocap_stop",
    "mocap_jump",
    "mocap_up_axis_flipped",
    "bus_off",
    "wheel_nodes_swapped",
    "wheel_reversed",
    "imu_upside_down",
    "wrong_identity",
    "low_supply",
    "clear",
)
#: The miswiring kinds (``archer preflight`` catches each; ``[hil.wiring]`` sets them from the start):
#: until ``clear`` or ``duration``.
WIRING_KINDS = ("wheel_nodes_swapped", "wheel_reversed", "imu_upside_down", "wrong_identity", "low_supply")
#: The kinds that act on the NatNet stream alone (undone after ``duration``, or by ``clear``).
NATNET_KINDS = ("mocap_occlusion", "mocap_latency", "mocap_stop", "mocap_jump", "mocap_up_axis_flipped")
_NODE_KINDS = ("heartbeat_stop", "drive_fault", "wheel_nodes_swapped", "wheel_reversed", "wrong_identity")
_TIMED_KINDS = ("imu_dropout", "mocap_dropout", "bus_off")
#: ELMO EMCY codes with their names (any other non-zero 16-bit code is accepted too).
EMCY_CODES = {0x8311: "over-current", 0x3120: "under-voltage", 0x7300: "feedback error", 0xFF20: "STO"}
DEFAULT_DELAY_MS = 5
DEFAULT_GARBAGE_BYTES = 64
DEFAULT_MOCAP_LATENCY_MS = 50
DEFAULT_MOCAP_JUMP_MM = 500
DEFAULT_WRONG_PRODUCT_CODE = 0x00020000
DEFAULT_LOW_SUPPLY_MV = 30000


class FaultError(HilError, ValueError):
    """A fault request that cannot be applied (unknown kind, missing node, bad code or duration)."""


def validate_fault(spec: FaultSpec, nodes: set[int]) -> FaultSpec:
    """``spec`` if it can be applied to a plant with drive ``nodes``; else :class:`FaultError` saying why."""
    if spec.kind not in KINDS:
        raise FaultError(f"fault kind {spec.kind!r} unknown; have {', '.join(KINDS)}")
    if spec.kind in _NODE_KINDS and spec.node not in nodes:
        raise FaultError(f"fault {spec.kind} needs node = one of {sorted(nodes)}, got {spec.node}")
    if spec.kind == "drive_fault" and not 0 < spec.code <= 0xFFFF:
        raise FaultError(f"drive_fault needs an EMCY code 0x0001..0xFFFF (e.g. 0x8311), got 0x{spec.code:X}")
    if spec.kind in _TIMED_KINDS and spec.duration <= 0.0:
        raise FaultError(f"fault {spec.kind} needs a duration > 0 s")
    if spec.kind == "frame_delay" and spec.code > 1000:
        raise FaultError(f"frame_delay code is the delay in ms (≤ 1000), got {spec.code}")
    if spec.kind == "imu_garbage" and spec.code > 4096:
        raise FaultError(f"imu_garbage code is a byte count (≤ 4096), got {spec.code}")
    if spec.kind == "mocap_latency" and spec.code > 1000:
        raise FaultError(f"mocap_latency code is the extra delay in ms (≤ 1000), got {spec.code}")
    if spec.kind == "wheel_nodes_swapped" and (spec.code not in nodes or spec.code == spec.node):
        raise FaultError(f"wheel_nodes_swapped needs code = the other wheel node (not {spec.node}), got {spec.code}")
    if spec.kind == "low_supply" and spec.code > 200_000:
        raise FaultError(f"low_supply code is the DC link voltage in mV (≤ 200000), got {spec.code}")
    if spec.kind == "mocap_jump" and spec.code > 10_000:
        raise FaultError(f"mocap_jump code is the offset in mm (≤ 10000), got {spec.code}")
    return spec


def describe(spec: FaultSpec) -> str:
    """One line saying what ``spec`` does."""
    until = f" for {spec.duration:g} s" if spec.duration > 0.0 else ""
    if spec.kind == "drive_fault":
        name = EMCY_CODES.get(spec.code, "fault")
        return f"drive {spec.node} {name} (EMCY 0x{spec.code:04X}){until}"
    if spec.kind == "heartbeat_stop":
        return f"drive {spec.node} heartbeat stopped{until}"
    if spec.kind.startswith("frame_") or spec.kind == "mocap_dropout":
        return f"{spec.kind} p={spec.probability:g}{until}"
    if spec.kind == "mocap_latency":
        return f"mocap_latency +{spec.code or DEFAULT_MOCAP_LATENCY_MS} ms{until}"
    if spec.kind == "mocap_jump":
        return f"mocap_jump {(spec.code or DEFAULT_MOCAP_JUMP_MM) / 1000.0:g} m{until}"
    if spec.kind == "wheel_nodes_swapped":
        return f"wheel drives {spec.node} and {spec.code} swapped{until}"
    if spec.kind == "wheel_reversed":
        return f"wheel drive {spec.node} direction reversed{until}"
    if spec.kind == "wrong_identity":
        return f"drive {spec.node} product code 0x{spec.code or DEFAULT_WRONG_PRODUCT_CODE:08X}{until}"
    if spec.kind == "low_supply":
        return f"DC link {(spec.code or DEFAULT_LOW_SUPPLY_MV) / 1000.0:g} V{until}"
    return f"{spec.kind}{until}"


@dataclass
class _Active:
    spec: FaultSpec
    undo: Callable[[], None]
    timer: threading.Timer | None = None


@dataclass
class FaultInjector:
    """Applies :class:`~core.messages.FaultSpec` s to a running :class:`~hil.plant.Plant`."""

    plant: Plant
    seed: int = 0
    applied: list[tuple[float, FaultSpec]] = field(default_factory=list)
    _active: list[_Active] = field(default_factory=list)
    _frame: BusFaults = field(default_factory=BusFaults)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _rng: random.Random = field(init=False)

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)

    def apply(self, spec: FaultSpec) -> str:
        """Inject ``spec`` (validated); returns its description. Raises :class:`FaultError`."""
        validate_fault(spec, {d.node_id for d in self.plant.drives})
        if spec.kind == "clear":
            self.clear()
            return "cleared every active fault"
        one_shot = spec.kind in _NODE_KINDS or spec.kind == "imu_garbage"
        if one_shot and spec.probability < 1.0 and self._rng.random() >= spec.probability:
            return f"not injected (probability {spec.probability:g}): {describe(spec)}"
        undo = self._inject(spec)
        with self._lock:
            self.applied.append((time.monotonic(), spec))
            if undo is not None:
                active = _Active(spec, undo)
                self._active.append(active)
                if spec.duration > 0.0:
                    active.timer = threading.Timer(spec.duration, self._expire, args=(active,))
                    active.timer.daemon = True
                    active.timer.start()
        return describe(spec)

    def _inject(self, spec: FaultSpec) -> Callable[[], None] | None:
        plant, bus = self.plant, self.plant.bus
        kind = spec.kind
        if kind in ("frame_drop", "frame_delay", "frame_corrupt"):
            return self._frame_fault(spec)
        if kind == "heartbeat_stop":
            bus.stop_heartbeat(spec.node)
            return lambda: self._resume_heartbeat(spec.node)
        if kind == "drive_fault":
            persistent = spec.duration > 0.0
            bus.inject_fault(spec.node, spec.code, persistent=persistent)
            return (lambda: self._clear_drive(spec.node)) if persistent else None
        if kind == "imu_dropout":
            plant.imu.dropout(spec.duration)
            return None
        if kind == "imu_garbage":
            plant.imu.inject_garbage(spec.code or DEFAULT_GARBAGE_BYTES)
            return None
        if kind == "mocap_dropout":
            plant.mocap_dropout(spec.duration, spec.probability)
            return None
        if kind in NATNET_KINDS:
            return self._natnet_fault(spec)
        if kind in WIRING_KINDS:
            return self._wiring_fault(spec)
        bus.bus_off(spec.duration)
        return None

    def _frame_fault(self, spec: FaultSpec) -> Callable[[], None]:
        field_name = {
            "frame_drop": "drop_probability",
            "frame_delay": "delay_probability",
            "frame_corrupt": "corrupt_probability",
        }[spec.kind]
        with self._lock:
            changes: dict[str, float] = {field_name: spec.probability}
            if spec.kind == "frame_delay":
                changes["delay"] = (spec.code or DEFAULT_DELAY_MS) / 1000.0
            self._frame = replace(self._frame, **changes)
            self.plant.bus.set_faults(self._frame)

        def undo() -> None:
            with self._lock:
                self._frame = replace(self._frame, **{field_name: 0.0})
                self.plant.bus.set_faults(self._frame)

        return undo

    def _natnet_fault(self, spec: FaultSpec) -> Callable[[], None]:
        stream = self.plant.natnet
        if stream is None:
            raise FaultError(f"fault {spec.kind} needs the NatNet mocap stream: hil.mocap.enabled is false")
        faults = stream.faults
        if spec.kind == "mocap_occlusion":
            faults.occluded = True
            return lambda: setattr(faults, "occluded", False)
        if spec.kind == "mocap_latency":
            faults.extra_latency_s = (spec.code or DEFAULT_MOCAP_LATENCY_MS) / 1000.0
            return lambda: setattr(faults, "extra_latency_s", 0.0)
        if spec.kind == "mocap_stop":
            faults.stopped = True
            return lambda: setattr(faults, "stopped", False)
        if spec.kind == "mocap_jump":
            faults.jump_m = ((spec.code or DEFAULT_MOCAP_JUMP_MM) / 1000.0, 0.0, 0.0)
            return lambda: setattr(faults, "jump_m", (0.0, 0.0, 0.0))
        faults.up_axis_flipped = True
        return lambda: setattr(faults, "up_axis_flipped", False)

    def _wiring_fault(self, spec: FaultSpec) -> Callable[[], None]:
        plant = self.plant
        try:
            if spec.kind == "wheel_nodes_swapped":
                plant.swap_wheel_nodes(spec.node, spec.code)
                return lambda: plant.swap_wheel_nodes(spec.node, spec.code)
            if spec.kind == "wheel_reversed":
                plant.reverse_wheel(spec.node)
                return lambda: plant.reverse_wheel(spec.node, False)
        except HilError as exc:
            raise FaultError(f"fault {spec.kind}: {exc}") from exc
        if spec.kind == "imu_upside_down":
            plant.imu_upside_down = True
            return lambda: setattr(plant, "imu_upside_down", False)
        if spec.kind == "wrong_identity":
            plant.set_product_code(spec.node, spec.code or DEFAULT_WRONG_PRODUCT_CODE)
            return lambda: plant.set_product_code(spec.node, None)
        plant.set_supply_mv(spec.code or DEFAULT_LOW_SUPPLY_MV)
        return lambda: plant.set_supply_mv(plant.config.wiring.supply_mv)

    def _resume_heartbeat(self, node: int) -> None:
        with self.plant.bus.lock:
            self.plant.bus.drive(node).resume_heartbeat()

    def _clear_drive(self, node: int) -> None:
        with self.plant.bus.lock:
            self.plant.bus.drive(node).clear_fault_condition()

    def _expire(self, active: _Active) -> None:
        with self._lock:
            if active not in self._active:
                return
            self._active.remove(active)
        active.undo()

    def clear(self) -> None:
        """Undo every active fault now."""
        with self._lock:
            active, self._active = self._active, []
        for item in active:
            if item.timer is not None:
                item.timer.cancel()
            item.undo()

    @property
    def active(self) -> tuple[FaultSpec, ...]:
        """The faults in effect (with an undo pending)."""
        with self._lock:
            return tuple(a.spec for a in self._active)


# --------------------------------------------------------------------------- schedules


class ScheduledFault(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One ``[[faults]]`` table: ``at`` s after the robot left its stand, and the fault."""

    at: Annotated[float, msgspec.Meta(ge=0.0)]
    kind: str
    node: Annotated[int, msgspec.Meta(ge=0, le=127)] = 0
    code: Annotated[int, msgspec.Meta(ge=0, le=0xFFFFFFFF)] = 0
    probability: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 1.0
    duration: Annotated[float, msgspec.Meta(ge=0.0)] = 0.0

    def spec(self) -> FaultSpec:
        return FaultSpec(
            kind=self.kind, node=self.node, code=self.code, probability=self.probability, duration=self.duration
        )


class FaultScheduleFile(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A fault schedule file: ``[[faults]]`` tables (other top-level tables of a scenario are ignored
    only if listed here; this file holds faults alone)."""

    faults: tuple[ScheduledFault, ...] = ()


def load_fault_schedule(path: Path | str, nodes: set[int] | None = None) -> tuple[ScheduledFault, ...]:
    """The ``[[faults]]`` of a TOML file, sorted by ``at``; each validated (``nodes``: the drives)."""
    table = core_config.read_toml(path)
    schedule = core_config.convert(table, FaultScheduleFile, source=str(path)).faults
    for item in schedule:
        validate_fault(item.spec(), nodes if nodes is not None else {1, 2, 3, 4})
    return tuple(sorted(schedule, key=lambda f: f.at))


class ScheduleRunner:
    """Injects a schedule through an injector, timed from the moment the plant released the robot."""

    def __init__(self, injector: FaultInjector, schedule: tuple[ScheduledFault, ...], poll: float = 0.005) -> None:
        self.injector = injector
        self.schedule = schedule
        self.poll = poll
        self.done: list[tuple[ScheduledFault, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hil-faults", daemon=True)

    def start(self) -> ScheduleRunner:
        self._thread.start()
        return self

    def _run(self) -> None:
        pending = list(self.schedule)
        plant = self.injector.plant
        while pending and not self._stop.wait(self.poll):
            if plant.released_at is None:
                continue
            elapsed = time.monotonic() - plant.released_at
            while pending and pending[0].at <= elapsed:
                item = pending.pop(0)
                self.done.append((item, self.injector.apply(item.spec())))

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
