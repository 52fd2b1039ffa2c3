"""``archer log report`` / ``archer log list`` on a real session: ``archer up --profile sim`` recorded by its recorder.

- the session: the stack on the twin hops in place, then is sent a setpoint over Zenoh
  (as any outside tool would); the recorder's file is the input of every test;
- ``log report --out DIR``: report.html and the PNGs beside it, valid images with content,
  referenced by the page; ``--json``: the hop count equals the lift-offs counted here from
  the file's ``truth`` messages with mcap's own reader, the apex heights those flights'
  highest z, one tracking entry per setpoint with the service's verdict, and the numbers
  ``archer log info`` also reports (supervisor transitions, solve-time percentiles) agree;
- a browser (Debian's Chromium, headless, via Playwright) opens report.html from disk:
  every plot loads (naturalWidth > 0) and the hop count is on the page;
- odd input: an empty file, a non-MCAP file, a file cut inside its first record (nothing
  readable: exit 2 with the reason), a killed writer's file (reported as unfinished,
  exit 0), a session without states (what could be read: preflight and notes rendered);
- ``log list``: a directory of two sessions, a garbage file and an empty file lists all
  four, the unreadable ones with their error.
"""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from PIL import Image
from support import CHROMIUM, ArcherUp, Inbox, browser_page

from core import messages, topics
from core.messages import LowlevelStatus, Truth, decode, encode
from deploy import cli, mcap_tools
from deploy.report import summarize
from deploy.zenoh_session import open_session

TARGET_XY = (0.15, 0.0)
PNGS = ("timeline.png", "hops.png", "tracking.png", "limits.png", "timing.png")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
WAIT_MS = 30_000


class Watch(Inbox):
    def __init__(self) -> None:
        super().__init__()
        self.truth: list[messages.Truth] = []
        self.status: list[messages.LowlevelStatus] = []
        self.recorder: list[messages.RecorderStatus] = []


