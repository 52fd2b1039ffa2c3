"""The recorder against hostile input and a hostile machine, with real Zenoh peers on a private loopback port.

- secrets: configs holding a token, a Zenoh password and dictionary file, a PEM private key
  (and an override and an environment variable with a token) are recorded into a session;
  none of them is anywhere in the file's bytes, raw or decompressed record by record, and
  the rest of each config is there;
- modes: under umask 0, session files (and ``log recover`` / ``log can`` outputs) are 0600,
  the directories the recorder creates 0700;
- hostile payloads (a 100 000-level nested document, invalid UTF-8, 10 MB of garbage) among
  valid states: recorded raw and counted, and every state after them is in the file;
- a writer thread that dies anyway: the recorder says so, ``run_until`` returns, the summary
  counts what was still queued;
- a full disk (a 512 KiB tmpfs, when this runs as root): no stub file while nothing fits; a
  file that had data is kept and recovers.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from support import free_port

from core import messages as m
from core.config import CONFIG_DIR_ENV
from core.topics import TOPICS
from deploy import mcap_tools
from deploy.mcap_stream import Scan, stream_messages
from deploy.recorder import Recorder, RecorderOptions
from deploy.redact import REDACTED
from deploy.zenoh_session import open_session

ROOT = Path(__file__).resolve().parent.parent
DEADLINE = 30.0
TOKEN = "tok-3f9a1c77e2d54b0c"
ZENOH_PASSWORD = "zpw-8d1e44a0b9c2"
DICTIONARY_FILE = "/etc/archer-test/secret-users-5e1b.txt"
KEY_PATH = "/etc/archer-test/robot-key-77ac.pem"
PEM_BODY = "MIIEvQIBADANBgkqhkiG9w0BAQEFAASCBKcwggSjAgEAAoIBAQC7h4f2cX9kQwErT0pLsecret"
PEM = f"-----BEGIN PRIVATE KEY-----\n{PEM_BODY}\n-----END PRIVATE KEY-----\n"
ENV_TOKEN = "envtok-c0ffee5ca1ab1e"
OVERRIDE_TOKEN = "ovrtok-a1b2c3d4e5f6"


def matched(pub: zenoh.Publisher) -> bool:
    """The publisher has a matching subscriber (the stub types ``matching_status`` as bool)."""
    status: Any = pub.matching_status
    return bool(status.matching)


def wait_for(condition: Callable[[], bool], what: str, seen: Callable[[], str] = str) -> None:
    end = time.monotonic() + DEADLINE
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}; got {seen()}")
        time.sleep(0.01)


def state(i: int) -> m.State:
    return m.State(
        seq=i,
        t=0.005 * i,
        position=(0.0, 0.0, 0.5),
        quat_wxyz=(1.0, 0.0, 0.0, 0.0),
        velocity=(0.0, 0.0, 0.0),
        angular_velocity_body=(0.0, 0.0, 0.0),
        contact=False,
        wheel_angles=(0.0, 0.0, 0.0),
        wheel_speeds=(0.0, 0.0, 0.0),
        foot_deflection=0.0,
        foot_velocity=0.0,
    )


def record(
    tmp_path: Path,
    options: RecorderOptions,
    publish: Callable[[Callable[[str, bytes], None]], None],
    expected: dict[str, int],
) -> Recorder:
    """Record what ``publish(put)`` puts (``put(topic name, payload)``) until ``expected`` arrived; finished."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(endpoint=endpoint) as rec_session, open_session(endpoint=endpoint) as pub_session:
        rec = Recorder(rec_session, options)
        rec.start()
        pubs = {
            name: pub_session.declare_publisher(
                TOPICS[name].key(options.robot_id), congestion_control=zenoh.CongestionControl.BLOCK
            )
            for name in expected
        }
        wait_for(lambda: all(matched(p) for p in pubs.values()), "the recorder's subscribers")
        publish(lambda name, payload: pubs[name].put(payload))
        keys = {TOPICS[name].key(options.robot_id): n for name, n in expected.items()}
        wait_for(
            lambda: all(rec.counters()[k].received >= n for k, n in keys.items()),
            f"every message (expected {keys})",
            lambda: str({k: c.received for k, c in rec.counters().items() if c.received}),
        )
        rec.finish()
        for p in pubs.values():
            p.undeclare()
    return rec


# --------------------------------------------------------------------------- secrets


