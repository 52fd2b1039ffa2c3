"""Operator notes and markers, and the dashboard's and recorder's liveliness, over real Zenoh (private port):
a real dashboard puts them on ``operator/notes``, the real recorder writes them, ``archer log report --json``
lists them; ``archer status``'s collector sees ``alive/dashboard`` and ``alive/recorder``."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from support import free_port, still_state

from core import topics
from core.messages import TEXT_MAX, OperatorNote, State, encode
from core.params import Robot
from dashboard.app import DashboardApp
from dashboard.config import load_dashboard_config
from dashboard.gate import Unlock
from dashboard.notes import build_note
from deploy.recorder import Recorder, RecorderOptions
from deploy.status import collect
from deploy.zenoh_session import open_session

ROBOT_ID = "notes"
TOKEN = "notes-token"
ROOT = Path(__file__).resolve().parents[1]


def wait_until(condition: Callable[[], bool], timeout_s: float = 30.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.02)
    return condition()


def _state(t: float) -> State:
    return still_state(t, position=(0.1, 0.2, 0.5), foot_deflection=0.0)


def test_a_note_and_a_marker_from_the_dashboard_are_recorded_and_in_the_report(tmp_path: Path, robot: Robot) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(endpoint=endpoint) as dash_session, open_session(endpoint=endpoint) as rec_session:
        rec = Recorder(rec_session, RecorderOptions(robot_id=ROBOT_ID, sessions_dir=tmp_path, profile="sim"))
        rec.start()
        cfg = load_dashboard_config(port=free_port(), robot_id=ROBOT_ID)
        app = DashboardApp(dash_session, cfg, robot, operator_token=TOKEN)
        app.start(render_thread=False)
        try:
            report = collect(dash_session, ROBOT_ID, endpoint=endpoint, window_s=0.5)
            assert {"dashboard", "recorder"} <= set(report.alive), report.alive

            notes_key = topics.key(ROBOT_ID, "operator_notes")
            state_key = topics.key(ROBOT_ID, "state")
            rec_session.put(state_key, encode(_state(12.5)))  # the newest state: the notes' robot time
            assert wait_until(lambda: app.telemetry.poll() >= 0 and app.telemetry.message("state") is not None)

            viewer = app.send_note(5, "note", "not mine to write")
            assert not viewer.ok and "viewer" in viewer.message
            assert app.unlock(7, TOKEN, "ana") is Unlock.GRANTED
            empty = app.send_note(7, "note", "   ")
            assert not empty.ok and "empty note" in empty.message
            assert app.send_note(7, "note", "wheel 2 <squeaks> & rattles").ok
            assert app.send_note(7, "marker", "").ok
            assert wait_until(lambda: rec.counters()[notes_key].written >= 2), rec.counters()[notes_key]
        finally:
            app.stop()
        (path,) = rec.finish().files
    out = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "log", "report", str(path), "--json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    notes = json.loads(out.stdout)["notes"]
    assert [(n["kind"], n["text"], n["name"], n["t"]) for n in notes] == [
        ("note", "wheel 2 <squeaks> & rattles", "ana", 12.5),
        ("marker", "", "ana", 12.5),
    ]
    assert all(n["wall_time_utc"].endswith("+00:00") for n in notes)


def test_a_note_is_bounded_and_checked() -> None:
    assert build_note("note", "x" * (TEXT_MAX + 1), operator="a", robot_t=0.0, seq=0) == (
        f"note of {TEXT_MAX + 1} characters: at most {TEXT_MAX}; shorten it"
    )
    assert "unknown note kind 'memo'" in str(build_note("memo", "x", operator="a", robot_t=0.0, seq=0))
    note = build_note("note", "  ok  ", operator="a", robot_t=1.5, seq=3)
    assert isinstance(note, OperatorNote) and note.text == "ok" and note.t == 1.5 and note.seq == 3
    with pytest.raises(Exception, match="a note must not be empty"):
        OperatorNote(wall_time_utc="2026-01-01T00:00:00+00:00", kind="note", text="")
