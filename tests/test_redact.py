"""Redaction of the config text a session embeds (:mod:`deploy.redact`): the repository's configs, crafted ones."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

from deploy.redact import REDACTED, redact_config, redact_override

ROOT = Path(__file__).resolve().parent.parent


def test_the_repository_zenoh_configs_lose_their_credentials_and_keep_the_rest() -> None:
    for name in ("robot.json5", "desktop.json5"):
        text = (ROOT / "configs" / "zenoh" / name).read_text()
        assert "CHANGE-ME" in text and "users.txt" in text and ".key" in text
        out = redact_config(text, name)
        assert "CHANGE-ME" not in out and "users.txt" not in out and '.key"' not in out
        assert f'usrpwd: "{REDACTED}"' in out and "_private_key: " + f'"{REDACTED}"' in out
        start = text.index("usrpwd: {")
        block = text[start : text.index("},", start) + 2]  # the usrpwd object, which goes whole
        kept = [line for line in text.replace(block, "").splitlines() if "private_key" not in line and line.strip()]
        assert [line for line in kept if line not in out.splitlines()] == []  # the rest stays, comments too


def test_toml_secrets_in_every_syntax_are_redacted_in_place() -> None:
    text = (
        '# the operator_token = "in-a-comment" stays a comment\n'
        'operator_token = "tok-1"   # trailing comment\n'
        'api_token = ""\n'
        "auth = { user = \"u\", password = 'pw-2' }\n"
        'note = """ password = "not-a-key" """\n'
        "[zenoh.usrpwd]\n"
        'user = "u"\n'
        "dictionary = 3\n"
        "[tls]\n"
        'certificate = "/c.pem"\n'
        'listen-private-key = "/k.pem"\n'
        "d.secret = 42\n"
    )
    out = redact_config(text, "x.toml")
    parsed = tomllib.loads(out)
    assert parsed["operator_token"] == REDACTED and parsed["api_token"] == ""
    assert parsed["auth"] == {"user": "u", "password": REDACTED}
    assert parsed["note"] == ' password = "not-a-key" '
    assert parsed["zenoh"]["usrpwd"] == {"user": REDACTED, "dictionary": REDACTED}
    assert parsed["tls"] == {"certificate": "/c.pem", "listen-private-key": REDACTED, "d": {"secret": REDACTED}}
    assert out.startswith("# the operator_token") and "# trailing comment" in out
    for secret in ("tok-1", "pw-2", "/k.pem", "42"):
        assert secret not in out


def test_a_toml_file_the_lexer_cannot_follow_is_embedded_as_redacted_json() -> None:
    text = 'password = """\n line one\n line "" two """\nport = 8080\n'
    out = redact_config(text, "odd.toml")
    assert "line one" not in out
    body = tomllib.loads(out) if not out.startswith("# archer:") else json.loads(out.split("\n", 1)[1])
    assert body == {"password": REDACTED, "port": 8080}


def test_pem_private_keys_go_wherever_they_are_and_overrides_are_redacted() -> None:
    pem = "-----BEGIN EC PRIVATE KEY-----\\nMHcCAQEEIBs3cr3t\\n-----END EC PRIVATE KEY-----"
    out = redact_config(f'{{ blob: "{pem}", cert: "-----BEGIN CERTIFICATE-----" }}', "z.json5")
    assert "MHcCAQEEIBs3cr3t" not in out and "BEGIN CERTIFICATE" in out
    assert redact_override("dashboard.operator_token=abc") == f"dashboard.operator_token={REDACTED}"
    assert (
        redact_override("zenoh.transport.auth.usrpwd.password=x") == f"zenoh.transport.auth.usrpwd.password={REDACTED}"
    )
    assert redact_override("robot.mass=3.0") == "robot.mass=3.0"
