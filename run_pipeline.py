#!/usr/bin/env python
"""Thin entry point: ``python run_pipeline.py <command> ...`` == ``nonrigid <command> ...``."""

import sys

from nonrigid.cli import console_main

if __name__ == "__main__":
    sys.exit(console_main())
