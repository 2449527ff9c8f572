"""Run-time services of spray-hil: control loop, supervisor, telemetry, recording, the flight-record reader, the rig.

Unlike the pure top-level modules, everything here may touch sockets, files,
threads and clocks. Import the submodules directly (``spray_hil.runtime.telemetry``,
``spray_hil.runtime.recorder``, ``spray_hil.runtime.logread``, ``spray_hil.runtime.rig``); this package
imports nothing eagerly so that a CLI pays only for what it uses.
"""
