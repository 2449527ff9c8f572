"""``python -m spray_hil.cli``: the rig starts its children this way (same interpreter, same install)."""

import sys

from spray_hil.cli import main

sys.exit(main())
