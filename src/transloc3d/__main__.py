"""``python -m transloc3d ...`` (what ``torchrun -m transloc3d train ...`` runs): the CLI."""

import sys

from transloc3d.cli import main

sys.exit(main())
