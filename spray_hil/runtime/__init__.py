"""Process-level I/O of spray-hil: control loop, telemetry, recording, CLI glue.

Unlike the pure top-level modules, everything here may touch sockets, files,
threads and clocks. Import the submodules directly (``spray_hil.runtime.telemetry``,
``spray_hil.runtime.recorder``, ``spray_hil.runtime.logread``); this package
imports nothing eagerly so that a CLI pays only for what it uses.
"""