def secret_configs(tmp_path: Path) -> tuple[Path, Path]:
    """A copy of configs/ with secrets in it, and a Zenoh config with a password, a dictionary file and a key."""
    configs = tmp_path / "configs"
    shutil.copytree(ROOT / "configs", configs)
    dashboard = configs / "dashboard.toml"
    text = dashboard.read_text()
    assert 'operator_token = ""' in text
    dashboard.write_text(text.replace('operator_token = ""', f'operator_token = "{TOKEN}"'))
    tls = f'# the robot\'s key\n[tls]\ncertificate = "/etc/cert.pem"\nkey = """\n{PEM}"""\n'
    (configs / "tls.toml").write_text(tls)
    zenoh_config = tmp_path / "zenoh-secret.json5"
    zenoh_config.write_text(
        "{\n"
        '  mode: "peer",\n'
        "  transport: {\n"
        "    auth: {\n"
        f'      usrpwd: {{ user: "robot", password: "{ZENOH_PASSWORD}", dictionary_file: "{DICTIONARY_FILE}" }},\n'
        "    },\n"
        f'    link: {{ tls: {{ listen_private_key: "{KEY_PATH}", listen_certificate: "/etc/cert.pem" }} }},\n'
        "  },\n"
        "}\n"
    )
    return configs, zenoh_config


def test_no_secret_of_any_config_in_the_session_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    configs, zenoh_config = secret_configs(tmp_path)
    monkeypatch.setenv(CONFIG_DIR_ENV, str(configs))
    monkeypatch.setenv("ARCHER_OPERATOR_TOKEN", ENV_TOKEN)
    options = RecorderOptions(
        robot_id="sec",
        sessions_dir=tmp_path / "sessions",
        profile="sim",
        extra_config_files=(zenoh_config,),
        overrides=(f"dashboard.operator_token={OVERRIDE_TOKEN}", "robot.mass=3.0"),
        publish_status=False,
    )
    rec = record(tmp_path, options, lambda put: [put("state", m.encode(state(i))) for i in range(20)], {"state": 20})
    (path,) = rec.summary().files
    secrets = [TOKEN, ZENOH_PASSWORD, DICTIONARY_FILE, KEY_PATH, PEM_BODY, ENV_TOKEN, OVERRIDE_TOKEN]

    raw = path.read_bytes()
    assert [s for s in secrets if s.encode() in raw] == []
    texts: list[bytes] = []
    scan = Scan(path, 0)
    for channel, msg in stream_messages(path, scan):
        texts += [channel.topic.encode(), repr(channel.metadata).encode(), msg.data]
    assert scan.finished and scan.messages >= 20
    texts += [s.data + s.name.encode() for s in scan.schemas.values()]
    texts += [repr(md.metadata).encode() for md in scan.metadata]
    texts += [a.data for a in scan.attachments]
    decompressed = b"\n".join(texts)
    assert [s for s in secrets if s.encode() in decompressed] == []

    with path.open("rb") as f:
        session = {md.name: md.metadata for md in make_reader(f).iter_metadata()}["archer.session"]
    dashboard = session["config:dashboard.toml"]
    assert f'operator_token = "{REDACTED}"' in dashboard and "port = 8080" in dashboard
    assert session["config:robot.toml"] == (configs / "robot.toml").read_text()  # nothing secret: as it is
    assert REDACTED in session["config:tls.toml"] and 'certificate = "/etc/cert.pem"' in session["config:tls.toml"]
    zenoh_text = session[f"config:{zenoh_config}"]
    assert f'usrpwd: "{REDACTED}"' in zenoh_text and f'listen_private_key: "{REDACTED}"' in zenoh_text
    assert 'listen_certificate: "/etc/cert.pem"' in zenoh_text and 'mode: "peer"' in zenoh_text
    assert session["overrides"] == f'["dashboard.operator_token={REDACTED}", "robot.mass=3.0"]'


# --------------------------------------------------------------------------- modes


@pytest.fixture
def umask_zero() -> Iterator[None]:
    previous = os.umask(0)
    try:
        yield
    finally:
        os.umask(previous)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_session_files_and_directories_are_the_owners_only(tmp_path: Path, umask_zero: None) -> None:
    sessions = tmp_path / "a" / "b" / "sessions"
    batch = m.CanFrames.pack(m.CAN_RECORD.pack(0.0, 0x080, 0, 0, b""), seq=1, t=0.0, total=1)
    rec = record(
        tmp_path,
        RecorderOptions(robot_id="modes", sessions_dir=sessions, publish_status=False),
        lambda put: (put("state", m.encode(state(0))), put("lowlevel_can", m.encode(batch))),
        {"state": 1, "lowlevel_can": 1},
    )
    (path,) = rec.summary().files
    assert [oct(mode(d)) for d in (tmp_path / "a", tmp_path / "a" / "b", sessions)] == [oct(0o700)] * 3
    assert oct(mode(path)) == oct(0o600)
    recovered = mcap_tools.recover(path, tmp_path / "recovered.mcap").output
    exported = mcap_tools.export_can(path, tmp_path / "frames.can.log").output
    assert [oct(mode(p)) for p in (recovered, exported)] == [oct(0o600)] * 2


