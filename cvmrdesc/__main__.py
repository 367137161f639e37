"""``python -m cvmrdesc``: the same commands as the ``cvmrdesc`` console script."""

import sys

from cvmrdesc.cli import main

sys.exit(main())
