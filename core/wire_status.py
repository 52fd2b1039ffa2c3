"""Wire messages of health: ``MpcStats``, ``LowlevelStatus`` (faults, audit, drives), the recorder's,
replay's and mocap bridge's status, ``Preflight`` results (:mod:`core.messages` re-exports them).
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from core.wire_base import (
    AUDIT_MAX,
    COUNTER_MAX,
    DRIVES_MAX,
    ENTRIES_MAX,
    FAULTS_MAX,
    NAME_MAX,
    POSITION_LIMIT_M,
    RECORDER_KEYS_MAX,
    SUPERVISOR_STATES,
    TEXT_MAX,
    TRANSITIONS_MAX,
    UINT16_MAX,
    Message,
    Name,
    NodeId,
    NonEmptyStr,
    NonNeg,
    NonNegInt,
    PathText,
    Position3,
    SupervisorState,
    Text,
    Vec3,
    WireKey,
    WireStruct,
    _fail,
    _finite,
    _int_range,
    _nonneg,
    _range,
    _vec,
)

# --------------------------------------------------------------------------- stats and status


class MpcStats(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """One MPC update's statistics (topic ``mpc/stats``).

    ``solve_ms`` total update time ms; ``stages_ms`` per-stage times ms;
    ``status`` plan status ("solved", "shifted", ...); ``qp_status`` OSQP's
    status string; ``iterations`` OSQP iterations summed over SQP iterations;
    ``sqp_iterations``; ``primal_residual`` / ``dual_residual`` of the last QP
    (None when the solver reported none or a non-finite value);
    ``qp_failures`` cumulative failed QPs; ``flagged`` the published plan is a
    shifted previous one; ``state_seq`` the state's ``seq``; ``state_age_ms``
    age of that state when the plan was published, ms; ``setpoint_status`` the
    service's word on the last setpoint ("accepted hold at (x, y)" or "refused: why");
    ``setpoint_seq`` the ``seq`` of the setpoint that word is about (0: none, or unreadable).
    """

    solve_ms: NonNeg
    stages_ms: Annotated[dict[Name, NonNeg], msgspec.Meta(max_length=ENTRIES_MAX)] = {}
    status: Text
    qp_status: Name = ""
    iterations: NonNegInt = 0
    sqp_iterations: NonNegInt = 0
    primal_residual: NonNeg | None = None
    dual_residual: NonNeg | None = None
    qp_failures: NonNegInt = 0
    flagged: bool = False
    state_seq: NonNegInt = 0
    state_age_ms: float = 0.0
    setpoint_status: Text = ""
    setpoint_seq: NonNegInt = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        _nonneg("$.solve_ms", self.solve_ms)
        for name, ms in self.stages_ms.items():
            _nonneg(f"$.stages_ms[{name!r}]", ms)
        _int_range("$.iterations", self.iterations, 0)
        _int_range("$.sqp_iterations", self.sqp_iterations, 0)
        if self.primal_residual is not None:
            _nonneg("$.primal_residual", self.primal_residual)
        if self.dual_residual is not None:
            _nonneg("$.dual_residual", self.dual_residual)
        _int_range("$.qp_failures", self.qp_failures, 0)
        _int_range("$.state_seq", self.state_seq, 0)
        _finite("$.state_age_ms", self.state_age_ms)
        _int_range("$.setpoint_seq", self.setpoint_seq, 0, COUNTER_MAX)


class Fault(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A fault the lowlevel recorded: robot time ``t`` s, a short ``code``, a human ``message``.

    A fault that repeats is one entry: ``count`` occurrences (≥ 1), the first at robot time
    ``first_t`` s and the latest at ``last_t`` s (both default to ``t``, the first occurrence,
    which identifies the entry); ``message`` is the latest occurrence's.
    """

    t: float
    code: NonEmptyStr
    message: Text = ""
    count: Annotated[int, msgspec.Meta(ge=1, le=COUNTER_MAX)] = 1
    first_t: float | None = None
    last_t: float | None = None

    def __post_init__(self) -> None:
        _finite("$.t", self.t)
        if not self.code:
            raise _fail("$.code", "must not be empty")
        _int_range("$.count", self.count, 1, COUNTER_MAX)
        for name in ("first_t", "last_t"):
            if getattr(self, name) is None:
                msgspec.structs.force_setattr(self, name, self.t)
            _finite(f"$.{name}", getattr(self, name))
        if self.last_t < self.first_t:  # type: ignore[operator]  # both set just above
            raise _fail("$.last_t", f"must be >= first_t = {self.first_t!r}, got {self.last_t!r}")


