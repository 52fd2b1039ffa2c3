"""The limits a session's plots and report draw against are the ones its stack ran: the recorded profile's
``limits`` (the profile decides every process's limits), not a default."""

from __future__ import annotations

from pathlib import Path

from deploy.session_series import _profile_limits

ROOT = Path(__file__).resolve().parent.parent


def _recorded(profile: str) -> dict[str, str]:
    """The session metadata of a stack of ``profile`` as the recorder embeds it (the profile's own file)."""
    text = (ROOT / "configs" / "profiles" / f"{profile}.toml").read_text()
    return {"profile": profile, f"config:profiles/{profile}.toml": text}


def test_a_hil_session_draws_against_the_hardware_limits_its_stack_ran() -> None:
    assert _profile_limits(_recorded("hil")) == "hardware"  # was "sim": only the hardware profile was known
    assert _profile_limits(_recorded("hardware")) == "hardware"
    assert _profile_limits(_recorded("sim")) == "sim"


def test_a_session_without_its_profile_or_with_a_broken_one_infers_nothing() -> None:
    assert _profile_limits({"profile": "hil"}) is None
    assert _profile_limits({"profile": "hil", "config:profiles/hil.toml": "limits = ["}) is None
    assert _profile_limits({"profile": "hil", "config:profiles/hil.toml": 'limits = "moon"'}) is None
