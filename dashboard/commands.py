"""The operator's actions (setpoints, commands, notes) of the dashboard: :class:`OperatorActions`, a mixin of
:class:`~dashboard.app.DashboardApp` (which owns the session, the publishers and the GUI it reads).

Setpoints and the service's answer: a setpoint is first checked here with the
service's own rules that do not need the service (the workspace box of
``configs/service.toml``, :func:`core.feasibility.trajectory_refusal`): one that
fails is refused before sending, with the reason. Otherwise it is ``put`` on
``setpoint`` (congestion BLOCK) and shown as "sent, waiting for the service" until
the service's verdict on that ``seq`` arrives on ``mpc/stats``
(``setpoint_status`` / ``setpoint_seq``, :mod:`dashboard.decisions`): accepted, or
refused with the service's reason; no verdict within ``rates.verdict_timeout_s``
says the service did not answer. The reference drawn (and plotted) is the
setpoint the service last accepted, from any client: what it follows.
Trajectories carry ``t0`` = the robot time of the newest state the dashboard
has, so the service starts them at that time.

Flips: the "Flip" button (operator only) sends a flip setpoint at the target
(axis, "flip at" s from now and the boost "flip height" m from the Trajectory
folder; the flip kind of the trajectory selector sends the same). A flip turns
at a lift-off, not at a clock time; the service owns its phase and every plan
carries it (``Plan.flip_phase``, ``flip_t_start``): the attitude plot's reference
turns at the plan's ``flip_t_start``, and the status panel shows the newest plan's
phase (waiting, prepare, boost, turn, done).
With ``confirm_motion`` (set by the hardware profile) Flip and trajectories ask
for a confirmation first.


Commands: ``cmd/<verb>`` is a Zenoh ``get`` with a
:class:`~core.messages.CommandRequest` payload; the first
:class:`~core.messages.CommandReply` is shown (ok or its error), a Zenoh error
reply as an error, and no reply within ``rates.command_timeout_s`` as "nobody
answered".
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import viser
import zenoh

from core import topics
from core.errors import WireError
from core.feasibility import trajectory_refusal
from core.messages import TEXT_MAX, CommandReply, CommandRequest, Setpoint, Trajectory, decode, encode
from dashboard.config import DashboardConfig, TuningBound
from dashboard.decisions import Decisions, describe
from dashboard.fields import Workspace
from dashboard.gate import OperatorGate
from dashboard.kinematics import ray_ground_point
from dashboard.notes import build_note
from dashboard.panels import wire
from dashboard.telemetry import Telemetry

log = logging.getLogger(__name__)

#: Verbs only the operator may send (E-STOP is for everyone).
OPERATOR_VERBS = ("arm", "disarm", "reset", "respawn", "set_params", "inject_fault")
#: Verbs every client may send: E-STOP, and the replay timeline (it cannot move a robot).
VIEWER_VERBS = ("estop", "replay")
#: Defaults of the flip controls: armed this long (s) after it is sent, this much boost (m) on the hop before
#: the turn (``Trajectory.height``; without it the turn does not fit in one flight, docs/decisions.md).
FLIP_AT_S = 1.0
FLIP_HEIGHT_M = 0.3


@dataclass(frozen=True)
class ActionResult:
    """What happened to an operator action: ``ok``, a human ``message``, the reply or setpoint when any."""

    ok: bool
    message: str
    reply: CommandReply | None = None
    setpoint: Setpoint | None = None


def setpoint_from_click(
    ray_origin: Sequence[float],
    ray_direction: Sequence[float],
    *,
    seq: int = 0,
    t: float = 0.0,
    source: str = "dashboard",
) -> Setpoint | None:
    """The setpoint at the point where a click's ray meets the floor (z = 0); None if it does not."""
    point = ray_ground_point(ray_origin, ray_direction)
    if point is None:
        return None
    try:
        return Setpoint(position=point, seq=seq, t=t, source=source)
    except WireError:
        return None