@pytest.fixture(scope="module")
def session_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A few seconds of ``archer up --profile sim`` hopping in place, then a setpoint, then Ctrl-C."""
    tmp = tmp_path_factory.mktemp("up")
    up = ArcherUp(tmp, "--no-dashboard")
    watch = Watch()
    try:
        with open_session(up.zenoh_config) as session:
            watch.subscribe(
                session,
                truth=("truth", Truth),
                status=("lowlevel_status", LowlevelStatus),
                recorder=("recorder_status", messages.RecorderStatus),
            )
            up.wait(lambda: any(s.recording for s in watch.recorder), 90.0, "the recorder recording", watch.lock)
            up.wait(lambda: any(s.state == "RUNNING" for s in watch.status), 90.0, "RUNNING", watch.lock)
            with watch.lock:
                seen = len(watch.truth)
            up.wait(lambda: len(watch.truth) > seen + 600, 60.0, "3 s of hopping", watch.lock)
            sp = messages.Setpoint(position=TARGET_XY, seq=7, source="reporttest")
            session.put(topics.key("archer", "setpoint"), encode(sp))
            with watch.lock:
                seen = len(watch.truth)
            up.wait(lambda: len(watch.truth) > seen + 800, 60.0, "4 s towards the setpoint", watch.lock)
    finally:
        assert up.stop() == 0, up.tail()
    (path,) = up.sessions_dir.glob("*.mcap")
    return path


def truth_in_file(path: Path) -> list[Truth]:
    with path.open("rb") as f:
        out = [decode(m.data, Truth) for _, c, m in make_reader(f).iter_messages() if c.topic.endswith("/truth")]
    return sorted(out, key=lambda m: m.t)


def report_json(path: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> dict:
    assert cli.main(["log", "report", str(path), "--json", *extra]) == 0
    return json.loads(capsys.readouterr().out)


def test_report_writes_the_page_and_its_plots(
    session_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "report"
    assert cli.main(["log", "report", str(session_file), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    page = (out / "report.html").read_text()
    for name in PNGS:
        png = out / name
        assert png.read_bytes()[:8] == PNG_MAGIC, name
        with Image.open(png) as image:
            image.verify()
        with Image.open(png) as image:
            pixels = np.asarray(image.convert("RGB"))
        height, width, _ = pixels.shape
        assert width >= 800 and height >= 250, (name, width, height)
        # drawn: axes, text and data, not a blank canvas (a 0.2 % share is ~600 pixels)
        assert np.mean(np.any(pixels < 200, axis=2)) > 0.002, name
        assert np.count_nonzero(np.any(pixels[:, :, :1] != pixels[:, :, 1:], axis=2)) > 200, name  # coloured data
        assert f"wrote {png}" in text
        assert f'src="{name}"' in page
    assert "no preflight recorded" in page and "no notes recorded" in page


def test_json_numbers_match_the_file(session_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    n = report_json(session_file, capsys)
    truth = truth_in_file(session_file)
    liftoffs = [i for i, (a, b) in enumerate(itertools.pairwise(truth), 1) if a.contact and not b.contact]
    assert n["hops"] == len(liftoffs) >= 5
    apex = []
    for i in liftoffs:
        flight = list(itertools.takewhile(lambda m: not m.contact, truth[i:]))
        apex.append(max(m.position[2] for m in flight))
    assert n["apex_m_mean"] == pytest.approx(sum(apex) / len(apex), abs=1e-4)
    assert n["apex_m_max"] == pytest.approx(max(apex), abs=1e-4)
    assert n["profile"] == "sim" and n["limits_profile"] == "sim" and n["finished"] and n["operator"] is None
    # the default hold, then the setpoint sent, accepted by the service and tracked
    default, sent = n["tracking"]
    assert default["source"] == "default" and default["error_m_max"] is not None
    assert sent["seq"] == 7 and sent["source"] == "reporttest" and sent["accepted"], sent
    assert sent["status"].startswith("accepted hold at (0.15, 0.00)")
    assert 0.0 < sent["error_m_mean"] <= sent["error_m_max"] and sent["error_m_max"] >= 0.1  # it started 0.15 m off
    # the numbers `archer log info` reports agree
    info = mcap_tools.info(session_file)
    assert [e["state"] for e in n["transitions"]] == [e["state"] for e in info["supervisor"]["transitions"]]
    assert n["faults"] == [] == info["supervisor"]["faults"]
    assert n["mpc_solve_ms"]["count"] == info["mpc_solve_ms"]["count"] > 0
    assert n["mpc_solve_ms"]["p50"] == pytest.approx(info["mpc_solve_ms"]["p50"], abs=1e-3)
    assert n["loop_period_ms"]["count"] == info["topics"]["archer/archer/lowlevel/status"]["count"]
    assert 0 < n["loop_period_ms"]["p50"] <= n["loop_period_ms"]["p99"] <= n["loop_period_ms"]["max"]
    assert 0.0 <= n["torque_saturation_fraction"] <= 1.0 and n["torque_limit_nm"] > 0
    assert n["duration_s"] == pytest.approx(info["duration_s"], abs=1e-6)


@pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian chromium not installed (apt-get install chromium)")
def test_the_page_in_a_browser(session_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "report"
    assert cli.main(["log", "report", str(session_file), "--out", str(out), "--json"]) == 0
    hops = json.loads(capsys.readouterr().out)["hops"]
    with browser_page(tmp_path, (out / "report.html").as_uri(), {"width": 1300, "height": 900}, WAIT_MS) as page:
        page.wait_for_function("Array.from(document.images).every(i => i.complete)")
        widths = page.eval_on_selector_all("img", "imgs => imgs.map(i => [i.getAttribute('src'), i.naturalWidth])")
        assert sorted(src for src, _ in widths) == sorted(PNGS)
        assert all(w > 0 for _, w in widths), widths
        assert page.inner_text("#hop-count") == f"{hops} hops"


def test_odd_files(session_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    garbage = tmp_path / "garbage.mcap"
    garbage.write_text("not a session at all")
    data = session_file.read_bytes()
    stub = tmp_path / "stub.mcap"
    stub.write_bytes(data[:40])  # magic and part of the header
    for path, why in ((empty, "empty file (0 bytes)"), (garbage, "not an MCAP file"), (stub, "no readable message")):
        assert cli.main(["log", "report", str(path), "--out", str(tmp_path / "out")]) == 2
        assert why in capsys.readouterr().err, why
    assert not (tmp_path / "out").exists()
    killed = tmp_path / "killed.mcap"
    killed.write_bytes(data[: len(data) * 2 // 3])
    assert cli.main(["log", "report", str(killed), "--out", str(tmp_path / "cut")]) == 0
    assert "UNFINISHED" in capsys.readouterr().out
    n = report_json(killed, capsys)
    assert not n["finished"] and 0 < n["hops"] < report_json(session_file, capsys)["hops"]
    assert "UNFINISHED" in (tmp_path / "cut" / "report.html").read_text()


def test_what_could_be_read_preflight_and_notes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A session of status, a preflight result and a note but no state: the report says what it has."""
    path = tmp_path / "stand.mcap"
    status = LowlevelStatus(
        state="IDLE",
        backend="canopen",
        loop_period_ms_p50=2.0,
        loop_period_ms_p99=2.4,
        loop_period_ms_max=3.1,
        wheel_torques=(0.0, 0.0, 0.0),
        foot_force=0.0,
        faults=(messages.Fault(t=1.5, code="imu_lost", message="no IMU packet for 0.1 s"),),
    )
    preflight = {
        "passed": False,
        "checks": [{"name": "supply", "passed": False, "value": 19.2, "expected": "[22, 26] V", "hint": "charge"}],
    }
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        chans = {
            k: w.register_channel(f"archer/stand/{k}", "json", 0) for k in ("lowlevel/status", "preflight", "notes")
        }
        w.add_message(chans["preflight"], 1_000_000_000, json.dumps(preflight).encode(), 0)
        for k in range(5):
            w.add_message(chans["lowlevel/status"], 1_100_000_000 + k * 50_000_000, encode(status), 0)
        note = {"t": 1.6, "name": "ops", "text": "foot <loose>"}
        w.add_message(chans["notes"], 1_300_000_000, json.dumps(note).encode(), 0)
        w.finish()
    out = tmp_path / "out"
    assert cli.main(["log", "report", str(path), "--out", str(out)]) == 0
    assert "no kinematics" in capsys.readouterr().out
    n = summarize(path).numbers
    assert n["hops"] is None and "no state or truth" in n["kinematics_error"]
    assert [f["code"] for f in n["faults"]] == ["imu_lost"] and n["loop_period_ms"]["max"] == 3.1
    assert n["preflight"] == preflight and n["notes"][0]["text"] == "foot <loose>"
    page = (out / "report.html").read_text()
    assert "preflight FAILED" in page and "charge" in page and "foot &lt;loose&gt;" in page
    assert (out / "timeline.png").is_file() and not (out / "hops.png").exists()


