"""The command line: bounded numeric arguments with one-line errors, the parser's imports, the entry points."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest
from hypothesis import given
from hypothesis import strategies as st

from spray_hil.cli import build_parser, main
from spray_hil.cli.common import PORT, DURATION_S, SEED, Bounded


@pytest.mark.parametrize(("argv", "line"), [
    (["run", "--port", "70000"], "spray-hil run: error: --port: 70000 is outside 0..65535"),
    (["drive-sim", "--port", "-1"], "spray-hil drive-sim: error: --port: -1 is outside 0..65535"),
    (["sim", "--duration", "1e9"], "spray-hil sim: error: --duration: 1e9 is outside (0, 3600]"),
    (["sim", "--duration", "nan"], "spray-hil sim: error: --duration: nan is outside (0, 3600]"),
    (["run", "--duration", "-1"], "spray-hil run: error: --duration: -1 is outside 0..604800"),
    (["run", "--duration", "1e6"], "spray-hil run: error: --duration: 1e6 is outside 0..604800"),
    (["demo", "--duration", "0"], "spray-hil demo: error: --duration: 0 is outside (0, 604800]"),
    (["sim", "--seed", "4294967296"], "spray-hil sim: error: --seed: 4294967296 is outside 0..4294967295"),
    (["analyze", "--rate", "0.5"], "spray-hil analyze: error: --rate: 0.5 is outside 1..10000"),
    (["run", "--telemetry-port", "x"], "spray-hil run: error: --telemetry-port: expected an integer, got 'x'"),
    (["bench", "hil", "--duration", "-3"], "spray-hil bench: error: --duration: -3 is outside (0, 3600]"),
])
def test_a_value_outside_its_range_is_one_line_naming_the_option(argv: list[str], line: str,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.splitlines() == [line]


def test_telemetry_keeps_its_own_exit_status_for_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["telemetry", "--count", "0"])
    assert exit_.value.code == 1
    assert capsys.readouterr().err.splitlines() == ["spray-hil telemetry: error: --count: 0 is outside 1..1000000000"]


def test_every_numeric_argument_documents_its_range() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    checked = 0
    for name, p in sub.choices.items():
        for action in p._actions:
            if isinstance(action.type, Bounded):
                assert f"range {action.type.range_text}" in (action.help or ""), (name, action.dest)
                checked += 1
            else:  # nothing numeric left unbounded
                assert action.type not in (int, float), (name, action.dest)
    assert checked >= 15


def test_a_value_inside_the_range_is_accepted() -> None:
    args = build_parser().parse_args(["run", "--port", "65535", "--duration", "3600", "--seed", "0"])
    assert (args.port, args.duration, args.seed) == (65535, 3600.0, 0)


def test_run_duration_zero_or_omitted_means_until_stopped() -> None:
    parser = build_parser()
    assert parser.parse_args(["run"]).duration == 0.0
    assert parser.parse_args(["run", "--duration", "0"]).duration == 0.0
    assert parser.parse_args(["run", "--duration", "28800"]).duration == 28800.0  # a shift
    assert "until SIGINT/SIGTERM" in next(a.help for a in parser._subparsers._group_actions[0].choices["run"]._actions
                                           if a.dest == "duration")


@given(st.integers())
def test_bounded_integer_accepts_exactly_its_range(value: int) -> None:
    if 0 <= value <= 65535:
        assert PORT(str(value)) == value
    else:
        with pytest.raises(argparse.ArgumentTypeError, match="is outside 0..65535"):
            PORT(str(value))


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_bounded_float_with_an_open_lower_end(value: float) -> None:
    if 0 < value <= 3600:
        assert DURATION_S(repr(value)) == value
    else:
        with pytest.raises(argparse.ArgumentTypeError):
            DURATION_S(repr(value))


def test_seed_is_an_integer() -> None:
    with pytest.raises(argparse.ArgumentTypeError, match="expected an integer"):
        SEED("1.5")


def test_module_entry_point_runs_in_a_child() -> None:
    """``python -m spray_hil.cli`` (how the rig starts children); building the parser loads neither python-can nor zenoh."""
    code = ("import sys, runpy; sys.argv = ['spray-hil', 'sim', '--help']\n"
            "try:\n    runpy.run_module('spray_hil.cli', run_name='__main__')\n"
            "except SystemExit as e:\n    assert e.code == 0, e.code\n"
            "print(sorted(m for m in ('can', 'zenoh') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "--duration S" in out.stdout and out.stdout.strip().splitlines()[-1] == "[]"


@pytest.mark.parametrize(("argv", "line"), [
    (["drive-sim", "--host-bus", "--reconnect"],
     "spray-hil drive-sim: error: drive-sim: --reconnect makes no sense with --host-bus (the bus lives in this process)"),
    (["drive-sim", "--emulate-bitrate"],
     "spray-hil drive-sim: error: drive-sim: --emulate-bitrate and --tcp-only are settings of the bus: give them with --host-bus or to the hub"),
    (["demo", "--layout", "attached", "--config", "asr-cia402"],
     "spray-hil demo: error: rig layout 'attached' is not available for the cia402 drive family: use 'separate'"),
])
def test_a_layout_that_cannot_be_is_refused_in_one_line(argv: list[str], line: str,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    assert capsys.readouterr().err.splitlines() == [line]
