"""``python -m pcc``: the same as the ``pcc`` console script."""

import sys

from pcc.cli import main

sys.exit(main())
