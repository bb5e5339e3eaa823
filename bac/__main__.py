"""``python -m bac ...`` (see bac.cli)."""

import sys

from bac.cli import main

if __name__ == "__main__":
    sys.exit(main())
