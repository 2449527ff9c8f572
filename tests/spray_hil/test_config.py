"""Configs: both shipped files load; bad values are refused naming file, field and reason."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spray_hil.config import Config, load_config_file, parse_config, resolve_config, with_overrides
from spray_hil.errors import ConfigError

from conftest_paths import CONFIGS


@pytest.mark.parametrize("name", ["asr", "paper"])
def test_shipped_configs_load(name: str) -> None:
    cfg = load_config_file(CONFIGS / f"{name}.yaml")
    assert isinstance(cfg, Config)
    assert resolve_config(name) == cfg


def test_asr_is_the_default_and_the_real_robot() -> None:
    cfg = resolve_config(None)
    assert cfg.drive.gear_ratio == 33 and cfg.drive.supply_voltage_v == 24
    assert load_config_file(CONFIGS / "paper.yaml").drive.gear_ratio == 1


@pytest.mark.parametrize(
    ("text", "field", "reason"),
    [
        ("motor: {resistance_ohm: -0.5}", "motor.resistance_ohm", "greater than 0"),
        ("controller: {rate_hz: 0}", "controller.rate_hz", "greater than or equal to 10"),
        ("controller: {kind: lqr}", "controller.kind", "'ssmc'"),
        ("motor: {resistence_ohm: 0.6}", "motor.resistence_ohm", "unknown key"),
        ("drive: {supply_voltage_v: .nan}", "drive.supply_voltage_v", "finite"),
        ("robot: {tank: {capacity_l: 10, initial_l: 30}}", "robot.tank", "exceeds capacity"),
    ],
)
def test_bad_values_name_file_field_and_reason(tmp_path: Path, text: str, field: str, reason: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config_file(path)
    msg = str(exc.value)
    assert str(path) in msg and field in msg and reason in msg


def test_yaml_syntax_error_has_a_line_number(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("motor:\n  resistance_ohm: [1, 2\n")
    with pytest.raises(ConfigError, match=r"broken.yaml: line \d+"):
        load_config_file(path)


def test_missing_file_and_non_mapping() -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config_file("/nonexistent/spray.yaml")
    with pytest.raises(ConfigError, match="must be a mapping"):
        parse_config("- 1\n- 2\n", "list.yaml")


def test_overrides_are_validated() -> None:
    cfg = with_overrides(Config(), {"controller": {"rate_hz": 500}})
    assert cfg.controller.period_ns == 2_000_000
    with pytest.raises(ConfigError, match="controller.rate_hz"):
        with_overrides(Config(), {"controller": {"rate_hz": -1}})


yaml_scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True), st.text(max_size=8))
yaml_trees = st.recursive(yaml_scalars, lambda kids: st.one_of(st.lists(kids, max_size=3), st.dictionaries(st.text(max_size=10), kids, max_size=4)), max_leaves=12)
sections = st.dictionaries(st.sampled_from(["robot", "motor", "drive", "controller", "scenario", "physics", "seed", "bogus"]), yaml_trees, max_size=4)


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.text(max_size=200), sections.map(repr)))
def test_config_fuzz_gives_config_or_config_error(text: str) -> None:
    """Random YAML (and random trees of sections) never escape as anything but ConfigError."""
    try:
        parse_config(text, "fuzz.yaml")
    except ConfigError as exc:
        assert str(exc).startswith("fuzz.yaml")
