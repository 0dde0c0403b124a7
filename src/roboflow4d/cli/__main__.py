"""``python -m roboflow4d.cli``."""

import sys

from roboflow4d.cli import main

sys.exit(main())
