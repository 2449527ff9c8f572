"""``--foxglove [PORT]`` on run and demo, and the demo's viewer hint with its exact endpoint."""

from __future__ import annotations

import argparse

import pytest

from spray_hil.cli import build_parser
from spray_hil.cli.hil import FOXGLOVE_DEFAULT_PORT, _foxglove_settings, _viewer_hint
from spray_hil.config import resolve_config


@pytest.mark.parametrize("command", ["run", "demo"])
def test_foxglove_flag_is_optional_with_a_default_port(command: str) -> None:
    parser = build_parser()
    assert parser.parse_args([command]).foxglove is None
    assert parser.parse_args([command, "--foxglove"]).foxglove == FOXGLOVE_DEFAULT_PORT
    args = parser.parse_args([command, "--foxglove", "9000"])
    assert (args.foxglove, args.foxglove_host) == (9000, "127.0.0.1")


def test_foxglove_port_out_of_range_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        build_parser().parse_args(["run", "--foxglove", "70000"])
    assert info.value.code == 2
    assert "--foxglove: 70000 is outside 0..65535" in capsys.readouterr().err


def test_foxglove_settings_follow_the_flags() -> None:
    pytest.importorskip("pydantic")
    args = build_parser().parse_args(["run", "--foxglove", "9001", "--foxglove-host", "127.0.0.2"])
    settings = _foxglove_settings(args)
    assert (settings.host, settings.port, settings.rate_hz) == ("127.0.0.2", 9001, 50.0)
    assert _foxglove_settings(build_parser().parse_args(["run"])) is None


def test_demo_hint_names_the_exact_viewer_command() -> None:
    cfg = resolve_config(None)
    demo = build_parser().parse_args(["demo"])
    assert _viewer_hint(cfg, demo) == ("watch live with: spray-hil telemetry --robot asr-01 "
                                       "--connect tcp/127.0.0.1:7447")
    demo = build_parser().parse_args(["demo", "--telemetry-port", "17447", "--foxglove"])
    hint = _viewer_hint(cfg, demo)
    assert "spray-hil telemetry --robot asr-01 --connect tcp/127.0.0.1:17447" in hint
    assert "ws://127.0.0.1:8765" in hint and "configs/foxglove/spray-hil.json" in hint
    off = cfg.model_copy(update={"hil": cfg.hil.model_copy(update={
        "telemetry": cfg.hil.telemetry.model_copy(update={"enabled": False})})})
    assert "telemetry is off" in _viewer_hint(off, argparse.Namespace(telemetry_port=None, foxglove=None))
