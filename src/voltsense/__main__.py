"""``python -m voltsense``: the same as the ``voltsense`` console script."""

import sys

from voltsense.cli.main import main

sys.exit(main())
