"""The replay timeline of the dashboard: badge, play / pause, speed, position slider and the session's events.

Replays (``archer replay``, :mod:`deploy.replay`): when ``replay/status`` messages arrive (or the
dashboard was started on the replay's robot id, ``--robot replay``), the dashboard shows a replay:
a "REPLAY of <file>" badge under E-STOP (it says when the replay stopped sending status), a
timeline (play / pause, speed, position slider) sending ``cmd/replay`` queries — every client may
use it: a replay moves a timeline, never a robot — and the E-STOP and every operator control are
hidden (there is no robot to stop or command). While a client drags the slider the status does not
move it back for :data:`SCRUB_HOLD_S`.

Events: what happened in the replayed session — supervisor state changes (E-STOP and faults
among them: their reasons say so) and setpoints — as the dashboard sees them replayed, each at
its position in the session (the last status's position advanced by the time since at the
replay's speed, ±one status period), a button per event (the newest :data:`EVENTS_SHOWN`;
repeats at the same position, e.g. after a loop, are one) that seeks there.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import viser

from core.messages import LowlevelStatus, ReplayStatus, Setpoint
from dashboard.panels import replay_badge
from dashboard.telemetry import Telemetry

if TYPE_CHECKING:
    from dashboard.app import ActionResult

#: Playback speeds offered by the replay timeline.
REPLAY_SPEEDS = ("0.25", "0.5", "1", "2", "4", "8", "16")
#: Resolution of the replay position slider, s.
REPLAY_STEP_S = 0.01
#: After a client moves the replay slider, s during which the status does not move it.
SCRUB_HOLD_S = 1.0
#: Event buttons listed under the timeline (the newest).
EVENTS_SHOWN = 12
#: Robot id under which ``archer replay`` publishes by default (:data:`deploy.replay.DEFAULT_REPLAY_ID`).
REPLAY_ROBOT_ID = "replay"
#: Characters of an event's label (its reason cut).
EVENT_LABEL_MAX = 60


@dataclass(frozen=True)
class ReplayEvent:
    """Something that happened in the replayed session, at ``position_s`` s into it."""

    position_s: float
    label: str


def session_position(status: ReplayStatus, age_s: float) -> float:
    """The replay's position now (s into the session): the status's, advanced by ``age_s`` s at its speed
    while playing, within ``[0, duration]``."""
    if not status.playing:
        return status.position
    return min(max(status.position + max(age_s, 0.0) * status.speed, 0.0), status.duration)


class ReplayEvents:
    """The events seen replayed (supervisor state changes, setpoints), deduplicated by label and position."""

    def __init__(self) -> None:
        self._events: dict[tuple[str, float], ReplayEvent] = {}
        self._state: str | None = None
        self._setpoint_seq: int | None = None

    def observe_status(self, status: LowlevelStatus, position_s: float) -> ReplayEvent | None:
        """A replayed ``lowlevel/status``: an event when its state differs from the previous one's."""
        previous, self._state = self._state, status.state
        if status.state == previous:
            return None
        reason = f" — {status.reason}" if status.reason else ""
        return self._add(position_s, f"{status.state}{reason}")

    def observe_setpoint(self, setpoint: Setpoint, position_s: float) -> ReplayEvent | None:
        """A replayed setpoint: an event per new ``seq``."""
        if setpoint.seq == self._setpoint_seq:
            return None
        self._setpoint_seq = setpoint.seq
        what = setpoint.trajectory.kind if setpoint.trajectory is not None else "hold"
        x, y = setpoint.position
        return self._add(position_s, f"setpoint #{setpoint.seq} {what} ({x:.2f}, {y:.2f})")

    def _add(self, position_s: float, label: str) -> ReplayEvent | None:
        label = label[:EVENT_LABEL_MAX]
        key = (label, round(position_s, 0))
        if key in self._events:
            return None
        event = ReplayEvent(position_s, label)
        self._events[key] = event
        return event

    def newest(self) -> list[ReplayEvent]:
        """The newest :data:`EVENTS_SHOWN` events, in session order."""
        return sorted(list(self._events.values())[-EVENTS_SHOWN:], key=lambda e: e.position_s)


