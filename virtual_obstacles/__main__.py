"""``python -m virtual_obstacles`` is ``gcs-obstacles``."""

import sys

from virtual_obstacles.cli import main

sys.exit(main())
