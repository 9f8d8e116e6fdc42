#!/usr/bin/env python
"""NJF Viewer's one entry point: ``python main.py`` opens the viewer; ``python main.py --help`` lists the commands."""
import sys

if __name__ == "__main__":
    try:
        from app import render, shaders
        from app.cli import add_parser, run_default
        from njf.cli import main

        sys.exit(main(extra=(add_parser, render.add_parser, shaders.add_parser), default=run_default))
    except KeyboardInterrupt:  # Ctrl+C before a command runs (torch takes a second or two to import): no traceback
        print("interrupted", file=sys.stderr)
        sys.exit(130)
