"""`archer drives` against the real HIL plant: drives at their factory values are set up; then one drive's
wrong values, written over SDO (a heartbeat time, the abort connection option, a max torque), are
reported by ``--check`` with expected and actual, fixed by ``archer drives``, pass a second ``--check``,
and ``--store`` writes 0x1010:1 "save" on every drive (seen on the wire: the SDO download and the
drive's confirmation), which a plain apply never does.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from core import topics
from deploy.zenoh_session import open_session
from lowlevel.canopen_config import load_canopen_config
from lowlevel.drive_setup import drive_network
from lowlevel.drivers import cia301
from lowlevel.drivers.socketcand import open_can_bus
from tests.support import free_port, zenoh_config_on_port
from tests.test_preflight_hil import HIL_DEADLINES, REPO, Hil

WRONG = {(0x1017, 0): 7, (0x6007, 0): 0, (0x6072, 0): 5}
SAVE_DATA = cia301.SAVE_SIGNATURE.to_bytes(4, "little")


def _drives(hil: Hil, *extra: str) -> tuple[int, dict[str, Any]]:
    argv = [sys.executable, "-m", "deploy.cli", "drives", "--json", "--zenoh-config", str(hil.zenoh), *extra]
    run = subprocess.run([*argv, *hil.canopen_sets], cwd=REPO, env=hil.env, capture_output=True, text=True)
    assert run.stdout.strip(), run.stderr
    return run.returncode, json.loads(run.stdout)


def _cfg(hil: Hil) -> Any:
    sets = [f"canopen.bus.port={hil.bus_port}", f'canopen.imu.path="socket://127.0.0.1:{hil.imu_port}"']
    return load_canopen_config(overrides=[*sets, *HIL_DEADLINES])


def _set_wrong(hil: Hil, node: int) -> None:
    with drive_network(_cfg(hil)) as remotes:
        _, remote = remotes[node]
        for (index, _), value in WRONG.items():
            remote.sdo[index].raw = value


@pytest.fixture
def frames(tmp_path: Path) -> Iterator[tuple[Hil, list[can.Message]]]:
    """`archer hil` and every frame seen on its bus by a listener of the test's own."""
    hil = Hil(tmp_path)
    seen: list[can.Message] = []
    bus = open_can_bus(_cfg(hil).bus.bus_kwargs())
    stop = threading.Event()

    def listen() -> None:
        while not stop.is_set():
            msg = bus.recv(timeout=0.05)
            if msg is not None:
                seen.append(msg)

    thread = threading.Thread(target=listen, daemon=True)
    thread.start()
    yield hil, seen
    stop.set()
    thread.join(timeout=5)
    bus.shutdown()
    hil.stop()


def _saves(seen: list[can.Message]) -> tuple[set[int], set[int]]:
    """(nodes sent 0x1010:1 = "save", nodes that confirmed it) in ``seen``."""
    index = (0x1010).to_bytes(2, "little") + b"\x01"
    sent = {
        m.arbitration_id - cia301.SDO_RX_BASE
        for m in list(seen)
        if cia301.SDO_RX_BASE < m.arbitration_id < cia301.SDO_RX_BASE + 128
        and bytes(m.data[1:4]) == index
        and bytes(m.data[4:8]) == SAVE_DATA
    }
    confirmed = {
        m.arbitration_id - cia301.SDO_TX_BASE
        for m in list(seen)
        if cia301.SDO_TX_BASE < m.arbitration_id < cia301.SDO_TX_BASE + 128
        and m.data[0] == 0x60
        and bytes(m.data[1:4]) == index
    }
    return sent, confirmed


def test_check_reports_wrong_values_apply_fixes_them_and_store_saves(frames: Any) -> None:
    hil, seen = frames
    cfg = _cfg(hil)
    nodes = {d.node for d in cfg.drives}
    code, result = _drives(hil, "--check")  # drives at their factory values: much differs
    assert code == 1 and {m["node"] for m in result["mismatches"]} == nodes
    code, result = _drives(hil)
    assert code == 0 and result["passed"], (result["error"], result["mismatches"][:3])
    _set_wrong(hil, 2)

    code, result = _drives(hil, "--check")
    assert code == 1 and result["passed"] is False and not result["applied"]
    wrong = {(m["node"], m["object"]): (m["expected"], m["actual"]) for m in result["mismatches"]}
    assert wrong == {
        (2, "0x1017:00"): (cfg.drive_heartbeat_ms, 7),
        (2, "0x6007:00"): (cfg.abort_connection_option, 0),
        (2, "0x6072:00"): (wrong[(2, "0x6072:00")][0], 5),
    }
    assert wrong[(2, "0x6072:00")][0] != 5

    code, result = _drives(hil)
    assert code == 0 and result["passed"] and result["applied"] and not result["stored"], result
    assert _saves(seen) == (set(), set())  # applied, not stored

    code, result = _drives(hil, "--check")
    assert code == 0 and result["passed"] and result["mismatches"] == [], result

    code, result = _drives(hil, "--store")
    assert code == 0 and result["stored"], result
    assert _saves(seen) == (nodes, nodes)


def test_drives_and_calibrate_refuse_while_a_lowlevel_is_alive(frames: Any, tmp_path: Path) -> None:
    hil, seen = frames
    port = free_port()  # a mesh of its own, the lowlevel's token in the session that listens on it
    with open_session(endpoint=f"tcp/127.0.0.1:{port}") as session:
        token = session.liveliness().declare_token(topics.alive_key("archer", "lowlevel"))
        try:
            for command in ("drives", "calibrate"):
                argv = [sys.executable, "-m", "deploy.cli", command, "--zenoh-config"]
                argv += [str(zenoh_config_on_port(tmp_path, port)), *hil.canopen_sets]
                run = subprocess.run(argv, cwd=REPO, env=hil.env, capture_output=True, text=True)
                assert run.returncode != 0 and "live processes on the mesh: lowlevel" in run.stderr, (command, run)
        finally:
            token.undeclare()
    assert not [m for m in seen if cia301.SDO_RX_BASE < m.arbitration_id < cia301.SDO_RX_BASE + 128]  # no SDO sent
