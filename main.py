#!/usr/bin/env python
"""NJF Viewer's one entry point: ``python main.py --help`` lists the commands."""
import sys

from njf.cli import main

if __name__ == "__main__":
    sys.exit(main())
