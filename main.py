#!/usr/bin/env python
"""NJF Viewer's one entry point: ``python main.py`` opens the viewer; ``python main.py --help`` lists the commands."""
import signal
import sys


def _load():
    """Import the commands with Ctrl+C and SIGTERM held until the imports end, and act on them then.

    trimesh imports networkx inside ``try: ... except BaseException``, which ate a Ctrl+C arriving then (the
    command ran on to the end, status 0), and SIGTERM's default ended the process there without a word. A signal
    whose handler is not the default (ignored, in a background job) is left as it is.
    """
    held, defaults = [], {}
    for sig, default in ((signal.SIGINT, signal.default_int_handler), (signal.SIGTERM, signal.SIG_DFL)):
        if signal.getsignal(sig) is default:
            defaults[sig] = default
            signal.signal(sig, lambda signum, frame: held.append(signum))
    try:
        from app import render, shaders
        from app.cli import add_parser, run_default
        from njf.cli import main
    finally:  # a signal held wins over an import that failed meanwhile
        for sig, default in defaults.items():
            signal.signal(sig, default)
        if signal.SIGTERM in held:
            print("terminated", file=sys.stderr)
            sys.exit(128 + signal.SIGTERM)
        if held:
            raise KeyboardInterrupt
    return lambda: main(extra=(add_parser, render.add_parser, shaders.add_parser), default=run_default)


if __name__ == "__main__":
    try:
        sys.exit(_load()())
    except KeyboardInterrupt:  # Ctrl+C before a command runs (torch takes a second or two to import): no traceback
        print("interrupted", file=sys.stderr)
        sys.exit(130)
