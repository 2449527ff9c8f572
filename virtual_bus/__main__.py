"""``python -m spray_hil.virtual_bus ARGS``: the socketcand hub (:mod:`spray_hil.virtual_bus.cli`)."""

import sys

from spray_hil.runtime.lifetime import watch_parent_from_env
from spray_hil.virtual_bus.cli import main

watch_parent_from_env()  # a rig's child ends with the rig
sys.exit(main())