class ReplayView:
    """The replay badge, timeline and events in ``gui``; :meth:`update` at the panels' rate."""

    def __init__(
        self,
        gui: viser.GuiApi,
        telemetry: Telemetry,
        send: Callable[[int | None, dict[str, float]], ActionResult],
        feedback: Callable[[int | None, ActionResult], None],
        on_replaying: Callable[[], None],
    ) -> None:
        self._telemetry = telemetry
        self._send = send
        self._feedback = feedback
        self._on_replaying = on_replaying
        self._lock = threading.Lock()
        self._scrubbed_at = -math.inf
        self._shown = False
        self.events = ReplayEvents()
        self._seen: dict[str, object] = {}
        self._buttons: list[Any] = []
        self._gui = gui
        self.badge = gui.add_markdown("", order=0.5, visible=False)
        self.folder = gui.add_folder("Replay timeline", order=1.5, visible=False)
        with self.folder:
            self.play = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.speed = gui.add_dropdown("speed", REPLAY_SPEEDS, initial_value="1")
            self.slider = gui.add_slider("position (s)", 0.0, 1.0, REPLAY_STEP_S, 0.0)
            self.text = gui.add_markdown("")
            self.events_folder = gui.add_folder("Events (click to jump)")
        with self.events_folder:
            self.events_md = gui.add_markdown("none seen yet")
        self.play.on_click(self._on_play)
        self.speed.on_update(self._on_speed)
        self.slider.on_update(self._on_seek)

    @property
    def replaying(self) -> bool:
        """True once a ``replay/status`` arrived."""
        return self._shown

    def seek(self, client_id: int | None, position_s: float) -> ActionResult:
        """Seek the replay to ``position_s`` s (holding the slider there against the status for a while)."""
        with self._lock:
            self._scrubbed_at = time.monotonic()
        self.slider.value = position_s  # type: ignore[misc]  # has a setter
        return self._send(client_id, {"seek": position_s})

    def _on_play(self, event: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
        status: ReplayStatus | None = self._telemetry.message("replay_status")
        playing = 0.0 if status is not None and status.playing else 1.0
        self._feedback(event.client_id, self._send(event.client_id, {"playing": playing}))

    def _on_speed(self, event: viser.GuiEvent[Any]) -> None:
        if event.client_id is None:  # the status setting it
            return
        self._feedback(event.client_id, self._send(event.client_id, {"speed": float(self.speed.value)}))

    def _on_seek(self, event: viser.GuiEvent[Any]) -> None:
        if event.client_id is None:  # the status moving it
            return
        with self._lock:
            self._scrubbed_at = time.monotonic()
        self._feedback(event.client_id, self._send(event.client_id, {"seek": float(self.slider.value)}))

    def _new(self, name: str) -> Any:
        msg = self._telemetry.message(name)
        if msg is None or self._seen.get(name) is msg:
            return None
        self._seen[name] = msg
        return msg

    def update(self) -> None:
        """The badge, timeline and events, once a ``replay/status`` has arrived."""
        received = self._telemetry.latest("replay_status")
        if received is None:
            return
        status: ReplayStatus = received.message
        if not self._shown:
            self.badge.visible = True
            self.folder.visible = True
            self._shown = True
            self._on_replaying()
        age = time.monotonic() - received.arrived
        if self.badge.content != (badge := replay_badge(status, age)):
            self.badge.content = badge
        label, icon = ("Pause", viser.Icon.PLAYER_PAUSE) if status.playing else ("Play", viser.Icon.PLAYER_PLAY)
        if self.play.label != label:
            self.play.label = label
            self.play.icon = icon
        top = max(math.floor(status.duration / REPLAY_STEP_S) * REPLAY_STEP_S, REPLAY_STEP_S)
        if self.slider.max != top:
            self.slider.max = top
        with self._lock:
            scrubbing = time.monotonic() - self._scrubbed_at < SCRUB_HOLD_S
        if not scrubbing:
            self.slider.value = min(round(status.position / REPLAY_STEP_S) * REPLAY_STEP_S, top)  # type: ignore[misc]  # has a setter
        speed = f"{status.speed:g}"
        if speed in REPLAY_SPEEDS and self.speed.value != speed:
            self.speed.value = speed  # type: ignore[misc]  # has a setter
        state = "playing" if status.playing else "paused"
        text = f"**{status.position:.2f} / {status.duration:.2f} s** · {state} · x{status.speed:g}"
        if self.text.content != text:
            self.text.content = text
        self._update_events(session_position(status, age))

    def _update_events(self, position_s: float) -> None:
        added = False
        lowlevel: LowlevelStatus | None = self._new("lowlevel_status")
        if lowlevel is not None:
            added |= self.events.observe_status(lowlevel, position_s) is not None
        setpoint: Setpoint | None = self._new("setpoint")
        if setpoint is not None:
            added |= self.events.observe_setpoint(setpoint, position_s) is not None
        if not added:
            return
        for button in self._buttons:
            button.remove()
        self._buttons = []
        self.events_md.content = ""
        with self.events_folder:
            for event in self.events.newest():
                button = self._gui.add_button(f"{event.position_s:.1f} s · {event.label}")
                button.on_click(self._jump(event.position_s))
                self._buttons.append(button)

    def _jump(self, position_s: float) -> Callable[[viser.GuiEvent[viser.GuiButtonHandle]], None]:
        """An event button's callback: seek to ``position_s`` s."""

        def on_click(event: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
            self._feedback(event.client_id, self.seek(event.client_id, position_s))

        return on_click
