"""The socketcand server: protocol functions, real python-can clients over TCP on 127.0.0.1; and the
lowlevel's own client (:mod:`lowlevel.drivers.socketcand`) against it."""

from __future__ import annotations

import random
import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from can.interfaces.socketcand.socketcand import (
    convert_ascii_message_to_can_message,
    convert_can_message_to_ascii_message,
)

from hil.bus_stats import _data_frame_bits, _reference_frame_bits, frame_bits
from hil.errors import ProtocolError
from hil.socketcand import SocketcandServer
from hil.socketcand_protocol import Echo, LineSplitter, Mode, Open, Send, format_frame, format_send, parse_line
from lowlevel.drivers import socketcand as lowlevel_socketcand
from lowlevel.drivers.socketcand import SocketcandBus, parse_element


def _client(server: SocketcandServer) -> can.BusABC:
    return can.Bus(interface="socketcand", host="127.0.0.1", port=server.port, channel="can0")


def _frames() -> list[can.Message]:
    frames = []
    for n in range(9):
        frames.append(can.Message(arbitration_id=0x100 + n, data=bytes(range(n)), is_extended_id=False))
        frames.append(
            can.Message(arbitration_id=0x1ABC_DE00 + n, data=bytes(range(255, 255 - n, -1)), is_extended_id=True)
        )
    frames.append(can.Message(arbitration_id=0x7FF, data=b"\x00" * 8, is_extended_id=False))
    frames.append(can.Message(arbitration_id=0x000, data=b"", is_extended_id=False))
    return frames


def _recv_all(bus: can.BusABC, n: int) -> list[can.Message]:
    out: list[can.Message] = []
    while len(out) < n:
        msg = bus.recv(timeout=5.0)
        assert msg is not None, f"received {len(out)} of {n} frames"
        out.append(msg)
    return out


@pytest.fixture
def server() -> Iterator[SocketcandServer]:
    with SocketcandServer(port=0) as srv:
        yield srv


# --- pure functions ---------------------------------------------------------------------------


@pytest.mark.parametrize("msg", _frames())
def test_send_lines_from_python_can_parse_back(msg: can.Message) -> None:
    line = convert_can_message_to_ascii_message(msg).encode()
    command = parse_line(line)
    assert isinstance(command, Send)
    parsed = command.message
    assert (parsed.arbitration_id, parsed.is_extended_id, bytes(parsed.data)) == (
        msg.arbitration_id,
        msg.is_extended_id,
        bytes(msg.data),
    )


@pytest.mark.parametrize("msg", _frames())
def test_format_frame_is_what_python_can_parses(msg: can.Message) -> None:
    msg.timestamp = 1234.000567
    parsed = convert_ascii_message_to_can_message(format_frame(msg).decode())
    assert parsed is not None
    assert parsed.arbitration_id == msg.arbitration_id
    assert parsed.is_extended_id == msg.is_extended_id
    assert bytes(parsed.data) == bytes(msg.data)
    assert parsed.timestamp == pytest.approx(1234.000567, abs=1e-6)


def test_error_frame_format_is_parsed_as_error() -> None:
    msg = can.Message(arbitration_id=0x40, is_error_frame=True, timestamp=5.5)
    parsed = convert_ascii_message_to_can_message(format_frame(msg).decode())
    assert parsed is not None and parsed.is_error_frame and parsed.arbitration_id == 0x40


@pytest.mark.parametrize(
    ("msg", "line"),
    [
        (
            can.Message(arbitration_id=0x123, data=bytes.fromhex("11223344"), timestamp=1.0, is_extended_id=False),
            b"< frame 123 1.000000 11223344 >",
        ),
        (can.Message(arbitration_id=0x7FF, data=b"", timestamp=2.5, is_extended_id=False), b"< frame 7FF 2.500000  >"),
        (
            can.Message(arbitration_id=0x1ABCDE01, is_extended_id=True, data=b"\xff\x00", timestamp=12.000034),
            b"< frame 1ABCDE01 12.000034 FF00 >",
        ),
        (
            can.Message(arbitration_id=0x005, data=b"\x0a", timestamp=3.9999999, is_extended_id=False),
            b"< frame 005 4.000000 0A >",
        ),
        (can.Message(arbitration_id=0x040, is_error_frame=True, timestamp=5.5), b"< error 040 5.500000 >"),
    ],
)
def test_format_frame_golden_bytes(msg: can.Message, line: bytes) -> None:
    """The exact server → client element: 3 or 8 upper-case id digits, SEC.USEC with six digits
    (a rounding carry goes into the seconds), upper-case data without separators."""
    assert format_frame(msg) == line


