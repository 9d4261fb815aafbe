"""``python -m nonrigid <command> ...`` == ``nonrigid <command> ...``."""

import sys

from nonrigid.cli import console_main

if __name__ == "__main__":
    sys.exit(console_main())
