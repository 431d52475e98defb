"""``python -m experiments.robustness``."""

import sys

from experiments.robustness.cli import main

sys.exit(main())
