"""An authenticated but hostile client of every role against a real ``archer up --profile sim``.

The stack runs with the authenticated default (deploy/credentials.py, a private port in a
temporary credentials directory, as tests/test_auth.py). For every role of
:data:`deploy.acl.ROLES` a peer with that role's *valid* credentials sends, at full rate
for a bounded count and time, malformed payloads on every key the role may put and on
every ``cmd/*`` verb it may query: random bytes, truncated real samples, ``NaN`` /
``Infinity`` / ``1e999`` in place of a number, deeply nested arrays and objects, wrong
JSON types, invalid UTF-8, and payloads at and beyond :data:`core.messages.PAYLOAD_BYTES_MAX`
of the key's type. Every payload is checked to be rejected by :func:`core.messages.decode`
before it is sent (nothing valid is sent: a valid ``disarm`` would stop the hopping by
design). The E-STOP put and ``cmd/estop`` are left out: any message there stops the robot,
by design (tests/test_auth.py). Afterwards every process of the stack is alive
(``alive/*`` tokens; the recorder, which has none, by a fresh ``recorder/status``; ``archer status``),
the supervisor is RUNNING, the twin's ``truth``
shows new touchdowns, and the lowlevel and the recorder counted the rejections.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import random
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from support import AuthenticatedStack, authenticated_sim_stack

from core import messages, topics
from core.errors import WireError
from deploy import acl, credentials
from deploy.command_client import wait_alive
from deploy.zenoh_session import open_session

ROOT = Path(__file__).resolve().parent.parent
ROBOT = "archer"
#: Processes of ``archer up --profile sim --no-dashboard``: those with a liveliness token, and the recorder
#: (no token: its ``recorder/status`` is its sign of life).
TOKENS = ("lowlevel", "service")
STACK_PROCESSES = (*TOKENS, "recorder")
#: Upper bounds of the fuzzing: payloads per (role, key) and seconds for all roles together.
PAYLOADS_PER_KEY = 260
FUZZ_SECONDS = 10.0
#: How long the fuzzers wait for their links to every peer (gossip) before they start.
LINK_WAIT_S = 20.0
#: Then how long for the peers' subscriber declarations to arrive over the new links.
DECLARATIONS_S = 3.0
#: Verbs whose every message stops the robot by design (left out, module docstring).
STOPPING = {"estop"}
#: Largest payload sent at all (beyond the biggest limit, CanFrames' ~2 MB), and the largest nested one.
HUGE_BYTES_MAX = 2_200_000
NESTED_BYTES_MAX = 256_000

_SUFFIX_TYPES = {t.suffix: t.message_type for t in topics.TOPICS.values()}
_NUMBER = re.compile(rb"(?<![\w\"])-?\d+\.\d+(?:e-?\d+)?")


def _mutations(valid: bytes, cls: type, rng: random.Random, count: int) -> Iterator[bytes]:
    """``count`` payloads derived from ``valid`` (a real encoding of ``cls``) that ``decode`` must refuse."""
    limit = messages.PAYLOAD_BYTES_MAX[cls.__name__]
    deep = min(limit, NESTED_BYTES_MAX)
    fixed = [
        b"[" * (deep // 2) + b"]" * (deep // 2),  # nested to the byte limit
        b'{"a":' * (deep // 6) + b"1" + b"}" * (deep // 6),
        b"[" * 100_000,  # unterminated and deep (refused by size where the limit is smaller)
        b'{"schema":1,"x":"' + b"a" * limit + b'"}',  # just beyond the limit
        b" " * (limit - 2) + b"{}",  # at the limit
        b"\x00" * min(4 * limit, HUGE_BYTES_MAX),  # far beyond
        b"null", b"true", b"[]", b'"state"', b"{}", b"-0", b"\xff\xfe\xfd", b'{"schema":"1"}', b'{"schema":999}',
        valid[:-1] + b',"unknown_field":1}', valid.replace(b"[", b'["\xc3\x28",', 1),
    ]  # fmt: skip
    numbers = [m.span() for m in _NUMBER.finditer(valid)]
    made = 0
    for payload in itertools.chain(fixed, itertools.repeat(None)):
        if made >= count:
            return
        if payload is None:
            kind = rng.randrange(5)
            if kind == 0:
                payload = rng.randbytes(rng.randrange(1, 512))
            elif kind == 1:
                payload = valid[: rng.randrange(1, max(2, len(valid)))]
            elif kind == 2 and numbers:
                start, end = rng.choice(numbers)
                bad = rng.choice([b"NaN", b"Infinity", b"-Infinity", b"1e999", b'"nan"', b"null", b"[1e308,1e308]"])
                payload = valid[:start] + bad + valid[end:]
            elif kind == 3:
                depth = rng.randrange(64, 20_000)
                payload = valid[:-1] + b',"deep":' + b"[" * depth + b"]" * depth + b"}"
            else:
                at = rng.randrange(len(valid))
                payload = valid[:at] + bytes([rng.randrange(256)]) + valid[at + 1 :]
        try:
            messages.decode(payload, cls)
        except WireError:
            made += 1
            yield payload


def _command_request() -> bytes:
    return messages.encode(messages.CommandRequest(operator="fuzz", params={"gain": 1.5}))


def _targets(role: str, samples: dict[str, bytes]) -> list[tuple[str, type, bytes, bool]]:
    """(key, type, a valid payload, is_query) for every key ``role`` may put and verb it may query."""
    spec = acl.ROLES[role]
    generic = json.dumps({"schema": messages.SCHEMA_VERSION, "t": 1.25, "position": [0.5, 0.25, 0.75]}).encode()
    out = [
        (f"archer/{ROBOT}/{suffix}", _SUFFIX_TYPES[suffix], samples.get(suffix, generic), False)
        for suffix in spec.publishes
        if suffix != acl.ESTOP_KEY
    ]
    out += [
        (topics.cmd_key(ROBOT, verb), messages.CommandRequest, _command_request(), True)
        for verb in spec.queries
        if verb not in STOPPING
    ]
    return out


def _fuzz(session: zenoh.Session, role: str, samples: dict[str, bytes], deadline: float, sent: dict[str, int]) -> None:
    rng = random.Random(f"fuzz-{role}")
    targets = _targets(role, samples)
    streams = [(key, is_query, _mutations(valid, cls, rng, PAYLOADS_PER_KEY)) for key, cls, valid, is_query in targets]
    publishers = {key: session.declare_publisher(key) for key, is_query, _ in streams if not is_query}
    while streams and time.monotonic() < deadline:
        for item in list(streams):
            key, is_query, payloads = item
            payload = next(payloads, None)
            if payload is None:
                streams.remove(item)
                continue
            if is_query:  # no wait for the answer: the replies are drained by Zenoh
                session.get(key, payload=payload, timeout=2.0, handler=lambda _reply: None)
            else:
                publishers[key].put(payload)
            sent[role] = sent.get(role, 0) + 1


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[AuthenticatedStack]:
    with authenticated_sim_stack(tmp_path) as running:
        yield running


def test_hostile_authenticated_clients_of_every_role_leave_the_robot_hopping(
    stack: AuthenticatedStack, tmp_path: Path
) -> None:
    creds, env, wait = stack
    lock = threading.Lock()
    statuses: list[messages.LowlevelStatus] = []
    recorder: list[messages.RecorderStatus] = []
    contacts: list[bool] = []
    samples: dict[str, bytes] = {}
    prefix = f"archer/{ROBOT}/"

    def on_any(sample: zenoh.Sample) -> None:
        suffix = str(sample.key_expr).removeprefix(prefix)
        cls = _SUFFIX_TYPES.get(suffix)
        if cls is None:
            return
        data = sample.payload.to_bytes()
        try:
            message = messages.decode(data, cls)
        except WireError:
            return  # the fuzzers' own payloads, seen by this subscriber too
        with lock:
            samples.setdefault(suffix, data)
            if isinstance(message, messages.LowlevelStatus):
                statuses.append(message)
            elif isinstance(message, messages.RecorderStatus):
                recorder.append(message)
            elif isinstance(message, messages.Truth):
                contacts.append(message.contact)

    def touchdowns(since: int) -> int:
        with lock:
            seen = contacts[since:]
        return sum(1 for a, b in itertools.pairwise(seen) if b and not a)

    def latest() -> messages.LowlevelStatus | None:
        with lock:
            return statuses[-1] if statuses else None

    with open_session(creds.config("monitor")) as monitor:
        monitor.declare_subscriber(topics.robot_keyexpr(ROBOT), on_any)
        wait(lambda: (s := latest()) is not None and s.state == "RUNNING", "the robot RUNNING", 90.0)
        wait(lambda: touchdowns(0) >= 2, "the robot hopping", 30.0)
        with lock:
            before_errors = statuses[-1].decode_errors
            recorder_before = recorder[-1].decode_errors if recorder else 0
            known = {k: v.decode() for k, v in samples.items()}

        # The fuzzers run in their own process: this one only watches (its callbacks never wait for them).
        (tmp_path / "samples.json").write_text(json.dumps(known))
        fuzz = subprocess.run(
            [sys.executable, str(Path(__file__)), str(creds.directory), str(tmp_path / "samples.json")],
            cwd=ROOT, env=env | {"PYTHONPATH": str(ROOT)}, capture_output=True, text=True, timeout=FUZZ_SECONDS + 60.0,
        )  # fmt: skip
        assert fuzz.returncode == 0, fuzz.stderr[-3000:]
        sent = json.loads(fuzz.stdout.splitlines()[-1])
        assert set(sent) == set(acl.ROLES) and sum(sent.values()) >= 1000, sent

        with lock:
            after_fuzz = len(contacts)
        wait(lambda: touchdowns(after_fuzz) >= 2, "touchdowns after the fuzzing", 30.0)
        wait(lambda: (s := latest()) is not None and s.state == "RUNNING", "the supervisor back in RUNNING", 30.0)
        now = latest()
        assert now is not None and now.decode_errors > before_errors  # plans, setpoints, recorder status, commands
        wait(
            lambda: (r := recorder[-1] if recorder else None) is not None and r.recording
            and r.decode_errors > recorder_before,
            "the recorder counting the rejected payloads", 15.0,
        )  # fmt: skip
    # A new client sees every process: the liveliness tokens, and in ``archer status`` the recorder writing.
    with open_session(creds.config("monitor")) as fresh:
        for process in TOKENS:
            assert wait_alive(fresh, ROBOT, process, timeout_s=20.0), f"alive/{process} gone after the fuzzing"
    done = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "status", "--robot", ROBOT, "--json", "--window", "1", "--discover", "15"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout.splitlines()[-1])
    assert set(report["alive"]) >= set(TOKENS), report["alive"]
    assert report["supervisor"]["state"] in {"RUNNING", "SAFE"}, report["supervisor"]  # SAFE: a stale plan, resumed
    assert report["supervisor"]["recording"], "the lowlevel sees no recorder writing after the fuzzing"


def main(credentials_directory: str, samples_file: str) -> None:
    """Run one fuzzer per role (threads) until done or :data:`FUZZ_SECONDS`; print the counts sent (JSON)."""
    creds = credentials.ensure(Path(credentials_directory))
    known = {k: v.encode() for k, v in json.loads(Path(samples_file).read_text()).items()}
    with contextlib.ExitStack() as stack:
        sessions = {role: stack.enter_context(open_session(creds.config(role))) for role in acl.ROLES}
        # A peer reaches only the peers it has a link to (gossip dials them): wait for every link, the
        # archer up process, the stack's processes and the other fuzzers, or the payloads miss some.
        links = 1 + len(STACK_PROCESSES) + len(sessions) - 1  # archer up's own session too
        wait_until = time.monotonic() + LINK_WAIT_S
        while min(len(list(s.info.peers_zid())) for s in sessions.values()) < links:
            if time.monotonic() > wait_until:
                found = {r: len(list(s.info.peers_zid())) for r, s in sessions.items()}
                raise SystemExit(f"fuzz: links to {links} peers expected, have {found}")
            time.sleep(0.1)
        time.sleep(DECLARATIONS_S)
        sent: dict[str, int] = {}
        deadline = time.monotonic() + FUZZ_SECONDS
        threads = [
            threading.Thread(target=_fuzz, args=(session, role, known, deadline, sent), daemon=True)
            for role, session in sessions.items()
        ]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        time.sleep(1.0)  # let the last (blocking) puts leave before the sessions close
    print(json.dumps(sent))


if __name__ == "__main__":
    main(*sys.argv[1:3])
