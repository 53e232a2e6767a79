"""`python -m transloc3d.cli`: the command line."""

import sys

from transloc3d.cli import main

sys.exit(main())