@pytest.mark.parametrize(
    ("msg", "line"),
    [
        (can.Message(arbitration_id=0x201, data=b"\x0f\x00\x10\x00", is_extended_id=False), b"< send 201 4 f 0 10 0 >"),
        (can.Message(arbitration_id=0x1ABCDE01, data=b"\xff", is_extended_id=True), b"< send 1ABCDE01 1 ff >"),
        (can.Message(arbitration_id=0x080, data=b"", is_extended_id=False), b"< send 080 0  >"),
    ],
)
def test_format_send_golden_bytes(msg: can.Message, line: bytes) -> None:
    """The exact client → server element (python-can's socketcand client format), and it parses back."""
    assert format_send(msg) == line
    command = parse_line(line)
    assert isinstance(command, Send) and bytes(command.message.data) == bytes(msg.data)
    assert command.message.arbitration_id == msg.arbitration_id


def test_parse_line_commands() -> None:
    assert parse_line(b"< open can0 >") == Open("can0")
    assert parse_line(b"< rawmode >") == Mode("rawmode")
    assert parse_line(b"< echo >") == Echo()


@pytest.mark.parametrize(
    "line",
    [
        b"< send 800 1 0 >",  # 11-bit id too large
        b"< send 123 9 0 0 0 0 0 0 0 0 0 >",  # dlc > 8
        b"< send 123 2 1 >",  # fewer bytes than dlc
        b"< send 123 1 100 >",  # byte with 3 digits
        b"< send 12G 1 0 >",  # not hex
        b"< send 123456789 0 >",  # 9-digit id
        b"< fly me >",
        b"< >",
        b"send 123 0",
        b"< open >",
        b"< send \xff 0 >",
    ],
)
def test_parse_line_rejects_garbage(line: bytes) -> None:
    with pytest.raises(ProtocolError):
        parse_line(line)


def test_line_splitter_discards_garbage_and_handles_partial_elements() -> None:
    splitter = LineSplitter()
    assert splitter.feed(b"junk< hi") == []
    assert splitter.feed(b" >< send 1") == [b"< hi >"]
    assert splitter.feed(b"23 0  >") == [b"< send 123 0  >"]
    assert splitter.discarded == 1
    assert splitter.feed(b"< broken < echo >") == [b"< echo >"]
    assert splitter.discarded == 2
    assert splitter.feed(b"<" + b"x" * 300) == []
    assert splitter.discarded == 3


def test_frame_bits_bounds_and_stuffing() -> None:
    # 11-bit, 8 bytes: 111 bits without stuffing, at most 24 stuff bits.
    for data in (bytes(8), b"\xff" * 8, b"\x55" * 8, bytes(range(8))):
        bits = frame_bits(can.Message(arbitration_id=0x181, data=data, is_extended_id=False))
        assert 111 <= bits <= 135
    alternating = frame_bits(can.Message(arbitration_id=0x2AA, data=b"\x55" * 8, is_extended_id=False))
    zeros = frame_bits(can.Message(arbitration_id=0x000, data=bytes(8), is_extended_id=False))
    assert zeros > alternating  # long runs of equal bits cost stuff bits
    ext = frame_bits(can.Message(arbitration_id=0x1234567, data=bytes(8), is_extended_id=True))
    assert ext > zeros - 24 + 20  # 20 more header bits


def test_fast_frame_bits_equal_the_bitwise_definition() -> None:
    rng = random.Random(7)
    for _ in range(5000):
        extended = rng.random() < 0.3
        ident = rng.choice([0, (1 << (29 if extended else 11)) - 1, rng.randrange(1 << (29 if extended else 11))])
        remote = rng.random() < 0.05
        dlc = rng.randrange(9)
        data = bytes(rng.choice([0x00, 0xFF, 0x0F, 0xF0, 0x1F, rng.randrange(256)]) for _ in range(dlc))
        args = (ident, extended, remote, dlc, data)
        assert _data_frame_bits.__wrapped__(*args) == _reference_frame_bits(*args), args


# --- server over TCP --------------------------------------------------------------------------


