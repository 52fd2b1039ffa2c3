"""A recorder that dies is started again by ``archer up`` into the next part of the same session.

A real ``archer up --profile sim`` (plain TCP on a private port); its recorder is killed with
SIGKILL: ``archer up`` starts it again with the session's stamp, the new recorder writes
``<robot>-<stamp>-1.mcap``, the first part (no summary, no index) is salvageable with
``archer log recover``, and ``archer up``'s summary counts the restart and the downtime.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from support import ROOT, free_port, zenoh_config_on_port

from core import topics
from deploy.mcap_tools import recover


def _recorder_pids(sessions: Path) -> list[int]:
    found = subprocess.run(["pgrep", "-f", f"record --sessions-dir {sessions}"], capture_output=True, text=True)
    return [int(p) for p in found.stdout.split() if int(p) != os.getpid()]


def test_a_killed_recorder_writes_the_next_part_of_the_session(tmp_path: Path) -> None:
    sessions = tmp_path / "sessions"
    config = zenoh_config_on_port(tmp_path, free_port())
    env = {k: v for k, v in os.environ.items() if k != topics.ZENOH_CONFIG_ENV} | {"PYTHONUNBUFFERED": "1"}
    log = tmp_path / "up.log"
    cmd = [sys.executable, "-m", "deploy.cli", "up", "--profile", "sim", "--duration", "120", "--no-dashboard",
           "--sessions-dir", str(sessions), "--zenoh-config", str(config)]  # fmt: skip
    with log.open("w") as out:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, text=True)
    try:

        def wait(condition: object, what: str, timeout: float = 90.0) -> None:
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                if callable(condition) and condition():
                    return
                assert proc.poll() is None, f"archer up exited waiting for {what}:\n{log.read_text()[-3000:]}"
                time.sleep(0.1)
            raise AssertionError(f"timed out waiting for {what}:\n{log.read_text()[-3000:]}")

        def parts() -> list[Path]:
            return sorted(sessions.glob("*.mcap")) if sessions.exists() else []

        wait(lambda: parts() and parts()[0].stat().st_size > 50_000, "the recorder writing")
        first = parts()[0]
        assert re.fullmatch(r"archer-\d{8}T\d{6}Z\.mcap", first.name), first.name
        (pid,) = _recorder_pids(sessions)
        os.kill(pid, signal.SIGKILL)
        second = first.with_name(f"{first.stem}-1.mcap")
        wait(lambda: second.exists() and second.stat().st_size > 20_000, f"{second.name}, the session's next part")
        assert _recorder_pids(sessions) and _recorder_pids(sessions) != [pid]
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    text = log.read_text()
    assert "optional process recorder ended (killed by SIGKILL)" in text, text[-3000:]
    assert "started recorder (optional) again (1 of 3)" in text, text[-3000:]
    assert re.search(r"recorder .*restarted 1× \(\d+\.\d s not running\)", text), text[-2000:]
    salvaged = recover(first, tmp_path / "first-recovered.mcap")
    assert not salvaged.source_finished  # killed: no summary section, yet its chunks are read back
    assert salvaged.topics.get("archer/archer/state", 0) > 0, salvaged
