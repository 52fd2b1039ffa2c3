"""The HIL plant: the MuJoCo twin coupled to the simulated drives, the VN-100 (pty or TCP) and mocap.

Per 1 ms physics step (:meth:`Plant._step`, under the drive bus's lock):

1. each wheel drive's :meth:`~hil.drive.Drive.torque_command` (N·m, zero unless OPERATION
   ENABLED) is the wheel torque; the foot drive's motor-shaft torque τ becomes the cable pull
   ``f = max(τ, 0) · gear / pulley_radius`` (the cable only pulls);
2. :meth:`sim.twin.Twin.step`;
3. the twin's wheel angles / speeds and foot deflection / rate are the drives' encoder
   feedback (:meth:`~hil.drive.Drive.set_feedback`; the drives quantize to counts);
4. the IMU sample (the twin's sensor model: VN-100 noise) is what the VN-100 writes next, a fresh
   mocap sample (the sensor model's rate and latency) goes to ``on_mocap(position, latency,
   t)`` (unless ``mocap.zenoh_topic`` is false: then NatNet is the only mocap), the torso pose
   to the NatNet stream (``mocap`` settings, :mod:`hil.natnet`: it samples at
   ``mocap.rate_hz`` and queues the frames due), and ``on_truth(TruthSample)`` runs at
   ``truth_rate_hz``. The NatNet frames go out with the other publications, after the bus is
   served and outside its lock, through a non-blocking socket.

**Real time** (default): one thread (:meth:`Plant._run`) serves the socketcand clients (the
server's :meth:`~hil.socketcand.SocketcandServer.poll`), ticks the drives
(:meth:`~hil.bus.DriveBus.tick_due`), steps the physics at 1 kHz of wall-clock time whether or not
the master keeps up — late commands have physical consequences — and writes the VN-100 packets
at ``imu.rate_hz`` (:meth:`~hil.imu.ImuSimulator.write_due`, the packets due since the last wake-up in
one write). A SYNC first brings the physics up to the wall clock, so its TPDOs sample the state
at the SYNC; otherwise the steps run when the loop wakes (a frame, or the clock
:data:`STEP_SLACK` after a step is due). After a stall it runs
the missed steps at once (at most ``max_catchup`` per wake-up; beyond that the plant loses time,
counted in :attr:`PlantStats.lost_s`). Everything alive when it starts is frozen out of the
cyclic garbage collector (``gc.freeze``: a full collection stopped the loop for 85–115 ms).

**Lockstep** (``lockstep=True``): no physics thread. On every SYNC from the master, before the
drives see it (:class:`hil.bus.DriveBus` ``sync_hook``), the plant runs
``lockstep_steps_per_sync`` physics steps — each preceded by a drive tick of one step (the
current loop during the simulated period) — and writes one VN-100 packet; the TPDOs the SYNC
triggers then sample the state at the end of that period. Nothing depends on scheduling.

**Stand** (``stand``): the torso is held in place (:meth:`sim.twin.Twin.hold`), the robot on its
stand, until the simulated operator lets go. ``"until_commanded"`` (default) releases it — once,
for good — when every drive is OPERATION ENABLED and either (a) a drive produces torque (the
controller is commanding: tracking or correcting an attitude error), or (b) every drive has
been enabled without interruption for ``release_after`` s of simulated time (an attitude hold
of an exactly upright robot commands exactly zero and would otherwise never be released;
0 disables (b)). A drive leaving OPERATION ENABLED restarts the (b) count. ``"always"`` never
lets go (bus tests), ``"gimbal"`` holds only the torso's position for good (it turns freely about its
origin, a gimbal stand: ``archer preflight`` sees the wheels' reactions without the robot dropping
onto its foot and hopping), ``"none"`` drops the robot at once. :attr:`Plant.release_reason` says which.

**Drive time**: in real time the drives tick on the wall clock (``tick_hz``, from the loop) and
stamp a monitored heartbeat with its arrival time; in lockstep they tick only on SYNC, on
simulated time, so their heartbeat producers and consumers count SYNC periods, not scheduling
delays (the canopen backend's lockstep master sends its heartbeat every ``master_heartbeat_ms``
of robot time to match).
"""

from __future__ import annotations

