"""``python -m mavguide`` = the ``mavguide`` console script."""

import sys

from mavguide.app.cli import main

sys.exit(main())
