"""Benchmarks and the soak: measurements of the simulator, the HIL loop and telemetry, not run-time services.

They measure and report; nothing here asserts time. ``spray-hil bench sim|hil|telemetry``
runs the first three, ``tools/soak.py`` the soak (:mod:`spray_hil.bench.soak`).
"""