# --------------------------------------------------------------------------- hostile payloads

NESTED = b'{"seq": 1, "t": 0.0, "position": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
INVALID_UTF8 = b'{"seq": 2, "t": 0.1, "reason": "\xff\xfe\xc3"}'
GARBAGE_10MB = np.random.default_rng(0).integers(0, 256, 10 * 1024 * 1024, dtype=np.uint8).tobytes()
HOSTILE = (NESTED, INVALID_UTF8, GARBAGE_10MB)


def test_hostile_payloads_are_counted_and_the_states_after_them_recorded(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Measured before: the nested document raised RecursionError in decode and killed the writer thread."""

    def publish(put: Callable[[str, bytes], None]) -> None:
        for i in range(50):
            put("state", m.encode(state(i)))
        for payload in HOSTILE:
            put("state", payload)
            put("lowlevel_status", payload)
            put("lowlevel_can", payload)
        put("state", NESTED)  # the same failure again on the same topic: counted, not logged again
        for i in range(50, 100):
            put("state", m.encode(state(i)))

    rec = record(
        tmp_path,
        RecorderOptions(robot_id="hostile", sessions_dir=tmp_path / "sessions", publish_status=False),
        publish,
        {"state": 104, "lowlevel_status": 3, "lowlevel_can": 3},
    )
    summary = rec.summary()
    assert summary.writer_error == "" and summary.failed == 0 and summary.unrecorded == 0 and summary.dropped == 0
    assert summary.decode_errors == 10
    for name, n, bad in (("state", 104, 4), ("lowlevel_status", 3, 3), ("lowlevel_can", 3, 3)):
        c = summary.topics[TOPICS[name].key("hostile")]
        assert (c.received, c.written, c.decode_errors) == (n, n, bad), name
    (path,) = summary.files
    with path.open("rb") as f:
        data = [msg.data for _, _, msg in make_reader(f).iter_messages(topics=[TOPICS["state"].key("hostile")])]
    valid = [m.decode(d, m.State).seq for d in data if d not in HOSTILE]
    assert valid == list(range(100))
    assert [d for d in data if d in HOSTILE] == [*HOSTILE, NESTED]  # kept raw, in order
    logged = [r.getMessage() for r in caplog.records if "failed to decode" in r.getMessage()]
    assert logged == []  # the nesting is decode's typed WireError now: counted above, not an exception to log
    info = mcap_tools.info(path)
    assert info["recorder"]["decode_errors"] == 10 and info["recorder"]["failed"] == 0
    assert {b["topic"] for b in info["invalid_messages"]} == {
        TOPICS["lowlevel_status"].key("hostile"),
        TOPICS["lowlevel_can"].key("hostile"),
    }


class _Fatal(BaseException):
    """An exception no per-message guard catches (as a bug in the writer loop itself would be)."""


class DyingRecorder(Recorder):
    """A recorder whose writer loop ends on :class:`_Fatal` at the first message (the thread dies)."""

    def _handle_guarded(self, item: object) -> None:  # type: ignore[override]
        raise _Fatal("injected: the writer loop itself failed")


def test_a_dead_writer_is_noticed_and_what_it_left_counted(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    hook = threading.excepthook
    threading.excepthook = lambda args: None  # the thread's death is the point; keep pytest's log clean
    try:
        with open_session(endpoint=endpoint) as rec_session, open_session(endpoint=endpoint) as pub_session:
            rec = DyingRecorder(
                rec_session, RecorderOptions(robot_id="dying", sessions_dir=tmp_path, publish_status=False)
            )
            rec.start()
            pub = pub_session.declare_publisher(
                TOPICS["state"].key("dying"), congestion_control=zenoh.CongestionControl.BLOCK
            )
            wait_for(lambda: matched(pub), "the recorder's subscriber")
            stop = threading.Event()
            pub.put(m.encode(state(0)))
            assert rec.run_until(stop) is False  # returns (without a stop) because the writer died
            for i in range(1, 11):
                pub.put(m.encode(state(i)))
            key = TOPICS["state"].key("dying")
            wait_for(lambda: rec.counters()[key].received == 11, "the 11 states, counted")
            summary = rec.finish()
            pub.undeclare()
    finally:
        threading.excepthook = hook
    assert "writer thread died" in summary.writer_error and "_Fatal" in summary.writer_error
    assert summary.unrecorded == 11 and summary.writer_error in summary.errors
    assert not rec.recording
    (path,) = summary.files
    with path.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # finished validly with what it had


# --------------------------------------------------------------------------- full disk


@pytest.fixture
def tiny_tmpfs(tmp_path: Path) -> Iterator[Path]:
    where = tmp_path / "tiny"
    where.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=512k", "tmpfs", str(where)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {done.stderr.decode().strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def fill(directory: Path) -> Path:
    """Fill the file system of ``directory`` (to the last block) with one file, which is returned."""
    filler = directory / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_EXCL)
    try:
        while os.write(fd, b"\0" * 4096):
            pass
    except OSError:
        pass
    finally:
        os.close(fd)
    return filler


def test_a_full_disk_leaves_no_stub_and_a_file_with_data_is_kept(tmp_path: Path, tiny_tmpfs: Path) -> None:
    sessions = tiny_tmpfs / "sessions"
    sessions.mkdir()
    filler = fill(tiny_tmpfs)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(endpoint=endpoint) as rec_session, open_session(endpoint=endpoint) as pub_session:
        rec = Recorder(
            rec_session,
            RecorderOptions(robot_id="full", sessions_dir=sessions, retry_period=0.2, publish_status=False),
        )
        rec.start()
        assert not rec.recording and "No space left on device" in rec.summary().errors[0]
        assert list(sessions.iterdir()) == []  # the file it tried to create is gone
        time.sleep(0.6)  # a few retries, each failing
        assert list(sessions.iterdir()) == [] and len(rec.summary().errors) >= 2

        filler.unlink()  # room for the header and a little data, then full again
        wait_for(lambda: rec.recording, "recording once there is room")
        pub = pub_session.declare_publisher(
            TOPICS["truth"].key("full"), congestion_control=zenoh.CongestionControl.BLOCK
        )
        wait_for(lambda: matched(pub), "the recorder's subscriber")
        i = 0
        while rec.recording:
            pub.put(np.random.default_rng(i).bytes(2048))  # incompressible: fills the disk quickly
            i += 1
            if i % 20 == 0:
                time.sleep(0.1)  # ~400 KB/s: several flushes before the disk is full
            assert i < 100_000, "the disk never filled"
        summary = rec.finish()
        pub.undeclare()
    (path,) = summary.files  # the one that had data; every later attempt removed its stub
    assert sorted(sessions.iterdir()) == [path] and path.stat().st_size > 0
    report = mcap_tools.recover(path, tmp_path / "recovered.mcap")
    assert 0 < report.topics[TOPICS["truth"].key("full")] < i


DYING_RECORD = """
import sys
from deploy import cli, recorder


def boom(self, item):
    raise SystemExit("injected: the writer loop itself failed")


recorder.Recorder._handle_guarded = boom
sys.exit(cli.main(sys.argv[1:]))
"""


def test_archer_record_exits_nonzero_when_its_writer_dies(tmp_path: Path) -> None:
    """The real ``archer record`` process (its writer loop made to fail) exits 1 by itself, the file finished."""
    port = free_port()
    config = tmp_path / "zenoh.json5"
    endpoint = f"tcp/127.0.0.1:{port}"
    scouting = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    table = {"mode": "peer", "listen": {"endpoints": [endpoint]}, "connect": {"endpoints": [endpoint]}}
    config.write_text(json.dumps({**table, "scouting": scouting}))
    argv = [sys.executable, "-c", DYING_RECORD, "record", "--sessions-dir", str(tmp_path / "s")]
    argv += ["--robot", "dies", "--zenoh-config", str(config)]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().startswith("recording to ")
        with open_session(endpoint=endpoint) as session:
            pub = session.declare_publisher(
                TOPICS["state"].key("dies"), congestion_control=zenoh.CongestionControl.BLOCK
            )
            wait_for(lambda: matched(pub), "the recorder's subscriber")
            pub.put(m.encode(state(0)))
            out, err = proc.communicate(timeout=DEADLINE)  # no signal sent: it ends by itself
            pub.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1, err
    assert "writer thread died" in err and "1 unrecorded" in out
    (path,) = (tmp_path / "s").iterdir()
    with path.open("rb") as f:
        assert make_reader(f).get_summary() is not None
