"""``python -m data_synth``: see ``python -m data_synth --help``."""

import sys

from ._cli import main

sys.exit(main())