def test_two_clients_exchange_frames_in_order(server: SocketcandServer) -> None:
    a, b = _client(server), _client(server)
    try:
        assert server.wait_for_clients(2)
        sent = _frames() * 3
        for msg in sent:
            a.send(msg)
        got = _recv_all(b, len(sent))
        assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == [
            (m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent
        ]
        b.send(can.Message(arbitration_id=0x321, data=b"\x01", is_extended_id=False))
        reply = a.recv(timeout=5.0)
        assert reply is not None and reply.arbitration_id == 0x321  # a never sees its own frames
        assert server.stats().frames == len(sent) + 1
    finally:
        a.shutdown()
        b.shutdown()


def test_garbage_from_a_client_is_ignored_and_counted(server: SocketcandServer) -> None:
    b = _client(server)
    assert server.wait_for_clients(1)
    raw = socket.create_connection(("127.0.0.1", server.port))
    try:
        assert raw.recv(64) == b"< hi >"
        raw.sendall(b"< open can0 >")
        assert raw.recv(64) == b"< ok >"
        raw.sendall(b"< rawmode >")
        assert raw.recv(64) == b"< ok >"
        raw.sendall(b"hello < send 999 1 0 >< nonsense >< send 123 2 a b >")
        msg = b.recv(timeout=5.0)
        assert msg is not None and msg.arbitration_id == 0x123 and bytes(msg.data) == b"\x0a\x0b"
        assert server.garbage_elements >= 3
    finally:
        raw.close()
        b.shutdown()


def test_wrong_channel_is_refused() -> None:
    with SocketcandServer(port=0, channel="can1") as srv, pytest.raises(can.CanError):
        _client(srv)


def test_disconnecting_client_does_not_affect_others(server: SocketcandServer) -> None:
    a, b, c = _client(server), _client(server), _client(server)
    try:
        assert server.wait_for_clients(3)
        c.shutdown()
        a.send(can.Message(arbitration_id=0x10, data=b"\x01", is_extended_id=False))
        msg = b.recv(timeout=5.0)
        assert msg is not None and msg.arbitration_id == 0x10
        raw = socket.create_connection(("127.0.0.1", server.port))
        raw.close()  # vanishes mid-handshake
        a.send(can.Message(arbitration_id=0x11, data=b"\x02", is_extended_id=False))
        msg = b.recv(timeout=5.0)
        assert msg is not None and msg.arbitration_id == 0x11
        assert server.clients_dropped >= 1
    finally:
        a.shutdown()
        b.shutdown()


def test_taps_and_tcp_clients_share_the_bus(server: SocketcandServer) -> None:
    tap = server.open_tap("sim")
    a = _client(server)
    try:
        assert server.wait_for_clients(1)
        tap.send(can.Message(arbitration_id=0x181, data=b"\x27\x06", is_extended_id=False))
        msg = a.recv(timeout=5.0)
        assert msg is not None and msg.arbitration_id == 0x181 and bytes(msg.data) == b"\x27\x06"
        a.send(can.Message(arbitration_id=0x201, data=b"\x0f\x00", is_extended_id=False))
        got = tap.recv(timeout=5.0)
        assert got is not None and got.arbitration_id == 0x201 and got.channel == "can0"
        assert tap.recv(timeout=0.0) is None  # a tap does not hear itself
    finally:
        a.shutdown()
        tap.shutdown()


def test_error_frames_reach_clients(server: SocketcandServer) -> None:
    a = _client(server)
    try:
        assert server.wait_for_clients(1)
        server.send_error(0x040)
        msg = a.recv(timeout=5.0)
        assert msg is not None and msg.is_error_frame
        assert server.stats().error_frames == 1
    finally:
        a.shutdown()


@pytest.mark.parametrize("suffix", [".log", ".blf"])
def test_traffic_log_reads_back(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"bus{suffix}"
    sent = _frames()
    with SocketcandServer(port=0, log_path=path) as srv:
        a, b = _client(srv), _client(srv)
        try:
            assert srv.wait_for_clients(2)
            for msg in sent:
                a.send(msg)
            _recv_all(b, len(sent))
        finally:
            a.shutdown()
            b.shutdown()
    logged = list(can.LogReader(str(path)))
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in logged] == [
        (m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent
    ]


def test_bus_load_statistics(server: SocketcandServer) -> None:
    tap, other = server.open_tap("a"), server.open_tap("b")
    try:
        for _ in range(100):
            tap.send(can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False))
        stats = server.stats()
        assert stats.frames == 100
        assert 100 * 111 <= stats.bits <= 100 * 135
        assert stats.load_fraction > 0.0
    finally:
        tap.shutdown()
        other.shutdown()


def test_a_server_without_io_thread_is_served_by_poll() -> None:
    """``start(io_thread=False)``: whoever calls ``poll`` is the I/O thread (the HIL plant's loop); a
    frame put on the bus from another thread still reaches the clients in bus order."""
    srv = SocketcandServer(port=0).start(io_thread=False)
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            srv.poll(0.01)

    io = threading.Thread(target=serve, daemon=True)
    io.start()
    tap = srv.open_tap("sim", listener=lambda msg: tap.send(_echo(msg)) if msg.arbitration_id == 0x080 else None)
    a = _client(srv)
    try:
        assert srv.wait_for_clients(1)
        a.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        reply = a.recv(timeout=5.0)  # answered from the listener, in the poll thread
        assert reply is not None and reply.arbitration_id == 0x181
        sent = _frames()
        for msg in sent:  # from this thread, not the poll thread
            tap.send(msg)
        got = _recv_all(a, len(sent))
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in sent]
    finally:
        a.shutdown()
        tap.shutdown()
        stop.set()
        io.join()
        srv.close()


