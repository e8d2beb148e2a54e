"""``python -m sitl`` = ``gcs-sitl``."""

import sys

from sitl.cli import main

sys.exit(main())
