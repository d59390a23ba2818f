"""`python -m rig.cli`: what `rig` runs."""

import sys

from rig.cli import main

sys.exit(main())
