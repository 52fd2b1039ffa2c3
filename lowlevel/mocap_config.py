"""Configuration of the mocap bridge (``configs/mocap.toml``), frozen and validated.

Load with :func:`load_mocap_config` (``core.config.load`` with ``KEY=VALUE`` overrides such as
``mocap.frame.up_axis=y``). Units SI (m, s, Hz), angles in degrees where the key says ``_deg``.
The frame alignment's math is in :mod:`lowlevel.mocap_frames`; the checks' reactions in
:mod:`lowlevel.mocap_bridge`.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Literal

import msgspec

from core import config as core_config

Positive = Annotated[float, msgspec.Meta(gt=0.0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0)]
#: An offset or a position in m, within ±100 m (a lab, not a city).
Offset = Annotated[float, msgspec.Meta(ge=-100.0, le=100.0)]
Vec3 = tuple[Offset, Offset, Offset]

#: ``motioncapture.connect`` types the bridge accepts (whether this machine's build includes one is
#: only known when connecting: the library raises "Unknown motion capture type!").
MOCAP_SYSTEMS = (
    "mock",
    "optitrack",
    "optitrack_closed_source",
    "vicon",
    "qualisys",
    "vrpn",
    "nokov",
    "motionanalysis",
    "fzmotion",
)
MocapSystem = Literal[
    "mock",
    "optitrack",
    "optitrack_closed_source",
    "vicon",
    "qualisys",
    "vrpn",
    "nokov",
    "motionanalysis",
    "fzmotion",
]


class _Frozen(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Base: immutable, unknown keys rejected."""


class FrameConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """From the mocap system's world to archer's (z up) and from the rigid body to the torso.

    ``up_axis`` the mocap world's vertical axis: "z" (Vicon, Qualisys, VRPN, OptiTrack set to Z-up)
    or "y" (OptiTrack Motive's default Y-up); ``yaw_offset_deg`` the rotation about archer's z
    from the (up-aligned) mocap axes to archer's axes; ``origin_offset_m`` archer-world
    coordinates of the mocap origin. ``body_axes``: "torso" when the rigid body's axes are the
    torso's (x forward, z along the leg, up), "mocap_world" when they were left as the mocap
    world's axes with the robot standing upright facing archer's +x (Motive's default for a new
    rigid body). ``pivot_offset_torso_m`` the rigid body's pivot point in the torso frame (the
    data sheet's markers, 0.1016 m above the torso origin).
    """

    up_axis: Literal["z", "y"] = "z"
    yaw_offset_deg: Annotated[float, msgspec.Meta(ge=-180.0, le=180.0)] = 0.0
    origin_offset_m: Vec3 = (0.0, 0.0, 0.0)
    body_axes: Literal["torso", "mocap_world"] = "torso"
    pivot_offset_torso_m: Vec3 = (0.0, 0.0, 0.1016)


class RateConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """``expected_hz`` the system's frame rate (the jump bound is per period at this rate);
    ``stall_timeout_s`` without any frame → status "stalled"; ``system_latency_s`` added to every
    sample's measured latency (the system's own pipeline: the ``motioncapture`` Python binding
    does not expose the library's latency estimate, so the bridge measures only its own part)."""

    expected_hz: Annotated[float, msgspec.Meta(ge=1.0, le=2000.0)] = 120.0
    stall_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.1
    system_latency_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.0


class ChecksConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """Bounds of the sample checks (reactions: :mod:`lowlevel.mocap_bridge`).

    ``jump_max_m`` largest torso displacement between two samples one period apart (scaled by the
    periods elapsed since the last accepted sample); ``backlog_frames`` the periods a frame arriving
    less than half a period after the previous one is allowed (the library returns the newest frame
    of a backlog, skipping the rest); ``jump_reacquire_s`` s a jumped track must stay
    self-consistent before it is accepted as the body's new position; ``tilt_max_deg`` largest
    angle between the gravity directions in the body by mocap and by the IMU (the lowlevel's
    ``state``); ``imu_max_age_s`` older ``state`` samples are not compared (the check is skipped).
    """

    jump_max_m: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.05
    backlog_frames: Annotated[int, msgspec.Meta(ge=1, le=120)] = 8
    jump_reacquire_s: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 0.5
    tilt_max_deg: Annotated[float, msgspec.Meta(gt=0.0, le=180.0)] = 20.0
    imu_max_age_s: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.1


class MockConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """The ``mock`` system's one rigid body (named ``rigid_body``), fixed: ``position_m`` its pivot
    in the mocap world, ``quat_wxyz`` its orientation there, ``frequency_hz`` the frame rate."""

    position_m: Vec3 = (0.0, 0.0, 0.6016)
    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    frequency_hz: Annotated[int, msgspec.Meta(ge=1, le=1000)] = 120


class MocapBridgeConfig(_Frozen, frozen=True, forbid_unknown_fields=True):
    """``system`` a ``motioncapture`` type; ``hostname`` the system's server; ``options`` more
    string options passed to ``motioncapture.connect`` (e.g. OptiTrack's ``interface_ip``,
    ``port_command``); ``rigid_body`` the body's name in the system; ``status_hz`` rate of the
    ``mocap/status`` key; then the tables above."""

    system: MocapSystem = "optitrack"
    hostname: str = "127.0.0.1"
    options: dict[str, str] = {}
    rigid_body: Annotated[str, msgspec.Meta(min_length=1)] = "archer"
    status_hz: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 5.0
    frame: FrameConfig = FrameConfig()
    rate: RateConfig = RateConfig()
    checks: ChecksConfig = ChecksConfig()
    mock: MockConfig = MockConfig()

    def __post_init__(self) -> None:
        if "hostname" in self.options:
            raise ValueError("give the host as `hostname`, not in `options`")
        norm = sum(c * c for c in self.mock.quat_wxyz) ** 0.5
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"mock.quat_wxyz must be a unit quaternion, got |q| = {norm:.6g}")

    def connect_options(self) -> dict[str, str]:
        """The options of ``motioncapture.connect(system, options)``: for ``mock`` its body as the
        library's ``rigid_bodies`` string ``name(x,y,z,qw,qx,qy,qz)`` and ``frequency``."""
        if self.system == "mock":
            values = ",".join(f"{v:.9g}" for v in (*self.mock.position_m, *self.mock.quat_wxyz))
            return {
                "rigid_bodies": f"{self.rigid_body}({values})",
                "frequency": str(self.mock.frequency_hz),
                **self.options,
            }
        return {"hostname": self.hostname, **self.options}


class MocapFile(_Frozen, frozen=True, forbid_unknown_fields=True):
    mocap: MocapBridgeConfig = MocapBridgeConfig()


def load_mocap_config(path: Path | str | None = None, *, overrides: Iterable[str] = ()) -> MocapBridgeConfig:
    """Load ``configs/mocap.toml`` (or ``path``) with ``KEY=VALUE`` overrides (``mocap.frame.up_axis=y``).

    Raises:
        ConfigError: missing file, unknown key, wrong type or range (naming the key path).
    """
    path = Path(path) if path is not None else core_config.config_path("mocap.toml")
    return core_config.load(MocapFile, path, overrides=overrides).mocap
