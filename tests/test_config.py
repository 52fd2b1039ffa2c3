"""``core.config``: TOML reading, overrides, precedence file < overlay < override, validation errors."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import msgspec
import pytest

from core import config
from core.errors import ConfigError


class Inner(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    gain: float
    enabled: bool


class Sample(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    rate_hz: Annotated[int, msgspec.Meta(gt=0)]
    name: str
    weights: list[float]
    inner: Inner


SAMPLE_TOML = """\
rate_hz = 500
name = "file"
weights = [1.0, 2.0]

[inner]
gain = 1.0
enabled = false
"""


@pytest.fixture
def sample_path(tmp_path: Path) -> Path:
    path = tmp_path / "sample.toml"
    path.write_text(SAMPLE_TOML, encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("text", "key", "value"),
    [
        ("mpc.horizon=20", ["mpc", "horizon"], 20),
        ("a.b.c = -3", ["a", "b", "c"], -3),
        ("x=1.5", ["x"], 1.5),
        ("x=1e-3", ["x"], 1e-3),
        ("x=[1, 2.5]", ["x"], [1, 2.5]),
        ("x=[[0.0, 1.0], [2.0, 3.0]]", ["x"], [[0.0, 1.0], [2.0, 3.0]]),
        ('x="quoted string"', ["x"], "quoted string"),
        ("x=hardware", ["x"], "hardware"),
        ("x=true", ["x"], True),
        ("x=false", ["x"], False),
        ("x=a=b", ["x"], "a=b"),
        ("x=", ["x"], ""),
        ("x={ k = 1 }", ["x"], {"k": 1}),
    ],
)
def test_parse_override_types(text: str, key: list[str], value: Any) -> None:
    parsed_key, parsed = config.parse_override(text)
    assert parsed_key == key
    assert parsed == value
    assert type(parsed) is type(value)


@pytest.mark.parametrize("text", ["novalue", "=3", " . =3"])
def test_parse_override_rejects(text: str) -> None:
    with pytest.raises(ConfigError, match=r"override"):
        config.parse_override(text)


def test_apply_overrides_creates_tables_and_copies() -> None:
    base: dict[str, Any] = {"a": {"b": 1, "keep": "yes"}}
    out = config.apply_overrides(base, ["a.b=2", "new.deep.key=true"])
    assert out == {"a": {"b": 2, "keep": "yes"}, "new": {"deep": {"key": True}}}
    assert base == {"a": {"b": 1, "keep": "yes"}}


def test_later_override_wins() -> None:
    assert config.apply_overrides({}, ["x=1", "x=2"]) == {"x": 2}


def test_override_into_non_table() -> None:
    with pytest.raises(ConfigError, match=r"'a\.b\.c=1'.*'b' is not a table"):
        config.apply_overrides({"a": {"b": 5}}, ["a.b.c=1"])


def test_deep_merge() -> None:
    base = {"t": {"a": 1, "b": {"c": 2, "d": 3}}, "s": [1, 2]}
    overlay = {"t": {"b": {"d": 30}, "e": 4}, "s": [9]}
    merged = config.deep_merge(base, overlay)
    assert merged == {"t": {"a": 1, "b": {"c": 2, "d": 30}, "e": 4}, "s": [9]}
    assert base == {"t": {"a": 1, "b": {"c": 2, "d": 3}}, "s": [1, 2]}
    assert config.deep_merge({"t": 1}, {"t": {"x": 1}}) == {"t": {"x": 1}}  # a table replaces a scalar


def test_load_plain(sample_path: Path) -> None:
    cfg = config.load(Sample, sample_path)
    assert cfg == Sample(rate_hz=500, name="file", weights=[1.0, 2.0], inner=Inner(gain=1.0, enabled=False))
    with pytest.raises(AttributeError):
        cfg.rate_hz = 1  # type: ignore[misc]


def test_precedence_file_overlay_override(sample_path: Path) -> None:
    overlay = {"name": "overlay", "rate_hz": 250, "inner": {"gain": 2.0}}
    cfg = config.load(Sample, sample_path, overlay=overlay, overrides=["rate_hz=1000", "inner.enabled=true"])
    assert cfg.rate_hz == 1000  # override beats overlay beats file
    assert cfg.name == "overlay"  # overlay beats file
    assert cfg.weights == [1.0, 2.0]  # file only
    assert cfg.inner == Inner(gain=2.0, enabled=True)  # nested tables merge, not replace
    assert config.load(Sample, sample_path, overlay=overlay).rate_hz == 250


@pytest.mark.parametrize(
    ("overrides", "pattern"),
    [
        (["rate_hz=0"], r"Expected `int` >= 1 - at `\$\.rate_hz`"),
        (["rate_hz=1.5"], r"Expected `int`, got `float` - at `\$\.rate_hz`"),
        (["name=3"], r"Expected `str`, got `int` - at `\$\.name`"),
        (["inner.gain=fast"], r"Expected `float`, got `str` - at `\$\.inner\.gain`"),
        (["inner.extra=1"], r"unknown field `extra` - at `\$\.inner`"),
        (["extra=1"], r"unknown field `extra`"),
        (['weights=[1.0, "x"]'], r"at `\$\.weights\[1\]`"),
    ],
)
def test_load_errors_name_file_and_key(sample_path: Path, overrides: list[str], pattern: str) -> None:
    with pytest.raises(ConfigError, match=pattern) as info:
        config.load(Sample, sample_path, overrides=overrides)
    assert str(info.value).startswith(f"{sample_path}: ")


def test_missing_key(tmp_path: Path) -> None:
    path = tmp_path / "short.toml"
    path.write_text('name = "x"\nweights = []\n[inner]\ngain = 1.0\nenabled = true\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=r"missing required field `rate_hz`") as info:
        config.load(Sample, path)
    assert str(path) in str(info.value)


def test_read_toml_errors(tmp_path: Path) -> None:
    missing = tmp_path / "missing.toml"
    with pytest.raises(ConfigError, match="config file not found") as info:
        config.read_toml(missing)
    assert str(missing) in str(info.value)
    bad = tmp_path / "bad.toml"
    bad.write_text("[unterminated\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="invalid TOML") as info:
        config.load(Sample, bad)
    assert str(bad) in str(info.value)


def test_config_dir_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(config.CONFIG_DIR_ENV, raising=False)
    assert (config.config_path("robot.toml")).is_file()
    monkeypatch.setenv(config.CONFIG_DIR_ENV, str(tmp_path))
    assert config.config_dir() == tmp_path
    assert config.config_path("robot.toml") == tmp_path / "robot.toml"
