"""python -m metaadapt.gym: the metaadapt-gym command (cli.py)."""

import sys

from metaadapt.gym.cli import main

sys.exit(main())
