"""``python -m spray_hil.virtual_bus ARGS``: the socketcand hub (:mod:`spray_hil.virtual_bus.cli`)."""

import sys

from spray_hil.virtual_bus.cli import main

sys.exit(main())