class AuditEntry(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """One operator command the lowlevel handled: robot time ``t`` s, the ``verb``, the ``operator``
    who asked ("" when none was named), whether it was accepted (``ok``) and the ``reason`` (the
    transition's reason when accepted, the refusal's when not)."""

    t: float
    verb: NonEmptyStr
    operator: Name = ""
    ok: bool
    reason: Text = ""

    def __post_init__(self) -> None:
        _finite("$.t", self.t)
        if not self.verb:
            raise _fail("$.verb", "must not be empty")


class SupervisorTransition(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """One change of the lowlevel supervisor's state: ``t`` robot time s; ``from_state`` the state
    left; ``to_state`` the state entered; ``reason`` why."""

    t: float
    from_state: SupervisorState
    to_state: SupervisorState
    reason: Text = ""

    def __post_init__(self) -> None:
        _finite("$.t", self.t)
        for field, value in (("$.from_state", self.from_state), ("$.to_state", self.to_state)):
            if value not in SUPERVISOR_STATES:
                raise _fail(field, f"must be one of {SUPERVISOR_STATES}, got {value!r}")


#: Bound of :attr:`DriveStatus.current_a` (A): beyond any drive archer uses; the master clamps into it.
DRIVE_CURRENT_A_MAX = 1000.0
#: Bound of :attr:`DriveStatus.dc_bus_v` (V).
DRIVE_DC_BUS_V_MAX = 1000.0
#: Range of :attr:`DriveStatus.temperature_c` (°C).
DRIVE_TEMPERATURE_C_RANGE = (-273.0, 1000.0)


class DriveStatus(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """One CiA 402 drive as the master sees it.

    ``node`` CANopen node id 1..127; ``state`` CiA 402 state name; ``statusword``
    0x6041 value; ``last_emcy`` last EMCY error code (0 = none); ``last_emcy_t``
    robot time s of that EMCY. Telemetry (0 until the drive's first TPDO4 / TPDO3):
    ``current_a`` actual current A (0x6078 ‰ × rated current 0x6075, within ±:data:`DRIVE_CURRENT_A_MAX`);
    ``dc_bus_v`` DC link voltage V (0x6079 mV / 1000, within [0, :data:`DRIVE_DC_BUS_V_MAX`]);
    ``temperature_c`` drive temperature °C (ELMO 0x22A2, 0.1 °C, within :data:`DRIVE_TEMPERATURE_C_RANGE`);
    ``following_error`` 0x60F4 following error actual (counts, i32, of the drive's TPDO3).
    """

    node: NodeId
    state: Name
    statusword: Annotated[int, msgspec.Meta(ge=0, le=UINT16_MAX)]
    last_emcy: Annotated[int, msgspec.Meta(ge=0, le=UINT16_MAX)] = 0
    last_emcy_t: float = 0.0
    current_a: Annotated[float, msgspec.Meta(ge=-DRIVE_CURRENT_A_MAX, le=DRIVE_CURRENT_A_MAX)] = 0.0
    dc_bus_v: Annotated[float, msgspec.Meta(ge=0.0, le=DRIVE_DC_BUS_V_MAX)] = 0.0
    temperature_c: Annotated[float, msgspec.Meta(ge=DRIVE_TEMPERATURE_C_RANGE[0], le=DRIVE_TEMPERATURE_C_RANGE[1])] = (
        0.0
    )
    following_error: Annotated[int, msgspec.Meta(ge=-(2**31), le=2**31 - 1)] = 0

    def __post_init__(self) -> None:
        _int_range("$.node", self.node, 1, 127)
        _int_range("$.statusword", self.statusword, 0, UINT16_MAX)
        _int_range("$.last_emcy", self.last_emcy, 0, UINT16_MAX)
        _finite("$.last_emcy_t", self.last_emcy_t)
        _finite("$.current_a", self.current_a)
        _range("$.current_a", self.current_a, -DRIVE_CURRENT_A_MAX, DRIVE_CURRENT_A_MAX)
        _finite("$.dc_bus_v", self.dc_bus_v)
        _range("$.dc_bus_v", self.dc_bus_v, 0.0, DRIVE_DC_BUS_V_MAX)
        _finite("$.temperature_c", self.temperature_c)
        _range("$.temperature_c", self.temperature_c, *DRIVE_TEMPERATURE_C_RANGE)
        _int_range("$.following_error", self.following_error, -(2**31), 2**31 - 1)


class LowlevelStatus(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The lowlevel's health (topic ``lowlevel/status``).

    ``state`` supervisor state (IDLE, ARMED, RUNNING, SAFE, FAULT) and the
    ``reason`` of the last transition; ``backend`` ("twin", "canopen", ...);
    loop period percentiles ms; ``overruns`` count; ``plan_age_ms`` age of the
    plan in use (None when no plan was received); ``wheel_torques`` last
    commanded [3] N·m; ``foot_force`` last commanded cable force N (≥ 0);
    ``faults`` recent faults; ``decode_errors`` count of rejected payloads;
    ``drives`` per-drive status (canopen backend); ``recording``; ``publish_dropped``
    payloads the lowlevel's publishing hand-off dropped (a full queue: a put waiting in Zenoh);
    ``audit`` the newest operator commands (:class:`AuditEntry`, oldest first, at most :data:`AUDIT_MAX`);
    ``mocap_samples`` the ``mocap`` samples the backend accepted since it opened (canopen; 0 otherwise);
    ``transitions`` the supervisor's newest transitions, oldest first, at most :data:`TRANSITIONS_MAX`:
    all of them, also two within one status period, of which ``state`` shows only the last.
    """

    state: SupervisorState
    reason: Text = ""
    backend: Name
    loop_period_ms_p50: NonNeg
    loop_period_ms_p99: NonNeg
    loop_period_ms_max: NonNeg
    overruns: NonNegInt = 0
    plan_age_ms: NonNeg | None = None
    wheel_torques: Vec3
    foot_force: NonNeg
    faults: Annotated[tuple[Fault, ...], msgspec.Meta(max_length=FAULTS_MAX)] = ()
    decode_errors: NonNegInt = 0
    drives: Annotated[tuple[DriveStatus, ...], msgspec.Meta(max_length=DRIVES_MAX)] = ()
    recording: bool = False
    publish_dropped: NonNegInt = 0
    audit: Annotated[tuple[AuditEntry, ...], msgspec.Meta(max_length=AUDIT_MAX)] = ()
    mocap_samples: NonNegInt = 0
    transitions: Annotated[tuple[SupervisorTransition, ...], msgspec.Meta(max_length=TRANSITIONS_MAX)] = ()

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.state not in SUPERVISOR_STATES:
            raise _fail("$.state", f"must be one of {SUPERVISOR_STATES}, got {self.state!r}")
        _nonneg("$.loop_period_ms_p50", self.loop_period_ms_p50)
        _nonneg("$.loop_period_ms_p99", self.loop_period_ms_p99)
        _nonneg("$.loop_period_ms_max", self.loop_period_ms_max)
        _int_range("$.overruns", self.overruns, 0)
        if self.plan_age_ms is not None:
            _nonneg("$.plan_age_ms", self.plan_age_ms)
        _vec("$.wheel_torques", self.wheel_torques, 3)
        _nonneg("$.foot_force", self.foot_force)
        _int_range("$.decode_errors", self.decode_errors, 0)
        _int_range("$.mocap_samples", self.mocap_samples, 0)
        for field, length, limit in (
            ("$.reason", len(self.reason), TEXT_MAX),
            ("$.backend", len(self.backend), NAME_MAX),
            ("$.faults", len(self.faults), FAULTS_MAX),
            ("$.drives", len(self.drives), DRIVES_MAX),
            ("$.audit", len(self.audit), AUDIT_MAX),
        ):
            if length > limit:
                raise _fail(field, f"must have length <= {limit}, got {length}")


class RecorderStatus(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The recorder's health (key ``archer/<robot>/recorder/status``, ~1 Hz and on change).

    ``recording`` a file is open and being written; ``path`` that file (or the
    last one); ``error`` why not recording ("" when recording); ``received``
    samples received; ``written`` messages written (wire and derived);
    ``decode_errors`` received payloads that failed to decode (still written);
    ``unrecorded`` samples received while not recording; ``dropped`` samples
    lost because the writer queue was full; ``failed`` samples the recorder's writer
    raised on (counted, logged, skipped); ``counts`` / ``errors`` per wire key
    received and failed-to-decode; ``started_utc`` ISO time the recorder started.
    ``t`` is the robot time of the last message seen (0 before any).
    """

    recording: bool
    path: PathText = ""
    error: Text = ""
    received: NonNegInt = 0
    written: NonNegInt = 0
    decode_errors: NonNegInt = 0
    unrecorded: NonNegInt = 0
    dropped: NonNegInt = 0
    failed: NonNegInt = 0
    counts: Annotated[dict[WireKey, NonNegInt], msgspec.Meta(max_length=RECORDER_KEYS_MAX)] = {}
    errors: Annotated[dict[WireKey, NonNegInt], msgspec.Meta(max_length=RECORDER_KEYS_MAX)] = {}
    started_utc: Name = ""


class ReplayStatus(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A replay's position (key ``archer/<replay id>/replay/status``, ~10 Hz and on change).

    ``source`` the MCAP file; ``robot_id`` the id it was recorded under;
    ``position`` s into the session, of ``duration`` s; ``playing``; ``speed``
    the playback rate (1 = real time); ``t`` the robot time at ``position``.
    """

    source: PathText
    robot_id: Name
    position: NonNeg
    duration: NonNeg
    playing: bool
    speed: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 1.0


#: States of the mocap bridge (:class:`MocapStatus`).
MOCAP_BRIDGE_STATES = ("connecting", "streaming", "occluded", "stalled", "jump_hold", "error")
#: Results of the bridge's orientation check against the IMU.
MOCAP_IMU_CHECKS = ("agrees", "disagrees", "no_state")

MocapBridgeState = Literal["connecting", "streaming", "occluded", "stalled", "jump_hold", "error"]
MocapImuCheck = Literal["agrees", "disagrees", "no_state"]


class MocapStatus(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The mocap bridge's health (topic ``mocap/status``, a few Hz; :mod:`lowlevel.mocap_bridge`).

    ``state``: "connecting" (no frame yet), "streaming", "occluded" (frames arrive, the body is
    not in them), "stalled" (no frame for the configured bound), "jump_hold" (samples dropped
    after a position jump), "error" (the library failed; ``error`` says how). ``system`` the
    ``motioncapture`` type, ``rigid_body`` the body's name. ``frames`` frames the library
    delivered; ``published`` samples put on ``mocap``; ``dropped`` / ``flagged`` counts by reason
    (see the bridge's table). ``rate_hz`` measured frame rate; ``latency_ms_p50`` / ``_p99`` of the
    published samples' latency (ms). ``imu_check`` the last orientation check ("no_state": no fresh
    lowlevel ``state`` to compare with, the check was skipped); ``tilt_error_deg`` the angle between
    the gravity directions in the body of mocap and IMU (None unchecked). ``position`` the torso
    origin [x, y, z] archer world m and ``tilt_deg`` the torso's tilt from vertical, of the last
    visible sample (None before one).
    """

    state: MocapBridgeState
    system: Name
    rigid_body: Name
    frames: NonNegInt = 0
    published: NonNegInt = 0
    dropped: Annotated[dict[Name, NonNegInt], msgspec.Meta(max_length=ENTRIES_MAX)] = {}
    flagged: Annotated[dict[Name, NonNegInt], msgspec.Meta(max_length=ENTRIES_MAX)] = {}
    rate_hz: NonNeg = 0.0
    latency_ms_p50: NonNeg = 0.0
    latency_ms_p99: NonNeg = 0.0
    imu_check: MocapImuCheck = "no_state"
    tilt_error_deg: NonNeg | None = None
    position: Position3 | None = None
    tilt_deg: NonNeg | None = None
    error: Text = ""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.state not in MOCAP_BRIDGE_STATES:
            raise _fail("$.state", f"must be one of {MOCAP_BRIDGE_STATES}, got {self.state!r}")
        if self.imu_check not in MOCAP_IMU_CHECKS:
            raise _fail("$.imu_check", f"must be one of {MOCAP_IMU_CHECKS}, got {self.imu_check!r}")
        _nonneg("$.rate_hz", self.rate_hz)
        _nonneg("$.latency_ms_p50", self.latency_ms_p50)
        _nonneg("$.latency_ms_p99", self.latency_ms_p99)
        if self.tilt_error_deg is not None:
            _nonneg("$.tilt_error_deg", self.tilt_error_deg)
        if self.position is not None:
            _vec("$.position", self.position, 3, POSITION_LIMIT_M)
        if self.tilt_deg is not None:
            _nonneg("$.tilt_deg", self.tilt_deg)


# --------------------------------------------------------------------------- preflight

#: Most checks in one :class:`Preflight` result.
PREFLIGHT_CHECKS_MAX = 64


class PreflightCheck(WireStruct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """One check of ``archer preflight``: ``name`` (``bus``, ``imu``, ``wheels`` ...), ``passed``,
    the measured ``value`` and the ``expected`` range (text with units), and ``hint``: what to do
    when it failed. ``skipped``: not run (no mocap configured: passed; a prerequisite failed: not passed)."""

    name: NonEmptyStr
    passed: bool
    value: Text = ""
    expected: Text = ""
    hint: Text = ""
    skipped: bool = False


class Preflight(Message, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The result of ``archer preflight`` (topic ``preflight``): ``passed`` iff every check passed;
    ``checks`` in the order run; ``profile`` the stack profile it ran for; ``duration`` s it took."""

    passed: bool
    checks: Annotated[tuple[PreflightCheck, ...], msgspec.Meta(max_length=PREFLIGHT_CHECKS_MAX)] = ()
    profile: Name = ""
    duration: NonNeg = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _nonneg("$.duration", self.duration)
        if self.passed and not all(c.passed for c in self.checks):
            raise _fail("$.passed", "passed is true but a check failed")
