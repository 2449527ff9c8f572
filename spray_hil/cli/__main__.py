"""``python -m spray_hil.cli``: the rig starts its children this way (same interpreter, same install)."""

import sys

from spray_hil.cli import main
from spray_hil.runtime.lifetime import watch_parent_from_env

watch_parent_from_env()  # a rig's child ends with the rig
sys.exit(main())