def test_list_sessions(session_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "sessions"
    d.mkdir()
    shutil.copy(session_file, d / "a-full.mcap")
    data = session_file.read_bytes()
    (d / "b-killed.mcap").write_bytes(data[: len(data) // 2])
    (d / "c-garbage.mcap").write_text("garbage")
    (d / "d-empty.mcap").write_bytes(b"")
    (d / "notes.txt").write_text("not listed")
    assert cli.main(["log", "list", str(d), "--json"]) == 0
    entries = json.loads(capsys.readouterr().out)
    assert [Path(e["file"]).name for e in entries] == ["a-full.mcap", "b-killed.mcap", "c-garbage.mcap", "d-empty.mcap"]
    full, killed, garbage, empty = entries
    assert full["hops"] == summarize(session_file).numbers["hops"] and full["profile"] == "sim" and full["faults"] == 0
    assert full["finished"] and full["error"] == "" and full["start_time_utc"]
    assert not killed["finished"] and 0 < killed["hops"] < full["hops"] and killed["duration_s"] < full["duration_s"]
    assert "not an MCAP file" in garbage["error"] and garbage["hops"] is None
    assert "empty file" in empty["error"]
    assert cli.main(["log", "list", str(d)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4 and f"hops {full['hops']}" in lines[0] and "(unfinished)" in lines[1]
    assert lines[2].startswith("c-garbage.mcap  UNREADABLE: ") and "not an MCAP file" in lines[2]
    assert cli.main(["log", "list", str(tmp_path / "nope")]) == 2
    assert "not a directory" in capsys.readouterr().err
