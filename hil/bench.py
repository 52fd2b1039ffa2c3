"""Measurements of the simulated bus through real python-can socketcand clients.

``python -m hil.bench`` prints one JSON object:
- ``ping_pong_ms``: round trip client A → server → client B → server → client A (p50, p99);
- ``sync_cycles_per_s``: a raw python-can master sends SYNC + one RPDO per drive and waits
  for the four TPDOs (statusword + position, transmission type 1), as fast as it can;
- ``sync_to_tpdo_ms``: SYNC sent → last of the four TPDOs received (p50, p99);
- ``bus_load_fraction``: bits on the wire during the cycle run / (1 Mbit/s × duration).
"""

from __future__ import annotations

import json
import struct
import time

import can
import numpy as np

from core.params import load_robot
from hil.bus import DriveBus
from hil.drive import Drive, drive_configs
from hil.socketcand import SocketcandServer
from lowlevel.drivers import cia301


def _client(server: SocketcandServer) -> can.BusABC:
    return can.Bus(interface="socketcand", host="127.0.0.1", port=server.port, channel="can0", tcp_tune=True)


def ping_pong(server: SocketcandServer, n: int = 1000) -> dict[str, float]:
    """Round-trip latency (ms) between two socketcand clients over ``n`` frames."""
    a, b = _client(server), _client(server)
    try:
        server.wait_for_clients(server.ready_clients() + 2)
        rtt = []
        for i in range(n):
            t0 = time.perf_counter()
            a.send(can.Message(arbitration_id=0x123, data=struct.pack("<I", i), is_extended_id=False))
            msg = b.recv(timeout=1.0)
            if msg is None:
                continue
            b.send(msg)
            if a.recv(timeout=1.0) is not None:
                rtt.append(time.perf_counter() - t0)
        ms = np.array(rtt) * 1e3
        return {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)), "n": len(rtt)}
    finally:
        a.shutdown()
        b.shutdown()


def sync_cycles(server: SocketcandServer, duration: float = 3.0, nodes: tuple[int, ...] = (1, 2, 3, 4)) -> dict:
    """SYNC + RPDOs → TPDOs cycles a raw python-can master completes through ``server``."""
    master = _client(server)
    try:
        server.wait_for_clients(server.ready_clients() + 1)
        master.send(cia301.nmt_frame(cia301.NmtCommand.START, 0))
        rpdos = [
            can.Message(arbitration_id=0x200 + n, data=struct.pack("<Hh", 0x06, 0), is_extended_id=False) for n in nodes
        ]
        expected = {0x180 + n for n in nodes}
        sync = cia301.sync_frame()
        latencies = []
        cycles = timeouts = 0
        bits0 = server.stats().bits
        t_start = time.perf_counter()
        while time.perf_counter() - t_start < duration:
            for frame in rpdos:
                master.send(frame)
            t0 = time.perf_counter()
            master.send(sync)
            pending = set(expected)
            while pending:
                msg = master.recv(timeout=0.1)
                if msg is None:
                    timeouts += 1
                    break
                pending.discard(msg.arbitration_id)
            else:
                cycles += 1
                latencies.append(time.perf_counter() - t0)
        elapsed = time.perf_counter() - t_start
        ms = np.array(latencies) * 1e3
        return {
            "sync_cycles_per_s": cycles / elapsed,
            "sync_to_tpdo_ms": {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99))},
            "cycles": cycles,
            "timeouts": timeouts,
            "bus_load_fraction": (server.stats().bits - bits0) / (server.bitrate * elapsed),
        }
    finally:
        master.shutdown()


def main() -> None:
    robot = load_robot("sim")
    with SocketcandServer(port=0) as server:
        bus = DriveBus(server, [Drive(c) for c in drive_configs(robot)]).start()
        try:
            result = {"ping_pong_ms": ping_pong(server), **sync_cycles(server)}
        finally:
            bus.stop()
        result["late_ticks"] = bus.counters.late_ticks
        result["ticks"] = bus.counters.ticks
    print(json.dumps(result))


if __name__ == "__main__":
    main()
