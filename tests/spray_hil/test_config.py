"""Configs: both shipped files load; bad values are refused naming file, field and reason."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spray_hil.config import Config, config_from_dict, load_config_file, parse_config, resolve_config, with_overrides
from spray_hil.errors import ConfigError
from spray_hil.hil_config import SOCKETCAND_DEFAULT_PORT, HilConfig, TransportConfig
from spray_hil.motor import coefficients

from conftest_paths import CONFIGS, ROOT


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
sections = st.dictionaries(st.sampled_from(["robot", "motor", "drive", "controller", "scenario", "physics", "seed", "hil", "bogus"]), yaml_trees, max_size=4)


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.text(max_size=200), sections.map(repr)))
def test_config_fuzz_gives_config_or_config_error(text: str) -> None:
    """Random YAML (and random trees of sections) never escape as anything but ConfigError."""
    try:
        parse_config(text, "fuzz.yaml")
    except ConfigError as exc:
        assert_one_line_errors(str(exc), "fuzz.yaml")


def assert_one_line_errors(message: str, source: str) -> None:
    """Each line a complete error naming its source; none of pydantic's own text."""
    for line in message.splitlines():
        assert line.startswith(source), line
    assert "pydantic.dev" not in message and "For further information" not in message
    assert "validation error" not in message and "\n " not in message


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "spray_hil.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=120)


# ------------------------------------------------------------- the hil section


def test_hil_section_is_typed_and_validated_with_the_rest(tmp_path: Path) -> None:
    cfg = resolve_config("asr")
    assert isinstance(cfg.hil, HilConfig)
    path = tmp_path / "typo.yaml"
    path.write_text("hil: {loop: {tyme_mode: lockstep}}\n")
    with pytest.raises(ConfigError) as exc:
        load_config_file(path)
    assert str(exc.value) == f"{path}: hil.loop.tyme_mode: unknown key (misspelt?)"


def test_sim_refuses_a_bad_hil_section_exactly_as_run(tmp_path: Path) -> None:
    """One validation path: the offline command does not skip the HIL section."""
    (tmp_path / "x.yaml").write_text("hil: {loop: {tyme_mode: x}}\n")
    sim = _cli("sim", "--config", "x.yaml", "--duration", "0.05", "--json", cwd=tmp_path)
    run = _cli("run", "--config", "x.yaml", "--duration", "0.05", "--no-log", cwd=tmp_path)
    expected = "x.yaml: hil.loop.tyme_mode: unknown key (misspelt?)"
    assert (sim.returncode, sim.stderr) == (2, f"spray-hil sim: error: {expected}\n")
    assert (run.returncode, run.stderr) == (2, f"spray-hil run: error: {expected}\n")
    assert sim.stdout == run.stdout == ""


