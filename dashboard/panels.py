"""The dashboard's text panels (markdown) from the latest messages: pure functions, no GUI.

Viser renders markdown with raw HTML, so every string that came over the wire (reasons,
fault messages, statuses, process names, file names, decode errors) goes through
:func:`wire` (``html.escape``) before it is put into markdown, and backticks are
replaced so a wire string cannot close a code span either; inline code of a wire string is
:func:`code` (an HTML ``<code>``: in a markdown code span the escapes would show as typed).
"""

from __future__ import annotations

import html
import os
import time
from collections.abc import Mapping

from core.messages import LowlevelStatus, MpcStats, Preflight, ReplayStatus, State
from dashboard.decisions import Decisions, describe
from dashboard.telemetry import Liveness
from lowlevel.supervisor import TILT_CODE

#: Telemetry older than this is shown as stale, s.
STALE_AFTER_S = 1.0
#: Faults listed in Health (the newest).
FAULTS_SHOWN = 12
#: Commands of the lowlevel's audit trail listed in Health (the newest).
AUDIT_SHOWN = 10
#: The hint shown in the Operator tab after the twin fell.
FALL_HINT = "the twin fell: Respawn to stand it up"
#: What the Operator tab says on the hardware profile about arming (the lowlevel's ``--require-preflight``).
PREFLIGHT_RULE = (
    "arming the hardware needs a passing preflight (`archer preflight`), or an override with a written reason "
    '(the "override preflight: reason" field by Arm)'
)


def wire(text: object) -> str:
    """A wire string made safe for Viser's markdown: HTML-escaped, backticks replaced."""
    return html.escape(str(text)).replace("`", "&#96;")


def code(text: object) -> str:
    """A wire string as inline code: an HTML ``<code>`` of :func:`wire`'s text (a markdown code span would
    show the escapes themselves, ``&lt;b&gt;``, instead of the characters)."""
    return f"<code>{wire(text)}</code>"


def status_text(
    status: LowlevelStatus | None,
    state: State | None,
    state_age_s: float | None,
    stats: MpcStats | None,
    stats_age_s: float | None,
    decisions: Decisions,
    flip_phase: str | None,
    footer: str,
) -> str:
    """The status panel: supervisor, state (and whether stale), the last setpoint and the service's verdict on
    it, what the service follows (the accepted setpoint), the flip's phase, then ``footer`` (markdown)."""
    lines = []
    if status is None:
        lines.append("**Supervisor**: — (no lowlevel/status)")
    else:
        reason = f" — {wire(status.reason)}" if status.reason else ""
        lines.append(f"**Supervisor**: {code(status.state)}{reason}")
    if state is None or state_age_s is None:
        lines.append("**State**: none received")
    else:
        stale = " **STALE**" if state_age_s > STALE_AFTER_S else ""
        contact = "**ground contact**" if state.contact else "flight"
        p = state.position
        lines.append(f"**State**: t = {state.t:.2f} s, ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m, {contact}{stale}")
    service = "no mpc/stats" if stats is None else f"{code(stats.status)} ({(stats_age_s or 0.0):.1f} s ago)"
    accepted = decisions.accepted
    following = "none accepted yet" if accepted is None else f"#{accepted.seq} {describe(accepted)}"
    lines.append(f"**Setpoint**: {wire(decisions.text())}")
    lines.append(f"**Service** follows: {following} · mpc/stats {service}")
    if flip_phase is not None:
        lines.append(f"**Flip**: {flip_phase}")
    lines.append(footer)
    return "  \n".join(lines)


def mpc_text(stats: MpcStats | None) -> str:
    if stats is None:
        return "**QP**: no mpc/stats"
    flagged = " **flagged (shifted plan)**" if stats.flagged else ""
    return (
        f"**MPC**: {code(stats.status)} · QP {code(stats.qp_status or '—')} · {stats.solve_ms:.2f} ms · "
        f"{stats.iterations} it · {stats.qp_failures} QP failures{flagged}"
    )


def alive_text(alive: Mapping[str, Liveness]) -> str:
    if not alive:
        return "**Processes**: none seen yet (liveliness tokens under alive/*)"
    rows = ["**Processes**", "", "| process | state | since |", "|---|---|---|"]
    for process, liveness in sorted(alive.items()):
        mark = "alive" if liveness.alive else "**gone**"
        rows.append(f"| {wire(process)} | {mark} | {time.strftime('%H:%M:%S', time.localtime(liveness.since))} |")
    return "\n".join(rows)


def supervisor_text(status: LowlevelStatus | None) -> str:
    if status is None:
        return "**Supervisor**: no lowlevel status yet"
    plan_age = "—" if status.plan_age_ms is None else f"{status.plan_age_ms:.1f} ms"
    return (
        f"**Supervisor**: {code(status.state)} — {wire(status.reason or 'no reason given')}  \n"
        f"backend {code(status.backend)} · plan age {plan_age} · overruns {status.overruns} · "
        f"recording {'yes' if status.recording else 'no'} · lowlevel decode errors {status.decode_errors}"
    )