import os
import random
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import numpy.typing as npt

from core import heap
from core.params import Robot
from core.so3 import quat_conj_wxyz, quat_from_rpy_wxyz, quat_mul_wxyz, quat_rotate_wxyz
from hil.bus import DriveBus
from hil.bus_stats import BusStatsSnapshot
from hil.config import HilConfig, WiringSettings
from hil.drive import Drive, DriveConfig, drive_configs
from hil.errors import HilError
from hil.imu import ImuSimulator, open_transport
from hil.natnet import NatNetStream
from hil.socketcand import SocketcandServer
from lowlevel.drivers.cia402 import State402
from sim.twin import TruthSample, Twin

FloatArray = npt.NDArray[np.float64]
MocapSink = Callable[[FloatArray, float, float], None]
TruthSink = Callable[[TruthSample], None]
#: |torque| (N·m) above which a drive counts as producing torque (stand release).
TORQUE_EPS = 1e-9
#: s a due physics step may wait for a bus frame to wake the real-time loop (then the clock does):
#: more than the 500 Hz master's SYNC period minus a step, so its SYNCs wake the loop, not the clock.
STEP_SLACK = 1.5e-3
#: Release reasons (:attr:`Plant.release_reason`).
RELEASE_NONE = "stand none"
RELEASE_TORQUE = "drive torque"
RELEASE_TIME = "drives enabled for release_after"


@dataclass(frozen=True)
class PlantStats:
    """Simulated time ``sim_s``, wall time ``wall_s`` since start, their ratio, late and lost time."""

    sim_s: float
    wall_s: float
    realtime_factor: float
    steps: int
    late_steps: int
    lost_s: float
    released: bool
    release_reason: str
    bus: BusStatsSnapshot