def _echo(msg: can.Message) -> can.Message:
    return can.Message(arbitration_id=0x181, data=b"\x27\x06", is_extended_id=False)


# --- the lowlevel's client (lowlevel.drivers.socketcand) ---------------------------------------


def test_lowlevel_client_and_python_can_clients_share_the_bus(server: SocketcandServer) -> None:
    ours, theirs = SocketcandBus("can0", "127.0.0.1", server.port), _client(server)
    try:
        assert server.wait_for_clients(2)
        sent = _frames()
        ours.send_batch(sent[:10])  # one TCP write, in order
        for msg in sent[10:]:
            ours.send(msg)
        got = _recv_all(theirs, len(sent))
        assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == [
            (m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent
        ]
        for msg in sent:
            theirs.send(msg)
        back = _recv_all(ours, len(sent))
        assert [(m.arbitration_id, m.is_extended_id, bytes(m.data), m.channel) for m in back] == [
            (m.arbitration_id, m.is_extended_id, bytes(m.data), "can0") for m in sent
        ]
        server.send_error(0x040)
        error = ours.recv(timeout=5.0)
        assert error is not None and error.is_error_frame and error.arbitration_id & 0x040
        assert ours.recv(timeout=0.0) is None
    finally:
        ours.shutdown()
        theirs.shutdown()


def test_lowlevel_client_waits_for_a_server_that_is_still_starting() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    result: list[object] = []
    thread = threading.Thread(target=lambda: result.append(SocketcandBus("can0", "127.0.0.1", port)), daemon=True)
    thread.start()  # refused until the server below listens
    with SocketcandServer(port=port) as srv:
        thread.join(timeout=20.0)
        assert result and isinstance(result[0], SocketcandBus)
        bus = result[0]
        try:
            assert srv.wait_for_clients(1)
            srv.open_tap("t").send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
            msg = bus.recv(timeout=5.0)
            assert msg is not None and msg.arbitration_id == 0x123
        finally:
            bus.shutdown()


def test_lowlevel_client_refuses_a_wrong_channel_and_reports_a_closed_server() -> None:
    with SocketcandServer(port=0, channel="can1") as srv, pytest.raises(can.CanInitializationError):
        SocketcandBus("can0", "127.0.0.1", srv.port)
    srv = SocketcandServer(port=0).start()
    bus = SocketcandBus("can0", "127.0.0.1", srv.port)
    try:
        srv.close()
        assert bus.recv(timeout=5.0) is None  # the server's FIN: no frame, no spin
        assert bus.connection_lost
        with pytest.raises(OSError):
            for _ in range(100):  # the first writes after the peer closed may still be accepted
                bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    finally:
        bus.shutdown()


def test_lowlevel_client_parses_server_elements() -> None:
    msg = parse_element(b"< frame 181 12.000034 2706A0860100 >")
    assert msg is not None and (msg.arbitration_id, msg.is_extended_id, bytes(msg.data), msg.dlc) == (
        0x181,
        False,
        bytes.fromhex("2706A0860100"),
        6,
    )
    assert msg.timestamp == pytest.approx(12.000034)
    empty = parse_element(b"< frame 080 1.000000  >")
    assert empty is not None and empty.arbitration_id == 0x080 and empty.dlc == 0
    ext = parse_element(b"< frame 1ABCDE01 1.5 FF >")
    assert ext is not None and ext.is_extended_id and ext.arbitration_id == 0x1ABCDE01
    for junk in (b"< ok >", b"< echo >", b"< frame zz 1.0 00 >", b"< frame 123 >"):
        assert parse_element(junk) is None
    line = lowlevel_socketcand.format_send(
        can.Message(arbitration_id=0x201, data=b"\x0f\x00\x10\x00", is_extended_id=False)
    )
    command = parse_line(line)
    assert isinstance(command, Send)
    assert (command.message.arbitration_id, bytes(command.message.data)) == (0x201, b"\x0f\x00\x10\x00")