def faults_text(status: LowlevelStatus | None) -> str:
    """The faults table: each fault once (the supervisor counts its repeats), with its count and its first and
    last robot time (s), the newest :data:`FAULTS_SHOWN`."""
    if status is None or not status.faults:
        return "**Faults**: none"
    rows = ["**Faults**", "", "| code | count | first (s) | last (s) | message |", "|---|---|---|---|---|"]
    rows += [
        f"| {code(f.code)} | {f.count} | {f.first_t:.3f} | {f.last_t:.3f} | {_cell(f.message)} |"
        for f in status.faults[-FAULTS_SHOWN:]
    ]
    return "\n".join(rows)


def audit_text(status: LowlevelStatus | None) -> str:
    """The lowlevel's command audit trail (``LowlevelStatus.audit``): who did what, when, and the result, the
    newest :data:`AUDIT_SHOWN` first."""
    if status is None or not status.audit:
        return "**Commands (lowlevel audit)**: none yet"
    rows = ["**Commands (lowlevel audit)**", "", "| t (s) | command | by | result |", "|---|---|---|---|"]
    for entry in reversed(status.audit[-AUDIT_SHOWN:]):
        result = "ok" if entry.ok else "**refused**"
        why = f": {_cell(entry.reason)}" if entry.reason else ""
        rows.append(f"| {entry.t:.3f} | {code(entry.verb)} | {_cell(entry.operator or '—')} | {result}{why} |")
    return "\n".join(rows)


def _cell(text: str) -> str:
    """A wire string safe in a markdown table cell."""
    return wire(text).replace("|", "&#124;")


def fall_hint(status: LowlevelStatus | None) -> str:
    """What to do after the twin fell (FAULT over the ``twin`` backend with a ``tilt_limit`` fault), else ""."""
    if status is None or status.state != "FAULT" or status.backend != "twin":
        return ""
    if not any(f.code == TILT_CODE for f in status.faults):
        return ""
    return f"**{FALL_HINT}**"


def drives_text(status: LowlevelStatus | None) -> str:
    """A row per drive: CiA 402 state, statusword, the telemetry of its TPDO4 (current A, temperature °C,
    DC link V; following error counts) and the last EMCY."""
    if status is None or not status.drives:
        return ""
    rows = [
        "**Drives (CiA 402)**",
        "",
        "| node | state | statusword | current (A) | temperature (°C) | DC bus (V) | following error | last EMCY |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for d in status.drives:
        emcy = "—" if d.last_emcy == 0 else f"0x{d.last_emcy:04X} at {d.last_emcy_t:.3f} s"
        rows.append(
            f"| {d.node} | {wire(d.state)} | 0x{d.statusword:04X} | {d.current_a:.2f} | {d.temperature_c:.1f} | "
            f"{d.dc_bus_v:.1f} | {d.following_error} | {emcy} |"
        )
    return "\n".join(rows)


def errors_text(errors: Mapping[str, int], last_error: str) -> str:
    total = sum(errors.values())
    if total == 0:
        return "**Decode errors**: 0"
    counts = ", ".join(f"{wire(k)} {v}" for k, v in errors.items() if v)
    return f"**Decode errors**: {total} ({counts})  \nlast: {code(last_error[:200])}"


def replay_badge(status: ReplayStatus, age_s: float) -> str:
    """The "REPLAY of <file>" badge for a replay status received ``age_s`` s ago."""
    name = os.path.basename(status.source) or status.source
    stopped = f" · **replay stopped** (no status for {age_s:.0f} s)" if age_s > STALE_AFTER_S else ""
    return f"### REPLAY of {code(name)}\nrecorded as robot {code(status.robot_id)} · not live{stopped}"


def preflight_text(preflight: Preflight | None, *, hardware: bool) -> str:
    """The Preflight panel: the newest ``archer preflight`` result as a table (✓ / ✗ per check, value, expected),
    then the hint of each failed check; on the ``hardware`` profile, the arming rule (:data:`PREFLIGHT_RULE`)."""
    rule = f"\n\n*{PREFLIGHT_RULE}*" if hardware else ""
    if preflight is None:
        return f"**Preflight**: no preflight this session{rule}"
    verdict = "passed ✓" if preflight.passed else "FAILED ✗"
    profile = f"profile {wire(preflight.profile)}, " if preflight.profile else ""
    lines = [f"**Preflight**: {verdict} ({profile}{preflight.duration:.1f} s)", ""]
    if preflight.checks:
        lines += ["| | check | value | expected |", "|---|---|---|---|"]
        for c in preflight.checks:
            mark = "✓" if c.passed else "✗"
            value = _cell(c.value) or "—"
            value = f"{value} (skipped)" if c.skipped else value
            lines.append(f"| {mark} | {_cell(c.name)} | {value} | {_cell(c.expected) or '—'} |")
    failed = [c for c in preflight.checks if not c.passed and c.hint]
    if failed:
        lines += ["", *(f"- ✗ **{wire(c.name)}**: {wire(c.hint)}" for c in failed)]
    return "\n".join(lines) + rule