class Plant:
    """Twin + drives + VN-100 + mocap of one robot; see the module docstring.

    :param drives: the drives' factory setups (default :func:`hil.drive.drive_configs`): tests
        pass a mis-configured one. Three ``"wheel"`` drives (wheel 1..3 in order) and one ``"foot"``.
    :param port: overrides ``config.bus.port`` (0 = ephemeral; read :attr:`port`).
    :param imu_link: overrides ``config.imu.link`` ("" = no symlink; pty transport only).
    :param imu_port: overrides ``config.imu.port`` (tcp transport; 0 = ephemeral, for tests: read
        :attr:`imu_path`).
    :param mocap_command_port: overrides ``config.mocap.command_port`` (0 = ephemeral: read
        ``natnet.server.command_port``).
    :param on_mocap: the sensor model's marker samples (the ``mocap`` Zenoh topic); not called when
        ``config.mocap.zenoh_topic`` is false.
    """

    def __init__(
        self,
        robot: Robot,
        config: HilConfig,
        *,
        lockstep: bool = False,
        drives: Sequence[DriveConfig] | None = None,
        port: int | None = None,
        imu_link: str | None = None,
        imu_port: int | None = None,
        mocap_command_port: int | None = None,
        seed: int | None = None,
        on_mocap: MocapSink | None = None,
        on_truth: TruthSink | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.robot = robot
        self.config = config
        self.lockstep = lockstep
        self.on_mocap = on_mocap if config.mocap.zenoh_topic else None
        self.on_truth = on_truth
        self._clock = clock
        seed = config.seed if seed is None else seed
        configs = list(drives) if drives is not None else list(drive_configs(robot))
        wheels = [c for c in configs if c.kind == "wheel"]
        feet = [c for c in configs if c.kind == "foot"]
        if len(wheels) != 3 or len(feet) != 1:
            raise HilError(f"the plant needs 3 wheel drives and 1 foot drive, got {[c.kind for c in configs]}")
        self.twin = Twin(robot, seed=seed, sensors=config.sensors)
        self.dt = self.twin.dt
        reading = self.twin.reset(position=np.asarray(config.plant.initial_position, dtype=np.float64))
        self._imu_sample = (reading.imu_quat_wxyz, reading.imu_gyro_body)
        self.released = config.plant.stand == "none"
        self.released_at: float | None = clock() if self.released else None
        self.release_reason = RELEASE_NONE if self.released else ""
        self._enabled_since: float | None = None
        self.twin.hold(not self.released, rotate=config.plant.stand == "gimbal")
        bus_cfg = config.bus
        self.server = SocketcandServer(
            bus_cfg.host,
            bus_cfg.port if port is None else port,
            bus_cfg.channel,
            log_path=bus_cfg.log or None,
            bitrate=bus_cfg.bitrate,
        )
        self.drives = [Drive(c) for c in configs]
        self._wheel_drives = [d for d in self.drives if d.config.kind == "wheel"]
        self._foot_drive = next(d for d in self.drives if d.config.kind == "foot")
        self._wheel_sign = np.ones(3)  # -1: a wheel's motor and encoder polarity reversed (miswiring)
        self.bus = DriveBus(
            self.server,
            self.drives,
            tick_hz=bus_cfg.tick_hz,
            clock=clock,
            seed=seed,
            sync_hook=self._on_sync if lockstep else self._on_sync_realtime,
            tick_on_clock=not lockstep,
        )
        self._set_feedback(self.twin.truth())
        imu_cfg = config.imu
        transport = open_transport(imu_cfg.transport, imu_cfg.port if imu_port is None else imu_port)
        self.imu = ImuSimulator(lambda: self._imu_sample, rate_hz=imu_cfg.rate_hz, seed=seed, transport=transport)
        link = imu_cfg.link if imu_link is None else imu_link
        self._symlink = link if imu_cfg.transport == "pty" else ""
        self._mocap_off_until = 0.0
        self._mocap_drop_probability = 1.0
        self._mocap_rng = random.Random(seed)
        #: The mocap system on its wire (None: ``mocap.enabled`` false).
        self.natnet: NatNetStream | None = (
            NatNetStream(config.mocap, seed=seed, command_port=mocap_command_port, clock=clock)
            if config.mocap.enabled
            else None
        )
        self.imu_upside_down = False
        self.mocap_up_axis_flipped = False
        self._wire(config.wiring)
        self._next_truth = 0.0
        self._truth_period = 1.0 / config.plant.truth_rate_hz
        self._mocap_seq = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wall0 = 0.0
        self._steps = 0
        self._done = 0
        self._budget = config.plant.max_catchup
        self._published: list[tuple[tuple[FloatArray, float, float] | None, TruthSample | None]] = []
        self.late_steps = 0
        self.lost_s = 0.0

    # ------------------------------------------------------------------ lifecycle

    @property
    def port(self) -> int:
        """The socketcand server's TCP port (after :meth:`start`)."""
        return self.server.port

    @property
    def imu_path(self) -> str:
        """What the lowlevel opens: the pty slave, or the TCP transport's ``socket://127.0.0.1:PORT``."""
        return self.imu.path

    @property
    def imu_link(self) -> str:
        """What ``canopen.imu.path`` should name: the symlink to the pty slave ("" without one), or
        with the TCP transport, which has no link, its ``socket://`` URL (:attr:`imu_path`)."""
        return self._symlink if self.config.imu.transport == "pty" else self.imu.path

    def start(self) -> Plant:
        """Serve the bus, power the drives, publish the IMU path, start the physics (real time).

        Real time: one thread (:meth:`_run`) serves the socketcand clients, ticks the drives, steps
        the physics and writes the VN-100 packets. Lockstep: the server's I/O thread (the SYNC hook
        steps the physics) and the drive bus's thread (delayed frames)."""
        threads = self.lockstep
        self.server.start(io_thread=threads)
        self.bus.start(thread=threads)
        if self._symlink:
            self._link_imu(Path(self._symlink))
        if self.natnet is not None:
            self.natnet.start()
        self._wall0 = self._clock()
        if self.lockstep:
            self.imu.write_packet(*self._imu_sample, t=0.0)
        else:
            # Everything alive now (MuJoCo, the drives' object dictionaries, python-can, Zenoh, the
            # modules) leaves the cyclic collector's reach: a full collection of it stopped this
            # process for 85-115 ms on 2 loaded cores (docs/decisions.md, HIL), past the drives'
            # 100 ms heartbeat consumer. After the freeze a full collection scans only what the
            # loop allocated since. Freed heap blocks stay in the process (core.heap).
            heap.settle()
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="hil-plant", daemon=True)
            self._thread.start()
        return self

    def _link_imu(self, link: Path) -> None:
        if link.is_symlink() or link.exists():
            if not link.is_symlink():
                raise HilError(f"IMU link {link} exists and is not a symlink: refusing to replace it")
            link.unlink()
        try:
            os.symlink(self.imu.path, link)
        except OSError as exc:
            raise HilError(f"cannot create the IMU link {link} → {self.imu.path}: {exc}") from exc

    def stop(self) -> None:
        """Stop the physics, the IMU, the drives and the server; remove the IMU link."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.bus.stop()
        self.imu.close()
        if self.natnet is not None:
            self.natnet.close()
        self.server.close()
        link = Path(self._symlink) if self._symlink else None
        if link is not None and link.is_symlink() and os.readlink(link) == self.imu.path:
            link.unlink()

    def __enter__(self) -> Plant:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ queries and fault hooks

    def stats(self) -> PlantStats:
        """Times, realtime factor and the bus counters now."""
        with self.bus.lock:
            sim_s, steps, released, reason = self.twin.t, self._steps, self.released, self.release_reason
        wall = max(self._clock() - self._wall0, 1e-9)
        return PlantStats(
            sim_s=sim_s,
            wall_s=wall,
            realtime_factor=sim_s / wall,
            steps=steps,
            late_steps=self.late_steps,
            lost_s=self.lost_s,
            released=released,
            release_reason=reason,
            bus=self.server.stats(),
        )

    def drive_states(self) -> dict[int, State402]:
        """The CiA 402 state of every drive, by node id."""
        with self.bus.lock:
            return {d.node_id: d.state for d in self.drives}

    def truth(self) -> TruthSample:
        """The twin's exact state now."""
        with self.bus.lock:
            return self.twin.truth()

    def mocap_dropout(self, duration: float, probability: float = 1.0) -> None:
        """For ``duration`` s drop each mocap sample (the ``mocap`` sink's and the NatNet frames)
        with ``probability`` (1: none published)."""
        until = self._clock() + duration
        self._mocap_drop_probability = probability
        self._mocap_off_until = until
        if self.natnet is not None:
            self.natnet.faults.dropout_probability = probability
            self.natnet.faults.dropout_until = until

    # ------------------------------------------------------------------ miswiring (hil.faults WIRING_KINDS)

    def _wire(self, wiring: WiringSettings) -> None:
        """Apply ``[hil.wiring]`` (the robot miswired from the start)."""
        if wiring.swapped_wheel_nodes:
            self.swap_wheel_nodes(*wiring.swapped_wheel_nodes)
        for node in wiring.reversed_wheel_nodes:
            self.reverse_wheel(node)
        self.imu_upside_down = wiring.imu_upside_down
        errors = self.config.sensor_errors
        self._imu_tilt_wxyz = quat_from_rpy_wxyz(errors.imu_tilt_rad[0], errors.imu_tilt_rad[1], 0.0)
        self._imu_sample = self._imu_mounted(*self._imu_sample)
        if wiring.wrong_identity_node:
            self.set_product_code(wiring.wrong_identity_node, wiring.wrong_product_code)
        self.set_supply_mv(wiring.supply_mv)
        self.mocap_up_axis_flipped = wiring.mocap_up_axis_flipped
        if self.natnet is not None and wiring.mocap_up_axis_flipped:
            self.natnet.faults.up_axis_flipped = True

    def _wheel_index(self, node: int) -> int:
        for i, drive in enumerate(self._wheel_drives):
            if drive.node_id == node:
                return i
        raise HilError(f"no wheel drive with node id {node}: have {[d.node_id for d in self._wheel_drives]}")

    def swap_wheel_nodes(self, a: int, b: int) -> None:
        """Drives ``a`` and ``b`` exchange motors and encoders (two wheels' cables swapped)."""
        with self.bus.lock:
            i, j = self._wheel_index(a), self._wheel_index(b)
            wheels = self._wheel_drives
            wheels[i], wheels[j] = wheels[j], wheels[i]

    def reverse_wheel(self, node: int, reversed_: bool = True) -> None:
        """Drive ``node`` with its motor and encoder polarity reversed (+torque turns the wheel −)."""
        with self.bus.lock:
            self._wheel_sign[self._wheel_index(node)] = -1.0 if reversed_ else 1.0

    def set_product_code(self, node: int, code: int | None) -> None:
        """Drive ``node`` reports ``code`` in 0x1018:2 (another product); None: its EDS value."""
        with self.bus.lock:
            providers = self.bus.drive(node).store.providers
            if code is None:
                providers.pop((0x1018, 2), None)
            else:
                providers[(0x1018, 2)] = lambda: code

    def set_supply_mv(self, supply_mv: int) -> None:
        """Every drive's DC link voltage 0x6079 (mV)."""
        with self.bus.lock:
            for drive in self.drives:
                drive.store.providers[(0x6079, 0)] = lambda: supply_mv

    def _imu_mounted(self, quat_wxyz: FloatArray, gyro_body: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The VN-100's sample as mounted: upside down = rotated 180° about the torso x axis,
        ``q ⊗ (0, 1, 0, 0)`` and ``ω = (ωx, −ωy, −ωz)``."""
        if self.imu_upside_down:
            w, x, y, z = quat_wxyz
            quat_wxyz, gyro_body = np.array([-x, w, z, -y]), gyro_body * np.array([1.0, -1.0, -1.0])
        errors = self.config.sensor_errors  # [hil.sensor_errors]: mounted tilted by q_m, the gyro biased
        quat_wxyz = quat_mul_wxyz(quat_wxyz, self._imu_tilt_wxyz)
        gyro_body = quat_rotate_wxyz(quat_conj_wxyz(self._imu_tilt_wxyz), gyro_body) + errors.gyro_bias_rad_s
        return quat_wxyz, gyro_body

    # ------------------------------------------------------------------ physics

    def _set_feedback(self, truth: TruthSample) -> None:
        for i, drive in enumerate(self._wheel_drives):
            sign = self._wheel_sign[i]
            drive.set_feedback(sign * float(truth.wheel_angles[i]), sign * float(truth.wheel_speeds[i]))
        offset_m = self.config.sensor_errors.foot_offset_m
        self._foot_drive.set_feedback(truth.foot_deflection + offset_m, truth.foot_velocity)

    def _step(self) -> tuple[tuple[FloatArray, float, float] | None, TruthSample | None]:
        """One physics step; the caller holds the bus lock. Returns (mocap sample, truth) to publish."""
        tau = self._wheel_sign * np.array([d.torque_command() for d in self._wheel_drives])
        foot = self.robot.foot
        cable = max(self._foot_drive.torque_command(), 0.0) * foot.gear_ratio / foot.pulley_radius
        if not self.released and self.config.plant.stand == "until_commanded":
            self._check_release(bool(np.any(np.abs(tau) > TORQUE_EPS) or cable > TORQUE_EPS))
        reading = self.twin.step(tau, cable)
        self._steps += 1
        truth = self.twin.truth()
        self._set_feedback(truth)
        self._imu_sample = self._imu_mounted(reading.imu_quat_wxyz, reading.imu_gyro_body)
        mocap = None
        if reading.mocap_position is not None and reading.mocap_t is not None:
            if self._clock() >= self._mocap_off_until or (
                self._mocap_drop_probability < 1.0 and self._mocap_rng.random() >= self._mocap_drop_probability
            ):
                p = reading.mocap_position
                if self.mocap_up_axis_flipped:  # y-up pose taken as z-up: (x, z, −y)
                    p = np.array([p[0], p[2], -p[1]])
                mocap = (p, reading.t - reading.mocap_t, reading.t)
        if self.natnet is not None:
            self.natnet.sample(truth.t, truth.position, truth.quat_wxyz)
        due_truth = None
        if truth.t >= self._next_truth - 1e-9:
            self._next_truth = truth.t + self._truth_period
            due_truth = truth
        return mocap, due_truth

    def _check_release(self, torque: bool) -> None:
        """The stand policy (module docstring); the caller holds the bus lock."""
        if not all(d.state is State402.OPERATION_ENABLED for d in self.drives):
            self._enabled_since = None
            return
        if self._enabled_since is None:
            self._enabled_since = self.twin.t
        after = self.config.plant.release_after
        if torque:
            self._release(RELEASE_TORQUE)
        elif after > 0.0 and self.twin.t - self._enabled_since >= after - 1e-9:
            self._release(RELEASE_TIME)

    def _release(self, reason: str) -> None:
        self.twin.hold(False)
        self.released = True
        self.released_at = self._clock()
        self.release_reason = reason

    def _publish(self, mocap: tuple[FloatArray, float, float] | None, truth: TruthSample | None) -> None:
        if mocap is not None and self.on_mocap is not None:
            self.on_mocap(*mocap)
        if truth is not None and self.on_truth is not None:
            self.on_truth(truth)

    def _run(self) -> None:
        """The real-time loop: serve the bus; on every wake-up run the physics steps due, tick the
        drives, write the VN-100 packet due; publish.

        Frames are handled the moment they arrive, and a SYNC first brings the physics up to the
        wall clock (:meth:`_on_sync_realtime`): its TPDOs sample the state at the SYNC instant, as
        a drive samples its encoder, and the latched torques act from then on. A step waits at
        most :data:`STEP_SLACK` for a frame to wake the loop (the 500 Hz master's SYNC, with its
        RPDOs and heartbeat in the same TCP segment, wakes it every 2 ms); an idle bus wakes it on
        the clock. Every frame already received is handled before the drives tick, so a late tick
        never ages a heartbeat waiting in the socket (the drives stamp heartbeats on arrival).

        One thread instead of four (physics, drive ticks, socket I/O, VN-100), and about one
        wake-up per SYNC instead of one per step and per frame as well: on 2 loaded cores the
        socket thread starved for the GIL up to 146 ms while the others ran, and each wake-up
        costs ~90 µs of CPU (docs/decisions.md, HIL).
        """
        server, bus, imu = self.server, self.bus, self.imu
        while not self._stop.is_set():
            wake_at = self._wall0 + self.lost_s + (self._done + 1) * self.dt + STEP_SLACK
            self._budget = self.config.plant.max_catchup
            server.poll(max(0.0, wake_at - self._clock()))
            server.poll(0.0)
            now = self._clock()
            with bus.lock:
                self._catch_up(now, final=True)
                bus.tick_due(now)
            server.flush()
            imu.write_due(now)
            published, self._published = self._published, []
            for mocap, truth in published:
                self._publish(mocap, truth)
            if self.natnet is not None:
                self.natnet.flush()

    def _catch_up(self, now: float, *, final: bool) -> None:
        """Run the physics steps due by ``now`` (wall clock); the caller holds the bus lock. Their
        mocap / truth go out after the bus is served.

        At most ``max_catchup`` steps per wake-up of the loop (:attr:`_budget`, shared by the SYNCs
        handled in it): a backlog of SYNCs read at once after a stall must not each run the steps
        that came due while the previous ones ran (measured: 1.3 s in one read). The ``final``
        call of a wake-up drops what exceeds the budget as lost time (realtime factor < 1).
        """
        due = int((now - self._wall0 - self.lost_s) / self.dt)
        n = due - self._done
        if n <= 0:
            return
        if n > self._budget:
            if final:
                self.lost_s += (n - self._budget) * self.dt
            n = self._budget
            if n <= 0:
                return
        self._budget -= n
        self.late_steps += n - 1
        for _ in range(n):
            self._published.append(self._step())
        self._done += n

    def _on_sync_realtime(self, now: float) -> list[can.Message]:
        """Real time: before the drives handle a SYNC, the physics catches up to it and the VN-100
        packets due go out (bus lock held): the master polls the IMU right after the TPDOs, and
        the pty hands bytes to the reader from a kernel worker, so they get a head start."""
        self._catch_up(now, final=False)
        self.imu.write_due(now)
        return []

    def _on_sync(self, now: float) -> list[can.Message]:
        """Lockstep: advance one SYNC period, drives on simulated time (bus thread, under its lock)."""
        out: list[can.Message] = []
        for _ in range(self.config.plant.lockstep_steps_per_sync):
            t_drive = self.twin.t + self.dt
            for drive in self.drives:
                out += drive.tick(self.dt, t_drive)
            mocap, truth = self._step()
            self._publish(mocap, truth)
        if self.natnet is not None:
            self.natnet.flush()
        quat, gyro = self._imu_sample
        self.imu.write_packet(quat, gyro, t=self.twin.t)
        return out
