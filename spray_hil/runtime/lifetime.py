"""A rig's child process ends with the process that started it, however that one ends.

``spray-hil demo``, ``bench hil`` and the soak start the hub, the drives and the controller as
child processes (:mod:`spray_hil.runtime.rig`) and stop them on the way out. A parent killed
outright (SIGKILL, a CI job's timeout, an OOM kill) runs no cleanup: its children would serve on,
holding their ports and a core's share of CPU, until someone kills them. So the rig marks each
child's environment with its own pid, and the child's entry point calls
:func:`watch_parent_from_env`: on Linux the kernel then sends the child SIGTERM when the parent
dies (``prctl(PR_SET_PDEATHSIG)``), which every child handles as a clean stop. A parent already
gone by then ends the child at once. Elsewhere (no prctl) only that last check applies.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

#: the environment variable that carries the starting process's pid to the child
PARENT_ENV = "SPRAY_HIL_PARENT_PID"
_PR_SET_PDEATHSIG = 1


def parent_env() -> dict[str, str]:
    """What to add to a child's environment so that it ends with this process (:func:`watch_parent_from_env`)."""
    return {PARENT_ENV: str(os.getpid())}


def watch_parent_from_env() -> bool:
    """In a child started with :func:`parent_env`: be sent SIGTERM when the parent dies; if it is gone
    already, SIGTERM now. Returns whether the kernel watches (False: not a rig's child, or no prctl).

    The variable is taken out of the environment: this process's own children have their own watch.
    """
    value = os.environ.pop(PARENT_ENV, "")
    if not value.isdigit():
        return False
    watched = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            watched = libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) == 0
        except (OSError, AttributeError):
            watched = False
    if os.getppid() != int(value):  # died before the watch was set: the kernel will not tell
        os.kill(os.getpid(), signal.SIGTERM)
    return watched
