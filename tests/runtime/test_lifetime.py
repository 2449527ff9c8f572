"""A rig's child ends with the process that started it: SIGKILL of the parent, or a parent gone before the watch."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from spray_hil.runtime.lifetime import PARENT_ENV, watch_parent_from_env

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")

# a parent that starts one rig child (which arms the watch, as the rig's entry points do) and waits
PARENT = textwrap.dedent("""
    import sys, time
    from spray_hil.runtime.rig import Child
    child = Child([sys.executable, "-c", "import time; from spray_hil.runtime.lifetime import watch_parent_from_env; "
                   "print('watched', watch_parent_from_env(), flush=True); time.sleep(120)"], ready="watched")
    print(child.pid, child.ready_line, flush=True)
    time.sleep(120)
""")


def _alive(pid: int) -> bool:
    """Running (a zombie nobody reaps counts as ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


@linux_only
def test_a_child_ends_when_its_parent_is_killed_outright() -> None:
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None
        pid_text, *ready = parent.stdout.readline().split()
        child = int(pid_text)
        assert ready == ["watched", "True"]  # the kernel watches
        assert _alive(child)
        parent.send_signal(signal.SIGKILL)  # no cleanup runs in the parent
        parent.wait(10)
        deadline = time.monotonic() + 10
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(child), "the child outlived its killed parent"
    finally:
        parent.kill()
        parent.wait(10)


def test_a_child_whose_parent_is_already_gone_ends_at_once() -> None:
    # pid 1 is never this test's pid: the "parent" the variable names is not the child's parent
    code = "from spray_hil.runtime.lifetime import watch_parent_from_env; import time; watch_parent_from_env(); time.sleep(30)"
    proc = subprocess.run([sys.executable, "-c", code], env={**os.environ, PARENT_ENV: "1"}, timeout=30)
    assert proc.returncode == -signal.SIGTERM


def test_not_a_rig_child_nothing_is_armed(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PARENT_ENV, raising=False)
    assert watch_parent_from_env() is False
    monkeypatch.setenv(PARENT_ENV, "not-a-pid")
    assert watch_parent_from_env() is False
    assert PARENT_ENV not in os.environ  # taken out: this process's own children have their own watch
