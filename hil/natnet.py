"""OptiTrack NatNet 3.1 on UDP: the HIL's mocap on the wire the ``motioncapture`` client reads.

**Packets** (little-endian; every packet is ``uint16 message id, uint16 payload bytes, payload``):

- :func:`encode_server_info` — NAT_SERVERINFO (1), the reply to NAT_CONNECT (0): application
  name (256 bytes, NUL padded), application version and NatNet version (4 bytes each:
  major.minor.build.revision), the high-resolution clock ``uint64`` ticks/s, then the connection
  info: data port ``uint16``, multicast ``uint8``, multicast group (4 bytes).
- :func:`encode_model_def` — NAT_MODELDEF (5), the reply to NAT_REQUEST_MODELDEF (4):
  ``int32`` dataset count, per rigid body ``int32`` type 1, name (NUL terminated), ``int32`` id,
  ``int32`` parent id (−1), ``float32`` x, y, z offset from the parent, ``int32`` marker count (0).
- :func:`encode_frame_of_data` — NAT_FRAMEOFDATA (7): ``int32`` frame number; ``int32`` counts of
  marker sets (0) and unlabeled markers (0); ``int32`` rigid-body count and per body ``int32`` id,
  ``float32`` x, y, z (m), qx, qy, qz, qw, mean marker error (m), ``int16`` params (bit 0: tracked
  in this frame); ``int32`` counts of skeletons, labeled markers, force plates, devices (all 0);
  ``uint32`` timecode and sub-frame (0); ``float64`` timestamp (s); ``uint64`` camera mid-exposure,
  camera data received and transmit times (clock ticks); ``int16`` frame params (bit 1: tracked
  models changed); ``int32`` end-of-data tag 0.

NatNet 4.1 (Motive 3.1) adds a byte count after each list's count; 3.1 is served because it is
what the layout above describes exactly and every NatNet client (``motioncapture`` checks the
version from NAT_SERVERINFO) reads it.

**Server** (:class:`NatNetServer`): a command socket on ``host``:``command_port`` answered by its
own thread; frames go out through a non-blocking socket (:meth:`NatNetServer.send_frame` never
waits: a full socket buffer drops the frame and counts it) to ``data_port`` of every address that
sent NAT_CONNECT (unicast, Motive's "Unicast" mode) or to the multicast group on ``host``'s
interface (multicast; ``motioncapture`` then needs ``interface_ip`` = ``host``).

**Stream** (:class:`NatNetStream`) turns the twin's torso pose into frames on simulated time:
a sample every ``1/rate_hz`` s (the first physics step at or after it), the marker-set pivot
``p + R(q) r_marker`` plus Gaussian noise, expressed in the mocap world (:func:`to_mocap_world`),
sent ``latency_s`` later; :class:`MocapFaults` alter it (the HIL fault table, :mod:`hil.faults`).
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from core.so3 import quat_mul_wxyz, quat_rotate_wxyz
from hil.config import MocapSettings
from hil.errors import HilError

FloatArray = npt.NDArray[np.float64]

_LOG = logging.getLogger("archer.hil.natnet")

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_FRAMEOFDATA = 7
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100
#: The NatNet version served (major, minor, build, revision).
NATNET_VERSION = (3, 1, 0, 0)
#: Ticks per second of the server's high-resolution clock (Motive's: 10 MHz).
CLOCK_HZ = 10_000_000
DEFAULT_COMMAND_PORT = 1510
DEFAULT_DATA_PORT = 1511
DEFAULT_MULTICAST_GROUP = "239.255.42.99"
#: NatNet's bound on a name (application, rigid body), terminating NUL included.
MAX_NAME = 256
#: Rigid-body params bit: tracked in this frame (clear: occluded, the pose not valid).
RB_TRACKED = 0x01
#: Frame params bit: the list of tracked models changed.
FRAME_MODELS_CHANGED = 0x02
_HEADER = struct.Struct("<HH")
_RIGID_BODY = struct.Struct("<i8fh")


class NatNetError(HilError, ValueError):
    """A NatNet value that cannot be encoded (name too long, port or count out of range)."""


@dataclass(frozen=True)
class RigidBodyDef:
    """A rigid body of the model definition: ``name`` (what a client looks it up by), ``id``,
    ``parent_id`` (−1: none), ``offset_m`` from the parent (the client adds it to the position)."""

    name: str
    id: int
    parent_id: int = -1
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class RigidBodySample:
    """One rigid body in a frame: ``position_m`` and ``quat_wxyz`` in the mocap world, ``tracked``
    (False: occluded, the client drops it), ``mean_error_m`` the mean marker residual."""

    id: int
    position_m: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]
    tracked: bool = True
    mean_error_m: float = 0.0


def _packet(message_id: int, payload: bytes) -> bytes:
    if len(payload) > 0xFFFF:
        raise NatNetError(f"NatNet payload of {len(payload)} bytes exceeds the uint16 size field (65535)")
    return _HEADER.pack(message_id, len(payload)) + payload


def _name(name: str) -> bytes:
    raw = name.encode("utf-8")
    if b"\0" in raw or len(raw) >= MAX_NAME:
        raise NatNetError(f"NatNet name {name!r} must be < {MAX_NAME} bytes of UTF-8 without NUL")
    return raw + b"\0"


def _version(version: Sequence[int], what: str) -> bytes:
    if len(version) != 4 or not all(0 <= v <= 255 for v in version):
        raise NatNetError(f"{what} must be 4 bytes (major, minor, build, revision), got {tuple(version)}")
    return bytes(version)


def encode_server_info(
    *,
    data_port: int,
    multicast: bool = False,
    multicast_group: str = DEFAULT_MULTICAST_GROUP,
    app_name: str = "archer hil",
    app_version: Sequence[int] = (0, 0, 0, 0),
    natnet_version: Sequence[int] = NATNET_VERSION,
    clock_hz: int = CLOCK_HZ,
) -> bytes:
    """NAT_SERVERINFO (module docstring): 4 + 279 bytes."""
    if not 0 < data_port <= 0xFFFF:
        raise NatNetError(f"data_port {data_port} must be 1..65535")
    if not 0 < clock_hz < 2**64:
        raise NatNetError(f"clock_hz {clock_hz} must be a positive uint64")
    try:
        group = socket.inet_aton(multicast_group)
    except OSError as exc:
        raise NatNetError(f"multicast_group {multicast_group!r} is not an IPv4 address") from exc
    name = _name(app_name).ljust(MAX_NAME, b"\0")
    payload = (
        name
        + _version(app_version, "app_version")
        + _version(natnet_version, "natnet_version")
        + struct.pack("<QHB", clock_hz, data_port, 1 if multicast else 0)
        + group
    )
    return _packet(NAT_SERVERINFO, payload)


def encode_model_def(bodies: Sequence[RigidBodyDef]) -> bytes:
    """NAT_MODELDEF with one rigid-body dataset per ``bodies`` (module docstring)."""
    parts = [struct.pack("<i", len(bodies))]
    for body in bodies:
        parts.append(struct.pack("<i", 1) + _name(body.name))
        parts.append(struct.pack("<ii3fi", body.id, body.parent_id, *body.offset_m, 0))
    return _packet(NAT_MODELDEF, b"".join(parts))


def encode_frame_of_data(
    frame_number: int,
    bodies: Sequence[RigidBodySample],
    timestamp_s: float,
    *,
    latency_s: float = 0.0,
    clock_hz: int = CLOCK_HZ,
    models_changed: bool = False,
) -> bytes:
    """NAT_FRAMEOFDATA (module docstring) of ``bodies`` exposed at ``timestamp_s`` (s on the
    server's clock) and transmitted ``latency_s`` later: mid-exposure =
    ``round(timestamp_s · clock_hz)`` ticks, data received = transmit = mid-exposure +
    ``round(latency_s · clock_hz)`` (the whole latency is the camera's; Motive's own is 0)."""
    if timestamp_s < 0.0 or latency_s < 0.0:
        raise NatNetError(f"timestamp_s {timestamp_s} and latency_s {latency_s} must be >= 0")
    parts = [struct.pack("<iiii", frame_number, 0, 0, len(bodies))]
    for body in bodies:
        x, y, z = body.position_m
        w, qx, qy, qz = body.quat_wxyz
        params = RB_TRACKED if body.tracked else 0
        parts.append(_RIGID_BODY.pack(body.id, x, y, z, qx, qy, qz, w, body.mean_error_m, params))
    exposure = round(timestamp_s * clock_hz)
    received = exposure + round(latency_s * clock_hz)
    parts.append(struct.pack("<iiiiIId", 0, 0, 0, 0, 0, 0, timestamp_s))
    parts.append(struct.pack("<QQQhi", exposure, received, received, FRAME_MODELS_CHANGED if models_changed else 0, 0))
    return _packet(NAT_FRAMEOFDATA, b"".join(parts))


class NatNetServer:
    """The NatNet server on UDP (module docstring). :meth:`start`, :meth:`send_frame` (any thread,
    never blocks), :meth:`close`. Counters: ``requests``, ``unrecognized``, ``frames_sent``,
    ``send_errors``; :attr:`clients` the addresses frames go to (unicast)."""

    def __init__(
        self,
        bodies: Sequence[RigidBodyDef],
        *,
        host: str = "127.0.0.1",
        command_port: int = DEFAULT_COMMAND_PORT,
        data_port: int = DEFAULT_DATA_PORT,
        multicast_group: str | None = None,
        clock_hz: int = CLOCK_HZ,
    ) -> None:
        self.host = host
        self.data_port = data_port
        self.multicast_group = multicast_group
        self._server_info = encode_server_info(
            data_port=data_port,
            multicast=multicast_group is not None,
            multicast_group=multicast_group or DEFAULT_MULTICAST_GROUP,
            clock_hz=clock_hz,
        )
        self._model_def = encode_model_def(bodies)
        self._requested_port = command_port
        self._command: socket.socket | None = None
        self._data: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._clients: tuple[str, ...] = ()
        self.requests = 0
        self.unrecognized = 0
        self.frames_sent = 0
        self.send_errors = 0

    @property
    def command_port(self) -> int:
        """The bound command port (after :meth:`start`; the requested one before)."""
        return self._command.getsockname()[1] if self._command is not None else self._requested_port

    @property
    def clients(self) -> tuple[str, ...]:
        """IPv4 addresses that sent NAT_CONNECT (unicast destinations, at ``data_port``)."""
        return self._clients

    def start(self) -> NatNetServer:
        """Bind the command socket and serve it. Raises :class:`HilError` if the port is taken."""
        command = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            command.bind((self.host, self._requested_port))
        except OSError as exc:
            command.close()
            raise HilError(f"NatNet command port {self.host}:{self._requested_port} cannot be bound: {exc}") from exc
        command.settimeout(0.1)
        data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        data.setblocking(False)
        if self.multicast_group is not None:
            data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.host))
            data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        self._command, self._data = command, data
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="hil-natnet", daemon=True)
        self._thread.start()
        return self

    def _serve(self) -> None:
        command = self._command
        assert command is not None
        while not self._stop.is_set():
            try:
                request, sender = command.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            reply = self.reply(request, sender[0])
            if reply is not None:
                try:
                    command.sendto(reply, sender)
                except OSError as exc:
                    _LOG.warning("NatNet reply to %s failed: %s", sender, exc)

    def reply(self, request: bytes, sender_ip: str) -> bytes | None:
        """The reply to one command datagram (NAT_CONNECT registers ``sender_ip`` for frames)."""
        self.requests += 1
        if len(request) < _HEADER.size:
            self.unrecognized += 1
            return None
        message_id, _ = _HEADER.unpack_from(request)
        if message_id == NAT_CONNECT:
            if sender_ip not in self._clients:
                self._clients = (*self._clients, sender_ip)
            return self._server_info
        if message_id == NAT_REQUEST_MODELDEF:
            return self._model_def
        if message_id == NAT_KEEPALIVE:
            return None
        self.unrecognized += 1
        return _packet(NAT_UNRECOGNIZED_REQUEST, b"")

    def send_frame(self, packet: bytes) -> int:
        """Send ``packet`` to every destination without waiting; the number it went to."""
        data = self._data
        if data is None:
            return 0
        targets = (self.multicast_group,) if self.multicast_group is not None else self._clients
        sent = 0
        for ip in targets:
            try:
                data.sendto(packet, (ip, self.data_port))
            except OSError:
                self.send_errors += 1
            else:
                sent += 1
        if sent:
            self.frames_sent += 1
        return sent

    def close(self) -> None:
        """Stop serving and close both sockets."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        for sock in (self._command, self._data):
            if sock is not None:
                sock.close()
        self._command = self._data = None


# --------------------------------------------------------------------------- the stream

#: archer's Z-up world → a Y-up mocap world: the rotation R_x(−90°), ``(x, y, z) ↦ (x, z, −y)``.
_Y_UP_WXYZ = np.array((math.sqrt(0.5), -math.sqrt(0.5), 0.0, 0.0))


def to_mocap_world(
    position_m: FloatArray, quat_wxyz: FloatArray, up_axis: str
) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """A pose in archer's world (Z up) expressed in a mocap world with ``up_axis`` up: "z" the same
    axes; "y" (OptiTrack's default) ``p_m = M p``, ``q_m = q_M ⊗ q`` with ``M = R_x(−90°)``,
    i.e. ``(x, y, z) ↦ (x, z, −y)`` (right-handed, the floor the x–z plane)."""
    if up_axis == "z":
        p, q = np.asarray(position_m, dtype=np.float64), np.asarray(quat_wxyz, dtype=np.float64)
    elif up_axis == "y":
        p = quat_rotate_wxyz(_Y_UP_WXYZ, position_m)
        q = quat_mul_wxyz(_Y_UP_WXYZ, np.asarray(quat_wxyz, dtype=np.float64))
    else:
        raise NatNetError(f"up_axis {up_axis!r} must be 'y' or 'z'")
    q = q / np.linalg.norm(q)
    return (float(p[0]), float(p[1]), float(p[2])), (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


@dataclass
class MocapFaults:
    """What the fault table changes (:mod:`hil.faults`; each set and undone by the injector):
    frames not sent with ``dropout_probability`` until ``dropout_until`` (wall clock s);
    ``occluded`` the body reported not tracked; ``extra_latency_s`` added to the send time (a
    network delay: not stamped in the frame); ``stopped`` no frame at all; ``jump_m`` added to
    the position (archer's world, before the up-axis change); ``up_axis_flipped`` the pose
    published with the other up axis than configured."""

    dropout_probability: float = 0.0
    dropout_until: float = 0.0
    occluded: bool = False
    extra_latency_s: float = 0.0
    stopped: bool = False
    jump_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    up_axis_flipped: bool = False


class NatNetStream:
    """The twin's torso pose → NatNet frames (module docstring). :meth:`sample` on every physics
    step (the plant's lock held: it only encodes and queues), :meth:`flush` from the plant's loop
    outside it (non-blocking sends). Counters: ``samples``, ``dropped`` (dropout), ``stopped``."""

    def __init__(
        self,
        settings: MocapSettings,
        *,
        seed: int = 0,
        command_port: int | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.settings = settings
        body = RigidBodyDef(settings.rigid_body_name, settings.rigid_body_id)
        self._server = NatNetServer(
            (body,),
            host=settings.host,
            command_port=settings.command_port if command_port is None else command_port,
            data_port=settings.data_port,
            multicast_group=settings.multicast_group if settings.transport == "multicast" else None,
        )
        #: The started server (None before :meth:`start`, or when its port was taken).
        self.server: NatNetServer | None = None
        self.server_error = ""
        self.faults = MocapFaults()
        self._clock = clock
        self._rng = np.random.default_rng(seed)
        self._marker = np.asarray(settings.marker_offset_m, dtype=np.float64)
        self._period = 1.0 / settings.rate_hz
        self._next_t = -math.inf
        self._queue: deque[tuple[float, bytes]] = deque()
        self._outbox: deque[bytes] = deque()
        self.samples = 0
        self.dropped = 0
        self.stopped = 0

    def sample(self, t_s: float, position_m: FloatArray, quat_wxyz: FloatArray) -> None:
        """At simulated time ``t_s`` with the torso at ``position_m`` (world m, origin) and
        ``quat_wxyz`` (body → world): take the sample due, move the frames due to the outbox."""
        cfg, faults = self.settings, self.faults
        if t_s >= self._next_t - 1e-9:
            base = t_s if self._next_t == -math.inf else self._next_t
            self._next_t = base + self._period
            self.samples += 1
            pivot = np.asarray(position_m, dtype=np.float64) + quat_rotate_wxyz(quat_wxyz, self._marker)
            if cfg.position_noise_m > 0.0:
                pivot = pivot + self._rng.normal(0.0, cfg.position_noise_m, 3)
            pivot = pivot + np.asarray(faults.jump_m, dtype=np.float64)
            up = cfg.up_axis if not faults.up_axis_flipped else ("z" if cfg.up_axis == "y" else "y")
            p, q = to_mocap_world(pivot, quat_wxyz, up)
            body = RigidBodySample(cfg.rigid_body_id, p, q, tracked=not faults.occluded)
            packet = encode_frame_of_data(self.samples, (body,), t_s, latency_s=cfg.latency_s)
            self._queue.append((t_s + cfg.latency_s + faults.extra_latency_s, packet))
        while self._queue and self._queue[0][0] <= t_s + 1e-9:
            self._outbox.append(self._queue.popleft()[1])

    def flush(self) -> int:
        """Send the frames due (never waits); the number handed to the server."""
        sent = 0
        faults = self.faults
        while self._outbox:
            packet = self._outbox.popleft()
            if faults.stopped:
                self.stopped += 1
                continue
            if faults.dropout_probability > 0.0 and self._clock() < faults.dropout_until:
                if faults.dropout_probability >= 1.0 or self._rng.random() < faults.dropout_probability:
                    self.dropped += 1
                    continue
            if self.server is not None:
                self.server.send_frame(packet)
            sent += 1
        return sent

    def start(self) -> NatNetStream:
        """Start the server. A command port already in use (another ``archer hil``, a test) is
        logged and kept in :attr:`server_error`; the stream runs without a server (frames counted,
        not sent): the plant keeps going."""
        try:
            self.server = self._server.start()
        except HilError as exc:
            self.server_error = str(exc)
            _LOG.warning("mocap NatNet server not started (%s): the plant runs without it", exc)
        return self

    def close(self) -> None:
        """Stop the server."""
        if self.server is not None:
            self.server.close()
            self.server = None
