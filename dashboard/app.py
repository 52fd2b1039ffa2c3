"""The dashboard: a Viser web app that watches the robot over Zenoh and lets one operator steer it.

Threads and costs (it must never slow the control loop, which runs in
other processes, nor hog the CPU they share):

- Zenoh intake (:class:`dashboard.telemetry.Telemetry`) keeps only the
  latest message per topic (a one-sample ring for the fast streams, decoded
  once per frame; a decode-and-store callback for the slow ones);
- one render thread wakes at ``rates.scene_hz`` (30 Hz): poses of the robot
  and its ghost from the latest ``state`` / ``truth`` (a few quaternion
  products, :mod:`dashboard.kinematics`), each client's follow camera, the plan
  line when a new plan came, one sample into the plot windows; every
  ``scene_hz / plots_hz`` frames (10 Hz) the plots, the reference path and the
  text panels. Work per frame is bounded whatever the input rates;
- Viser's own threads serve the browsers; GUI callbacks (buttons, clicks)
  publish setpoints and send commands.

The parts: :mod:`dashboard.controls` (each browser's operator controls),
:mod:`dashboard.fields` (validated inputs, the workspace box), :mod:`dashboard.decisions`
(the service's verdicts), :mod:`dashboard.plots` (the plots), :mod:`dashboard.panels`
(the text panels), :mod:`dashboard.views` (camera, token field, workspace drawing),
:mod:`dashboard.commands` (the operator actions); this module wires them to Zenoh and renders.

Who may do what: every browser starts as a read-only viewer. The operator
controls (arm, disarm, reset, setpoints, presets, tuning) live in per-client
GUI elements, disabled until that client enters the operator token; the
:class:`~dashboard.gate.OperatorGate` checks every action again on the server
(a viewer's browser could send a click on a disabled element), and gives
control to one client at a time, released on disconnect. E-STOP is for
everyone.

Replays (``archer replay``, :mod:`deploy.replay`): a "REPLAY of <file>" badge, a timeline with
the session's events, and no E-STOP nor operator controls (:mod:`dashboard.replay_view`).

Setpoints (checked here, then the service's verdict), flips and commands: :mod:`dashboard.commands`.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import viser
import zenoh

from core import topics
from core.messages import (
    LowlevelStatus,
    MpcStats,
    Plan,
    Setpoint,
    State,
    Truth,
)
from core.params import Robot
from core.publishers import declare_publisher
from core.trajectory import reference_positions, reference_quats_wxyz
from dashboard import panels
from dashboard.commands import ActionResult, OperatorActions, setpoint_from_click
from dashboard.config import DashboardConfig, TuningBound
from dashboard.controls import VIEWER_MESSAGE, ClientControls, build_controls, feedback_text, verdict_feedback
from dashboard.decisions import Decisions, first_seq
from dashboard.errors import DashboardError
from dashboard.fields import Workspace, operator_fields
from dashboard.gate import OperatorGate, Unlock
from dashboard.kinematics import (
    LinkPoses,
    RobotGeometry,
    link_poses,
    plan_position_at,
    touchdown_indices,
)
from dashboard.panels import STALE_AFTER_S, replay_badge, wire
from dashboard.plots import Attitude, Plots
from dashboard.replay_view import REPLAY_ROBOT_ID, ReplayView
from dashboard.scene import GHOST_COLOR, GHOST_ROOT, ROBOT_ROOT, PlanVisual, ReferenceVisual, RobotVisual, add_floor
from dashboard.server import start_viser
from dashboard.telemetry import Telemetry
from dashboard.views import add_workspace

log = logging.getLogger(__name__)

__all__ = ["STALE_AFTER_S", "ActionResult", "DashboardApp", "replay_badge", "setpoint_from_click"]

#: Samples in the reference path drawn on the floor.
REFERENCE_SAMPLES = 200
#: How often the CPU share is re-measured, s.
CPU_MEASURE_PERIOD_S = 2.0
#: Where a new browser's camera starts (world m): behind-right of the origin, looking at hop height.
CAMERA_POSITION = (1.3, -1.6, 1.0)
CAMERA_LOOK_AT = (0.0, 0.0, 0.3)


def process_cpu_seconds() -> float:
    """User + system CPU time of this process, s (``os.times``; no psutil)."""
    t = os.times()
    return t.user + t.system


class DashboardApp(OperatorActions):
    """The dashboard on a Zenoh ``session``: :meth:`start` serves it, :meth:`stop` ends it.

    ``operator_token`` None means nobody can operate. ``tuning_values`` are the
    sliders' initial values (by weight name, see ``configs/dashboard.toml``).
    ``workspace`` the setpoint box (default: ``configs/service.toml``'s, what the service enforces).
    ``tls`` (certificate, key) PEM files: served over https / wss (:func:`dashboard.server.start_viser`).
    """

    def __init__(
        self,
        session: zenoh.Session,
        cfg: DashboardConfig,
        robot: Robot,
        *,
        operator_token: str | None,
        tuning_values: Mapping[str, float] | None = None,
        workspace: Workspace | None = None,
        tls: tuple[Path, Path] | None = None,
    ) -> None:
        self.cfg = cfg
        self.tls = tls
        self.robot_id = cfg.robot_id
        self.session = session
        self.geometry = RobotGeometry.from_robot(robot)
        self.gate = OperatorGate(operator_token)
        self.telemetry = Telemetry(cfg.robot_id)
        self.workspace = workspace if workspace is not None else Workspace.from_service_settings()
        self.field_specs = operator_fields(self.workspace)
        self.confirm_motion = cfg.confirms_motion
        self.tuning_bounds: dict[str, TuningBound] = dict(cfg.tuning)
        initial = dict(tuning_values or {})
        self._tuning_values = {n: b.clamp(initial.get(n, b.min)) for n, b in self.tuning_bounds.items()}
        self._server: viser.ViserServer | None = None
        self._publisher: Any = None
        self._token: Any = None  # alive/dashboard
        self._notes_publisher: Any = None
        self._note_seq = -1
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._setpoint_seq = first_seq() - 1
        self.decisions = Decisions(cfg.rates.verdict_timeout_s)
        self._last_command = "none yet"
        self._clients: dict[int, ClientControls] = {}
        self._frames = 0
        self._cpu_share = 0.0
        self._cpu_mark = (time.monotonic(), process_cpu_seconds())
        self._followed_at = time.monotonic()
        self.last_poses: LinkPoses | None = None
        self._seen: dict[str, object] = {}
        self._replaying = cfg.robot_id == REPLAY_ROBOT_ID
        self._attitude = Attitude()
        self._attitude_ref = Attitude()
        capacity = math.ceil(cfg.rates.window_s * cfg.rates.scene_hz) + 8
        self.plots = Plots(self.geometry, capacity, cfg.rates.window_s)
        self.windows = self.plots.windows

    def tuning_value(self, name: str) -> float:
        """The initial value of tuning slider ``name``."""
        return self._tuning_values[name]

    # ------------------------------------------------------------------ lifecycle

    @property
    def server(self) -> viser.ViserServer:
        if self._server is None:
            raise DashboardError("dashboard: not started")
        return self._server

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"{'https' if self.tls is not None else 'http'}://{self.cfg.host}:{self.port}"

    def start(self, *, render_thread: bool = True) -> None:
        """Serve on ``cfg.host:cfg.port`` (refusing a taken port), subscribe, start rendering.

        ``render_thread=False`` leaves frames to :meth:`render_frame` (deterministic tests).
        """
        self._server = start_viser(self.cfg.host, self.cfg.port, label=f"ARCHER · {self.robot_id}", tls=self.tls)
        try:
            self._build()
            self._publisher = declare_publisher(self.session, self.robot_id, "setpoint")
            self.telemetry.subscribe(self.session)
            self._notes_publisher = declare_publisher(self.session, self.robot_id, "operator_notes")
            self._token = self.session.liveliness().declare_token(topics.alive_key(self.robot_id, "dashboard"))
        except BaseException:
            self._server.stop()
            raise
        if render_thread:
            self._thread = threading.Thread(target=self._render_loop, name="dashboard-render", daemon=True)
            self._thread.start()
        log.info("dashboard serving %s (robot %s)", self.url, self.robot_id)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.telemetry.close()
        if self._publisher is not None:
            self._publisher.undeclare()
            self._publisher = None
        for handle in (self._token, self._notes_publisher):
            if handle is not None:
                handle.undeclare()
        self._token = self._notes_publisher = None
        if self._server is not None:
            self._server.stop()
            self._server = None

    def __enter__(self) -> DashboardApp:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ building the page

    def _build(self) -> None:
        server = self.server
        server.gui.configure_theme(show_share_button=False, control_width="large", brand_color=(217, 115, 26))
        server.scene.set_up_direction("+z")
        server.initial_camera.position = CAMERA_POSITION
        server.initial_camera.look_at = CAMERA_LOOK_AT
        scene = server.scene
        add_floor(scene)
        add_workspace(scene, self.workspace)
        self.robot_visual = RobotVisual(scene, self.geometry, ROBOT_ROOT, visible=False)  # shown at the first state
        self.ghost_visual = RobotVisual(
            scene, self.geometry, GHOST_ROOT, opacity=0.25, color=GHOST_COLOR, visible=False
        )
        self._ghost_shown = False
        self.plan_visual = PlanVisual(scene)
        self.reference_visual = ReferenceVisual(scene)
        scene.on_click()(self._on_scene_click)

        gui = server.gui
        self.estop_button = gui.add_button("E-STOP", color="red", icon=viser.Icon.HAND_STOP, order=0.0)
        self.estop_button.on_click(self._on_estop)
        self.estop_button.visible = not self._replaying
        self.status_md = gui.add_markdown("waiting for telemetry…", order=1.0)
        self.replay = ReplayView(
            gui, self.telemetry, lambda cid, p: self.send_replay(cid, **p), self._client_feedback, self._hide_controls
        )
        tabs = gui.add_tab_group(order=2.0)
        self.operator_tab = tabs.add_tab("Operator", viser.Icon.STEERING_WHEEL)
        health_tab = tabs.add_tab("Health", viser.Icon.HEART_RATE_MONITOR)
        with self.operator_tab:
            self.control_md = gui.add_markdown(self._control_text(), order=0.0)
            self.hint_md = gui.add_markdown("", order=0.1)
            self.preflight_md = gui.add_markdown(self._preflight_text(), order=0.2)
        self.plots_panel = self.plots.build(gui)
        self.mpc_md = self.plots.notes["Timing"]
        with health_tab:
            self.alive_md = gui.add_markdown("**Processes**: none seen yet")
            self.supervisor_md = gui.add_markdown("**Supervisor**: no lowlevel status yet")
            self.faults_md = gui.add_markdown("**Faults**: none")
            self.drives_md = gui.add_markdown("")
            self.commands_md = gui.add_markdown(f"**Last command**: {self._last_command}")
            self.audit_md = gui.add_markdown(panels.audit_text(None))
            self.errors_md = gui.add_markdown("")
        server.on_client_connect(self._on_client_connect)
        server.on_client_disconnect(self._on_client_disconnect)

    def _on_client_connect(self, client: viser.ClientHandle) -> None:
        client.camera.position = CAMERA_POSITION
        client.camera.look_at = CAMERA_LOOK_AT
        controls = build_controls(self, client, self.field_specs)
        with self._lock:
            self._clients[client.client_id] = controls
            replaying = self._replaying
        if replaying:
            controls.set_visible(False)

    @property
    def replaying(self) -> bool:
        """Showing a replay (``--robot replay``, or a ``replay/status`` arrived): no E-STOP, no operator controls."""
        with self._lock:
            return self._replaying

    def _hide_controls(self) -> None:
        """A replay is shown: hide the E-STOP and every client's operator controls (nothing to stop or command)."""
        with self._lock:
            self._replaying = True
            clients = list(self._clients.values())
        self.estop_button.visible = False
        for controls in clients:
            controls.set_visible(False)

    def _on_client_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._clients.pop(client.client_id, None)
        if self.gate.release(client.client_id):
            log.info("operator %s disconnected: control released", client.client_id)
        self._refresh_control_text()

    def on_unlock(self, client: viser.ClientHandle, controls: ClientControls, unlock: viser.GuiButtonHandle) -> None:
        """The client's "Take control": its token checked, its controls enabled when granted."""
        outcome = self.unlock(client.client_id, str(controls.token.value), str(controls.name.value))
        controls.token.value = ""  # type: ignore[misc]  # viser types GuiTextHandle.value read-only; it has a setter
        if outcome in (Unlock.GRANTED, Unlock.ALREADY_HELD):
            controls.set_enabled(True)
            unlock.disabled = True
            controls.feedback.content = f"**operator**: you hold control ({outcome.value})"
        else:
            controls.feedback.content = f"**refused**: {outcome.value}"

    def on_release(self, client: viser.ClientHandle, controls: ClientControls, unlock: viser.GuiButtonHandle) -> None:
        self.release(client.client_id)
        unlock.disabled = False

    @staticmethod
    def _lock_controls(controls: ClientControls) -> None:
        controls.set_enabled(False)
        controls.feedback.content = VIEWER_MESSAGE

    def show_result(self, controls: ClientControls, result: ActionResult) -> None:
        """``result`` in the client's feedback line; for a setpoint sent, its verdict follows there."""
        controls.feedback.content = feedback_text(result)
        if result.ok and result.setpoint is not None:
            controls.pending_seq = result.setpoint.seq
            self._follow_verdict(controls)

    def _follow_verdict(self, controls: ClientControls) -> None:
        seq = controls.pending_seq
        if seq is None:
            return
        kind, text = self.decisions.outcome(seq)
        self._set_text(controls.feedback, verdict_feedback(kind, text))
        if kind != "waiting":
            controls.pending_seq = None

    def _on_estop(self, event: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
        self._client_feedback(event.client_id, self.send_command(event.client_id, "estop"))

    def _on_scene_click(self, event: viser.SceneClickEvent) -> None:
        result = self.click_setpoint(event.client_id, event.ray_origin, event.ray_direction)
        with self._lock:
            controls = self._clients.get(event.client_id)
        if controls is not None:
            self.show_result(controls, result)
            if result.ok and result.setpoint is not None:
                controls.set_target(*result.setpoint.position)

    # ------------------------------------------------------------------ operator API

    def unlock(self, client_id: int, token: str, name: str = "") -> Unlock:
        """Give operator control to ``client_id`` if ``token`` is right and nobody else holds it."""
        outcome = self.gate.unlock(client_id, token, name)
        log.info("client %s asked for control: %s", client_id, outcome.value)
        self._refresh_control_text()
        return outcome

    def release(self, client_id: int) -> None:
        self.gate.release(client_id)
        with self._lock:
            controls = self._clients.get(client_id)
        if controls is not None:
            self._lock_controls(controls)
        self._refresh_control_text()

    def _client_feedback(self, client_id: int | None, result: ActionResult) -> None:
        with self._lock:
            controls = self._clients.get(client_id) if client_id is not None else None
        if controls is not None:
            self.show_result(controls, result)

    def _control_text(self) -> str:
        if not self.gate.configured:
            return "**Control**: no operator token configured: everyone is a viewer (E-STOP still works)"
        holder = self.gate.holder
        return "**Control**: free" if holder is None else f"**Control**: held by **{wire(holder.name)}**"

    def _refresh_control_text(self) -> None:
        if self._server is not None:
            self.control_md.content = self._control_text()

    # ------------------------------------------------------------------ rendering

    @property
    def cpu_share(self) -> float:
        """This process's CPU time over wall time in the last measurement period (1.0 = one core)."""
        return self._cpu_share

    def _render_loop(self) -> None:
        period = 1.0 / self.cfg.rates.scene_hz
        deadline = time.monotonic()
        while not self._stop.is_set():
            try:
                self.render_frame()
            except Exception:
                log.exception("dashboard render frame failed")
            deadline += period
            delay = deadline - time.monotonic()
            if delay < -period:  # fell behind (a stall): skip frames rather than catch up
                deadline = time.monotonic()
                delay = 0.0
            self._stop.wait(max(0.0, delay))

    def _new(self, name: str) -> Any:
        """The latest message of ``name`` if it differs from the one last rendered, else None."""
        msg = self.telemetry.message(name)
        if msg is None or self._seen.get(name) is msg:
            return None
        self._seen[name] = msg
        return msg

    def render_frame(self) -> None:
        """One frame: scene poses (every frame), plots and panels (every ``scene_hz / plots_hz`` frames)."""
        self._frames += 1
        server = self.server
        self.telemetry.poll()
        state: State | None = self._new("state")
        truth: Truth | None = self._new("truth")
        plan: Plan | None = self._new("plan")
        with server.atomic():
            if state is not None:
                poses = link_poses(
                    self.geometry, state.position, state.quat_wxyz, state.wheel_angles, state.foot_deflection
                )
                self.robot_visual.update(poses, state.contact)
                if self.last_poses is None:
                    self.robot_visual.frame.visible = True
                self.last_poses = poses
                self._sample_state(state)
            if truth is not None:
                ghost = link_poses(
                    self.geometry, truth.position, truth.quat_wxyz, truth.wheel_angles, truth.foot_deflection
                )
                self.ghost_visual.update(ghost, truth.contact)
            self._show_ghost()
            if plan is not None:
                self._draw_plan(plan)
        if state is not None:
            self._follow(state)
        status: LowlevelStatus | None = self._new("lowlevel_status")
        if status is not None:
            self._sample_status(status)
        wire_setpoint: Setpoint | None = self._new("setpoint")
        if wire_setpoint is not None:
            self.decisions.seen(wire_setpoint)
        stats: MpcStats | None = self._new("mpc_stats")
        if stats is not None:
            self.windows["mpc"].append(stats.t, (stats.solve_ms,))
            self.decisions.observe(stats)
        every = max(1, round(self.cfg.rates.scene_hz / self.cfg.rates.plots_hz))
        if self._frames % every == 0:
            self._update_slow()

    def _show_ghost(self) -> None:
        received = self.telemetry.latest("truth")
        show = received is not None and time.monotonic() - received.arrived < STALE_AFTER_S
        if show != self._ghost_shown:
            self.ghost_visual.frame.visible = show
            self._ghost_shown = show

    def _draw_plan(self, plan: Plan) -> None:
        positions = np.asarray(plan.positions, dtype=float)
        touchdowns = [plan.positions[i] for i in touchdown_indices(plan.modes)]
        self.plan_visual.update(positions, plan.quats_wxyz[-1], touchdowns)

    def _follow(self, state: State) -> None:
        """Each client's follow camera one step towards the torso's xy."""
        now = time.monotonic()
        dt, self._followed_at = now - self._followed_at, now
        with self._lock:
            cameras = [c.camera for c in self._clients.values()]
        for camera in cameras:
            camera.follow(state.position[:2], dt)

    def _active_setpoint(self) -> Setpoint | None:
        """The reference: the setpoint the service last accepted (None before any verdict)."""
        return self.decisions.accepted

    def _sample_state(self, state: State) -> None:
        """One sample into the state plots. Where there is no reference (no setpoint accepted, no plan covering
        ``t``) the reference series repeats the actual value: uPlot draws nothing at all with NaNs."""
        t = state.t
        x, y, z = state.position
        actual = self._attitude(state.quat_wxyz)
        sp = self._active_setpoint()
        if sp is not None:
            ref_x, ref_y = (float(v) for v in reference_positions(sp, t)[0])
            ref_quat = reference_quats_wxyz(sp, t, self._flip_start(sp))[0]
            ref = self._attitude_ref(ref_quat)
        else:
            ref_x, ref_y, ref = x, y, actual
        plan: Plan | None = self.telemetry.message("plan")
        at_t = plan_position_at(plan, t) if plan is not None else None
        z_plan = z if at_t is None else at_t[2]
        self.windows["position"].append(t, (x, ref_x, y, ref_y, z, z_plan))
        self.windows["attitude"].append(t, (actual[0], ref[0], actual[1], ref[1]))
        self.windows["wheel_speeds"].append(t, tuple(state.wheel_speeds))

    def _flip_start(self, sp: Setpoint) -> float:
        """The turn's start (robot s) for the attitude reference of flip setpoint ``sp``: the service's, from the
        newest plan (the service owns the flip's phase), ``inf`` before it (upright)."""
        plan: Plan | None = self.telemetry.message("plan")
        if sp.trajectory is None or sp.trajectory.kind != "flip" or plan is None or plan.flip_t_start is None:
            return math.inf
        return plan.flip_t_start

    def flip_phase(self) -> str | None:
        """The flip's phase as the newest plan says it (the service owns it), None without a flip."""
        plan: Plan | None = self.telemetry.message("plan")
        return None if plan is None or plan.flip_phase == "none" else plan.flip_phase

    def _sample_status(self, status: LowlevelStatus) -> None:
        tau = self.geometry.wheel_torque_max
        self.windows["wheel_torques"].append(status.t, (*status.wheel_torques, tau, -tau))
        self.windows["loop"].append(
            status.t, (status.loop_period_ms_p50, status.loop_period_ms_p99, status.loop_period_ms_max)
        )

    def _update_slow(self) -> None:
        """Plots, reference path, text panels and the verdicts in the feedback lines (at ``plots_hz``)."""
        now = time.monotonic()
        mark_t, mark_cpu = self._cpu_mark
        if now - mark_t >= CPU_MEASURE_PERIOD_S:
            cpu = process_cpu_seconds()
            self._cpu_share = (cpu - mark_cpu) / (now - mark_t)
            self._cpu_mark = (now, cpu)
        self.plots.update()
        self._draw_reference()
        self.replay.update()
        with self._lock:
            waiting = [c for c in self._clients.values() if c.pending_seq is not None]
        for controls in waiting:
            self._follow_verdict(controls)
        status: LowlevelStatus | None = self.telemetry.message("lowlevel_status")
        self._set_text(self.status_md, self._status_text())
        self._set_text(self.mpc_md, panels.mpc_text(self.telemetry.message("mpc_stats")))
        self._set_text(self.alive_md, panels.alive_text(self.telemetry.liveliness))
        self._set_text(self.supervisor_md, panels.supervisor_text(status))
        self._set_text(self.faults_md, panels.faults_text(status))
        self._set_text(self.hint_md, panels.fall_hint(status))
        self._set_text(self.preflight_md, self._preflight_text())
        self._set_text(self.audit_md, panels.audit_text(status))
        self._set_text(self.drives_md, panels.drives_text(status))
        self._set_text(
            self.errors_md, panels.errors_text(self.telemetry.decode_errors, self.telemetry.last_decode_error)
        )

    @staticmethod
    def _set_text(handle: viser.GuiMarkdownHandle, text: str) -> None:
        if handle.content != text:
            handle.content = text

    def _draw_reference(self) -> None:
        sp = self._active_setpoint()
        if sp is None:
            return
        state: State | None = self.telemetry.message("state")
        t_now = state.t if state is not None else (sp.trajectory.t0 if sp.trajectory is not None else 0.0)
        path = None
        now_xy = None
        if sp.trajectory is not None and sp.trajectory.kind in ("square", "lissajous"):
            span = min(self.cfg.rates.reference_lookahead_s, sp.trajectory.period)
            times = t_now + np.linspace(0.0, span, REFERENCE_SAMPLES)
            path = reference_positions(sp, times)
            now_xy = path[0]
        target = sp.trajectory.center if sp.trajectory is not None else sp.position
        self.reference_visual.update(target, path, now_xy)

    # ------------------------------------------------------------------ text panels

    def _age(self, name: str) -> float | None:
        received = self.telemetry.latest(name)
        return None if received is None else time.monotonic() - received.arrived

    def _preflight_text(self) -> str:
        return panels.preflight_text(self.telemetry.message("preflight"), hardware=self.cfg.limits == "hardware")

    def _status_text(self) -> str:
        return panels.status_text(
            self.telemetry.message("lowlevel_status"),
            self.telemetry.message("state"),
            self._age("state"),
            self.telemetry.message("mpc_stats"),
            self._age("mpc_stats"),
            self.decisions,
            self.flip_phase(),
            f"{self._control_text()} · dashboard CPU {100.0 * self._cpu_share:.0f} %",
        )
