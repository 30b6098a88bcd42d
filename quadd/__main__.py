"""``python -m quadd`` = the ``quadd`` command."""

import sys

from quadd.cli import main

sys.exit(main())