def test_drive_supply_and_voltage_limit_are_derived(tmp_path: Path) -> None:
    paper = resolve_config("paper")  # 24 V supply, as asr (equal limits): the drives clamp at ±24 V
    assert paper.hil.protocol.voltage_limit_v == paper.hil.drive_logic.supply_voltage_v == 24.0
    high = with_overrides(paper, {"drive": {"supply_voltage_v": 48.0}, "controller": {"voltage_margin": 0.6}})
    assert high.hil.protocol.voltage_limit_v == high.hil.drive_logic.supply_voltage_v == 32.767
    # derived values follow an override instead of being frozen by the first validation
    low = with_overrides(high, {"drive": {"supply_voltage_v": 12.0}})
    assert low.hil.protocol.voltage_limit_v == low.hil.drive_logic.supply_voltage_v == 12.0
    given = with_overrides(low, {"hil": {"protocol": {"voltage_limit_v": 20.0}}})
    assert given.hil.protocol.voltage_limit_v == 20.0 and given.hil.drive_logic.supply_voltage_v == 12.0
    assert Config.model_validate(paper.model_dump(mode="json")) == paper  # a flight record's config reloads


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("hil: {protocol: {voltage_limit_v: 12}}", "hil.protocol.voltage_limit_v=12.0 is below what the controller may command"),
        ("hil: {drive_logic: {supply_voltage_v: 12}}", "hil.drive_logic.supply_voltage_v=12.0 differs from the drives' supply 24.0 V"),
        ("hil: {protocol: {counts_width_bits: 8}}", "hil.protocol.counts_width_bits=8 is too narrow"),
        ("hil: {transport: {port: 70000}}", "hil.transport.port: Input should be less than or equal to 65535 (got 70000)"),
        ("hil: {telemetry: {mode: client}}", "hil.telemetry: mode 'client' needs at least one connect endpoint"),
        ("hil: {transport: {host: 192.0.2.1}}", "hil.transport: sprayhub host '192.0.2.1' is not a loopback address"),
    ],
)
def test_hil_checks_name_the_field(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config_file(path)
    assert str(exc.value).startswith(f"{path}: {needle}")
    assert_one_line_errors(str(exc.value), str(path))


def test_config_check_uses_the_motor_models_no_load_speed() -> None:
    for name in ("asr", "paper"):
        motor = resolve_config(name).motor
        assert motor.no_load_speed_rad_s_per_v == pytest.approx(coefficients(motor).no_load_speed_per_volt, rel=1e-15)


def test_hub_port_default_is_defined_once() -> None:
    from spray_hil.virtual_bus.cli import DEFAULT_PORT

    assert TransportConfig().port == HilConfig().transport.port == DEFAULT_PORT == SOCKETCAND_DEFAULT_PORT
    sources = [p for d in ("spray_hil", "drivers", "virtual_bus", "configs") for p in (ROOT / d).rglob("*.py")]
    holders = [p.relative_to(ROOT).as_posix() for p in sources if str(SOCKETCAND_DEFAULT_PORT) in p.read_text()]
    assert holders == ["spray_hil/hil_config.py"]


def test_config_and_cli_parser_import_no_bus_telemetry_or_mcap_library() -> None:
    code = ("import sys, spray_hil.config, spray_hil.cli; spray_hil.cli.build_parser(); "
            "print(sorted(m for m in ('can', 'zenoh', 'mcap') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]"


# ---------------------------------------------------------------- empty files


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n# and another\n", "{}\n", "null\n", "~\n", "---\n"])
def test_an_empty_config_file_is_an_error(tmp_path: Path, text: str) -> None:
    path = tmp_path / "x.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        resolve_config(str(path))
    assert str(exc.value) == f"{path}: empty config file — name a built-in (asr, asr-cia402, paper) or give a full config"


def test_an_empty_config_file_fails_the_command(tmp_path: Path) -> None:
    (tmp_path / "x.yaml").write_text("# nothing yet\n")
    sim = _cli("sim", "--config", "x.yaml", "--json", cwd=tmp_path)
    assert sim.returncode == 2
    assert sim.stderr == "spray-hil sim: error: x.yaml: empty config file — name a built-in (asr, asr-cia402, paper) or give a full config\n"


# ------------------------------------------------------------ one-line errors


def test_several_wrong_fields_give_one_line_each(tmp_path: Path) -> None:
    path = tmp_path / "multi.yaml"
    path.write_text("motor: {resistance_ohm: -0.5}\nrobot: {tank: {capacity_l: 10, initial_l: 30}}\n"
                    "hil: {loop: {time_mode: x, spin_us: 'a very long string that goes on and on and on and on and on'}}\n")
    with pytest.raises(ConfigError) as exc:
        load_config_file(path)
    lines = str(exc.value).splitlines()
    assert_one_line_errors(str(exc.value), str(path))
    assert sorted(line.split(": ")[1] for line in lines) == [
        "hil.loop.spin_us", "hil.loop.time_mode", "motor.resistance_ohm", "robot.tank"]
    assert any(line.endswith("o…)") for line in lines), lines  # long inputs are cut


def test_command_line_overrides_name_the_option(tmp_path: Path) -> None:
    run = _cli("run", "--port", "70000", "--no-log", cwd=tmp_path)
    assert run.returncode == 2
    assert run.stderr == "spray-hil run: error: --port: 70000 is outside 0..65535\n"
    rate = _cli("drive-sim", "--rate", "1e6", cwd=tmp_path)
    assert rate.returncode == 2
    assert rate.stderr.splitlines() == ["spray-hil drive-sim: error: --rate: 1e6 is outside 1..10000"]


def test_override_errors_label_their_fields() -> None:
    with pytest.raises(ConfigError) as exc:
        with_overrides(Config(), {"controller": {"rate_hz": 5}}, "command line", {"controller.rate_hz": "--rate"})
    assert str(exc.value) == "command line: --rate: Input should be greater than or equal to 10 (got 5)"


def test_a_recorded_config_is_validated_with_the_same_messages() -> None:
    recorded = resolve_config("asr").model_dump(mode="json")
    assert config_from_dict(recorded, "run.mcap: recorded config") == resolve_config("asr")
    recorded["hil"]["loop"]["time_mode"] = "sometimes"
    with pytest.raises(ConfigError) as exc:
        config_from_dict(recorded, "run.mcap: recorded config")
    assert str(exc.value) == ("run.mcap: recorded config: hil.loop.time_mode: Input should be 'realtime' or "
                              "'lockstep' (got 'sometimes')")


def test_what_the_drive_is_commanded_in_matches_the_drive_family() -> None:
    cia = resolve_config("asr-cia402")
    assert cia.drive.command == "current" and resolve_config("asr").drive.command == "voltage"
    with pytest.raises(ConfigError, match="hil.loop.driver: cia402 commands the drives' current"):
        with_overrides(cia, {"drive": {"command": "voltage"}})
    with pytest.raises(ConfigError, match="drive.command: current needs a drive family that closes the current loop"):
        with_overrides(resolve_config("asr"), {"drive": {"command": "current"}})
    with pytest.raises(ConfigError, match=r"drive\.command"):
        with_overrides(cia, {"drive": {"command": "torque"}})
