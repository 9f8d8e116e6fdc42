#!/usr/bin/env python
"""NJF Viewer's one entry point: ``python main.py`` opens the viewer; ``python main.py --help`` lists the commands."""
import sys

from app import render, shaders
from app.cli import add_parser, run_default
from njf.cli import main

if __name__ == "__main__":
    sys.exit(main(extra=(add_parser, render.add_parser, shaders.add_parser), default=run_default))