class OperatorActions:
    """What an operator (or, for E-STOP and the replay timeline, anyone) can do: every action checks the
    :class:`~dashboard.gate.OperatorGate` again on the server and returns an :class:`ActionResult`."""

    cfg: DashboardConfig
    robot_id: str
    session: zenoh.Session
    gate: OperatorGate
    telemetry: Telemetry
    workspace: Workspace
    decisions: Decisions
    tuning_bounds: dict[str, TuningBound]
    commands_md: viser.GuiMarkdownHandle
    _server: viser.ViserServer | None
    _publisher: Any
    _notes_publisher: Any
    _lock: threading.Lock
    _setpoint_seq: int
    _note_seq: int
    _last_command: str

    def _refused(self, client_id: int | None) -> ActionResult | None:
        if self.gate.is_operator(client_id):
            return None
        holder = self.gate.holder
        who = f"; {holder.name} holds control" if holder is not None else ""
        return ActionResult(False, f"refused: client {client_id} is a viewer (no operator token){who}")

    def _robot_time(self) -> float:
        state = self.telemetry.message("state")
        return float(state.t) if state is not None else 0.0

    def _next_seq(self) -> int:
        with self._lock:
            self._setpoint_seq += 1
            return self._setpoint_seq

    def _operator_name(self, client_id: int | None) -> str:
        holder = self.gate.holder
        return holder.name if holder is not None and holder.client_id == client_id else ""

    def send_setpoint(
        self, client_id: int | None, position: Sequence[float], trajectory: Trajectory | None = None
    ) -> ActionResult:
        """Publish a :class:`Setpoint` (congestion BLOCK) for the operator ``client_id``; viewers are refused,
        and so (before sending) is a setpoint outside the workspace or a trajectory the service would refuse."""
        refused = self._refused(client_id)
        if refused is not None:
            return refused
        try:
            sp = Setpoint(
                position=(float(position[0]), float(position[1])),
                trajectory=trajectory,
                seq=self._next_seq(),
                t=self._robot_time(),
                source=f"dashboard:{self._operator_name(client_id)}",
            )
        except WireError as exc:
            return ActionResult(False, f"invalid setpoint: {exc}")
        return self._publish_setpoint(sp)

    def click_setpoint(
        self, client_id: int | None, ray_origin: Sequence[float], ray_direction: Sequence[float]
    ) -> ActionResult:
        """A click in the scene: its ray ∩ the floor becomes the target (operator only)."""
        refused = self._refused(client_id)
        if refused is not None:
            return refused
        sp = setpoint_from_click(
            ray_origin,
            ray_direction,
            seq=self._next_seq(),
            t=self._robot_time(),
            source=f"dashboard:{self._operator_name(client_id)}",
        )
        if sp is None:
            return ActionResult(False, "the click did not hit the floor")
        return self._publish_setpoint(sp)

    def precheck(self, sp: Setpoint) -> str | None:
        """Why the service would refuse ``sp`` on its own checks that need no service, or None: the
        trajectory's parameters (:func:`core.feasibility.trajectory_refusal`) and the workspace box."""
        traj = sp.trajectory
        if traj is not None:
            reason = trajectory_refusal(traj)
            if reason is not None:
                return reason
        centre = traj.center if traj is not None else sp.position
        reach = traj.size if traj is not None and traj.kind in ("square", "lissajous") else 0.0
        reason = self.workspace.refusal(sp.position[0], sp.position[1])
        return reason if reason is not None else self.workspace.refusal(centre[0], centre[1], reach)

    def _publish_setpoint(self, sp: Setpoint) -> ActionResult:
        if self._publisher is None:
            return ActionResult(False, "dashboard not started")
        reason = self.precheck(sp)
        if reason is not None:
            log.info("setpoint #%d not sent: %s", sp.seq, reason)
            return ActionResult(False, f"not sent: {reason}")
        self.decisions.sent(sp)
        self._publisher.put(encode(sp))
        log.info("setpoint #%d sent: %s", sp.seq, describe(sp))
        return ActionResult(True, f"setpoint #{sp.seq} {describe(sp)}: sent, waiting for the service", setpoint=sp)

    def send_preset(self, client_id: int, kind: str, axis: str, values: Mapping[str, float]) -> ActionResult:
        """A trajectory of ``kind`` from the validated field ``values`` (``x``, ``y``, ``size``, ``period``,
        ``at``, ``height``), starting at the newest state's robot time."""
        try:
            traj = Trajectory(
                kind=kind,  # type: ignore[arg-type]
                size=values["size"],
                period=values["period"],
                axis=axis,  # type: ignore[arg-type]
                at=values["at"],
                center=(values["x"], values["y"]),
                height=values["height"],
                t0=self._robot_time(),
            )
        except WireError as exc:
            return ActionResult(False, f"invalid trajectory: {exc}")
        return self.send_setpoint(client_id, traj.center, traj)

    def send_flip(
        self,
        client_id: int | None,
        center: Sequence[float],
        *,
        axis: str = "pitch",
        at: float = FLIP_AT_S,
        height: float = FLIP_HEIGHT_M,
    ) -> ActionResult:
        """A flip about ``axis`` at ``center`` (world m), armed ``at`` s from the newest state's robot time
        (its ``t0``), the hop before the turn boosted by ``height`` m; operator only, like every setpoint."""
        refused = self._refused(client_id)
        if refused is not None:
            return refused
        try:
            traj = Trajectory(
                kind="flip",
                axis=axis,  # type: ignore[arg-type]
                at=float(at),
                height=float(height),
                center=(float(center[0]), float(center[1])),
                t0=self._robot_time(),
            )
        except WireError as exc:
            return ActionResult(False, f"invalid flip: {exc}")
        return self.send_setpoint(client_id, traj.center, traj)

    def send_tuning(self, client_id: int | None, values: Mapping[str, float]) -> ActionResult:
        """``cmd/set_params`` with ``weights.<name>`` for every known weight, each clamped to its bounds."""
        params = {
            f"weights.{name}": self.tuning_bounds[name].clamp(float(v))
            for name, v in values.items()
            if name in self.tuning_bounds
        }
        if not params:
            return ActionResult(False, "no tunable parameter given")
        return self.send_command(client_id, "set_params", params=params)

    def send_command(
        self,
        client_id: int | None,
        verb: str,
        *,
        params: Mapping[str, float] | None = None,
        override_preflight: str = "",
    ) -> ActionResult:
        """Query ``cmd/<verb>`` and wait for the reply (``rates.command_timeout_s``); E-STOP for everyone.
        ``override_preflight`` (``arm``): the operator's written reason to arm without a passing preflight."""
        if verb not in topics.COMMAND_VERBS:
            return ActionResult(False, f"unknown command {verb!r}")
        if verb not in VIEWER_VERBS:
            refused = self._refused(client_id)
            if refused is not None:
                self._record_command(verb, refused)
                return refused
        if len(override_preflight) > TEXT_MAX:
            chars = len(override_preflight)
            too_long = ActionResult(False, f"{verb} not sent: override reason has {chars} chars, at most {TEXT_MAX}")
            self._record_command(verb, too_long)
            return too_long
        operator = self._operator_name(client_id)
        try:
            request = CommandRequest(
                operator=operator or f"viewer {client_id}",
                reason=f"dashboard {verb}",
                params=dict(params or {}),
                override_preflight=override_preflight,
            )
        except WireError as exc:
            invalid = ActionResult(False, f"{verb} not sent: {exc}")
            self._record_command(verb, invalid)
            return invalid
        key = topics.cmd_key(self.robot_id, verb)
        timeout = self.cfg.rates.command_timeout_s
        result: ActionResult | None = None
        for reply in self.session.get(key, payload=encode(request), timeout=timeout):
            if result is not None:
                continue
            if reply.ok is not None:
                try:
                    answer = decode(reply.ok.payload.to_bytes(), CommandReply, key=key)
                except WireError as exc:
                    result = ActionResult(False, f"{verb}: unreadable reply: {exc}")
                    continue
                text = f"{verb}: ok" if answer.ok else f"{verb}: error: {answer.error}"
                if answer.state:
                    text += f" (state {answer.state})"
                result = ActionResult(answer.ok, text, reply=answer)
            elif reply.err is not None:
                result = ActionResult(False, f"{verb}: error reply: {reply.err.payload.to_string()}")
        if result is None:
            who = "archer replay" if verb == "replay" else "lowlevel"
            result = ActionResult(False, f"{verb}: nobody answered on {key} within {timeout:g} s (is {who} running?)")
        self._record_command(verb, result)
        return result

    def send_note(self, client_id: int | None, kind: str, text: str) -> ActionResult:
        """Publish an :class:`OperatorNote` (``kind`` "note" | "marker") on ``operator/notes`` for the operator."""
        refused = self._refused(client_id)
        if refused is not None:
            return refused
        with self._lock:
            seq = self._note_seq + 1
        note = build_note(kind, text, operator=self._operator_name(client_id), robot_t=self._robot_time(), seq=seq)
        if isinstance(note, str):
            return ActionResult(False, f"{kind} not sent: {note}")
        if self._notes_publisher is None:
            return ActionResult(False, "dashboard not started")
        with self._lock:
            self._note_seq = seq
        self._notes_publisher.put(encode(note))
        log.info("%s #%d at t = %.3f s by %s: %r", kind, seq, note.t, note.operator, note.text)
        return ActionResult(True, f"{kind} #{seq} recorded at t = {note.t:.2f} s")

    def send_respawn(self, client_id: int | None, position_xy: tuple[float, float]) -> ActionResult:
        """``cmd/respawn`` at ``position_xy`` (world m, inside the workspace): the twin stood up there, IDLE."""
        x, y = position_xy
        reason = self.workspace.refusal(x, y)
        if reason is not None:
            return ActionResult(False, f"respawn not sent: {reason}")
        return self.send_command(client_id, "respawn", params={"x_m": x, "y_m": y})

    def send_replay(self, client_id: int | None, **params: float) -> ActionResult:
        """``cmd/replay`` with ``playing`` (0 | 1), ``speed`` and / or ``seek`` (s): for every client."""
        return self.send_command(client_id, "replay", params=params)

    def _record_command(self, verb: str, result: ActionResult) -> None:
        stamp = time.strftime("%H:%M:%S")
        with self._lock:
            self._last_command = f"{stamp} {result.message}"
        log.info("command %s: %s", verb, result.message)
        if self._server is not None:
            self.commands_md.content = f"**Last command**: {wire(self._last_command)}"

    @property
    def last_command(self) -> str:
        with self._lock:
            return self._last_command
