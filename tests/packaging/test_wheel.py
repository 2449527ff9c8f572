"""The wheel a user installs: its contents, and the commands run from an empty directory.

Builds the wheel with pip (as `pip install .` would), installs it into a fresh venv with its
dependencies from the package index, and runs the commands a new user runs first — from a
directory that holds nothing of the checkout, so nothing can be found relative to it.
"""

from __future__ import annotations

import json
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.slow, pytest.mark.processes]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(out), str(REPO)],
                   check=True, capture_output=True, text=True, timeout=600)
    (whl,) = out.glob("spray_hil-*.whl")
    return whl


@pytest.fixture(scope="module")
def installed(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    env_dir = tmp_path_factory.mktemp("venv")
    venv.create(env_dir, with_pip=True)
    subprocess.run([str(env_dir / "bin" / "python"), "-m", "pip", "install", "--quiet", str(wheel)],
                   check=True, capture_output=True, text=True, timeout=900)
    return env_dir / "bin"


def test_wheel_installs_nothing_generic_at_top_level(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"spray_hil", wheel.name.split("-")[0] + "-" + wheel.name.split("-")[1] + ".dist-info"}
    for needed in ("spray_hil/configs/asr.yaml", "spray_hil/configs/paper.yaml",
                   "spray_hil/configs/faults/realistic.yaml", "spray_hil/configs/zenoh/controller.json5",
                   "spray_hil/spray_drive.dbc", "spray_hil/schemas/loop_state.schema.json",
                   "spray_hil/drivers/can_drive.py", "spray_hil/virtual_bus/drive_sim.py",
                   "spray_hil/py.typed", "spray_hil/drivers/py.typed", "spray_hil/virtual_bus/py.typed"):
        assert needed in names, needed
    assert not any(n.startswith(("tests/", "tools/")) for n in names)
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry_points).decode()
    assert "spray-hil = spray_hil.cli:main" in text
    assert "[spray_hil.drivers]" in text and "spray_hil.drivers.can_drive:CanDrivePair" in text


def test_installed_commands_run_from_an_empty_directory(installed: Path, tmp_path: Path) -> None:
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    sim = subprocess.run([str(installed / "spray-hil"), "sim", "--config", "paper", "--scenario", "straight",
                          "--duration", "1", "--json"], cwd=cwd, capture_output=True, text=True, timeout=300)
    assert sim.returncode == 0, sim.stderr
    metrics = json.loads(sim.stdout.strip().splitlines()[-1])
    assert metrics  # a metrics object, not an error line
    demo = subprocess.run([str(installed / "spray-hil"), "demo", "--json", "--faults", "realistic",
                           "--out", str(cwd / "out")], cwd=cwd, capture_output=True, text=True, timeout=600)
    assert demo.returncode == 0, demo.stderr[-2000:]
    assert list((cwd / "out").glob("*.mcap")), "the demo writes its flight record"
    # the drive family registered by entry point resolves in the installed package
    probe = subprocess.run([str(installed / "python"), "-c",
                            "from spray_hil.drivers.registry import get_driver_class; print(get_driver_class('can').__name__)"],
                           cwd=cwd, capture_output=True, text=True, timeout=60)
    assert probe.returncode == 0 and probe.stdout.strip() == "CanDrivePair", probe.stderr
