"""``python -m nonrigid <command> ...`` == ``nonrigid <command> ...``."""

import sys

from nonrigid.cli import main

if __name__ == "__main__":
    sys.exit(main())
