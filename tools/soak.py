#!/usr/bin/env python3
"""Soak: a long real-time HIL run under realistic bus faults, then checks (:mod:`spray_hil.bench.soak`).

NOT part of ``make test``. ``python tools/soak.py --help`` for the options.
"""

from spray_hil.bench.soak import main

if __name__ == "__main__":
    raise SystemExit(main())
