"""``--foxglove [PORT]`` on run and demo, the demo's viewer hint with its exact endpoint, and its telemetry port
when another demo holds the config's."""

from __future__ import annotations

import argparse
import socket

import pytest

from spray_hil.cli import build_parser
from spray_hil.cli.hil import FOXGLOVE_DEFAULT_PORT, _demo_telemetry_port, _foxglove_settings, _viewer_hint
from spray_hil.config import Config, resolve_config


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


def _listening_on(cfg: Config, endpoint: str) -> Config:
    return cfg.model_copy(update={"hil": cfg.hil.model_copy(update={
        "telemetry": cfg.hil.telemetry.model_copy(update={"listen": (endpoint,)})})})


def test_a_second_demo_takes_a_free_telemetry_port_when_its_configs_is_taken() -> None:
    """Two demos at once: the second's telemetry would fail to listen on the config's port (the
    first holds it); it takes a free one instead, and its hint names that one."""
    base = resolve_config(None)
    with socket.socket() as first:  # the first demo's listener
        first.bind(("127.0.0.1", 0))
        first.listen()
        taken = first.getsockname()[1]
        cfg = _listening_on(base, f"tcp/127.0.0.1:{taken}")
        demo = build_parser().parse_args(["demo"])
        port = _demo_telemetry_port(cfg, demo)
        assert port is not None and port != taken
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", port))  # free
        # a port the user chose is theirs to choose; other endpoints are left to Zenoh
        assert _demo_telemetry_port(cfg, build_parser().parse_args(["demo", "--telemetry-port", str(taken)])) is None
        assert _demo_telemetry_port(_listening_on(base, f"tls/127.0.0.1:{taken}"), demo) is None
    assert _demo_telemetry_port(cfg, demo) is None  # free again: the config's own port
