"""The library's commands; ``main.py`` adds the viewer's (``view``, and a bare ``python main.py``).

Every failure the user can cause (a bad mesh, a wrong model file, a bad
option, a full disk or a read-only folder) ends as one line on stderr and exit
status 2, never a traceback; an interrupt (Ctrl+C, SIGINT) ends with
``interrupted`` and status 130, SIGTERM (``kill``, a cluster scheduler's time limit)
with ``terminated`` and status 143, leaving every file written so far complete and
no temporary file behind.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import re
import signal
import sys
import time

from .errors import NJFError, OptionsError
from .factorization import BACKENDS
from .options import shorten_numbers


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Help that ends with ``(default: X)`` where there is a default to state: not for required
    options, flags, unset options (``None``) or help that already names its default."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.required or action.default is None or action.default is False or action.default == argparse.SUPPRESS \
                or "default" in text:
            return text
        return f"{text} (default: %(default)s)"


def _cmd_check(args) -> int:
    from .errors import MeshError
    from .mesh import load_checked

    V, F, report, repair = load_checked(args.mesh, repair=args.repair, repair_option="--repair")
    if repair is not None and repair.changed:  # the report is of the repaired mesh: said after the repair, as such
        say(f"{args.mesh}: {repair.message()}")
        report = dataclasses.replace(report, name=f"{report.name} after the repair")
    say(report.summary())
    if args.out:
        from .shapes import save_mesh

        try:
            UV = _texture_coordinates(args.mesh, F, len(V), repair)
        except MeshError as err:  # vt lines that do not describe the faces: the mesh is still written
            say(f"note: {err}; {args.out} is written without texture coordinates", file=sys.stderr)
            UV = None
        if UV is not None and args.out.lower().endswith(".ply"):
            say(f"note: {args.out}: PLY holds no texture coordinates, so those of {args.mesh} are not written "
                "(write .obj to keep them)", file=sys.stderr)
            UV = None
        save_mesh(args.out, V, F, UV)
        say(f"wrote {args.out}" + (" (with the texture coordinates)" if UV is not None else ""))
    return 0


def _texture_coordinates(path: str, F, n: int, repair):
    """The texture coordinates of an OBJ file with ``vt`` lines, on the faces ``F`` over ``n`` vertices it was
    loaded (and repaired) as, in the form :func:`njf.shapes.save_mesh` takes: per vertex where each vertex's
    corners agree exactly, else per corner; ``None`` for other formats and OBJ files without ``vt`` lines.

    Raises
    ------
    MeshError
        From :func:`njf.uvmap.read_uv`: ``vt`` lines that the faces do not use, or use wrongly.
    """
    import numpy as np

    from .uvmap import read_uv

    uv = read_uv(path, missing_ok=True) if path.lower().endswith(".obj") else None
    if uv is None:
        return None
    if repair is not None:
        uv = uv.faces(repair.face_map, F, n)
    return uv.vertices if uv.vertices is not None and np.array_equal(uv.vertices[F], uv.corners) else uv.corners


def _cmd_prepare(args) -> int:
    from .features import FeatureOptions
    from .mesh import counted, load_checked
    from .preprocess import prepare

    V, F, report, repair = load_checked(args.mesh, repair=args.repair, repair_option="--repair")
    if repair is not None and repair.changed:
        say(f"{args.mesh}: {repair.message()}")
    t = time.perf_counter()
    mesh = prepare(V, F, FeatureOptions(wks_dim=args.wks_dim, n_eigen=args.n_eigen), backend=args.backend,
                   progress=lambda stage: print(f"  {stage}...", flush=True))
    stages = ", ".join(f"{k} {1000 * v:.0f} ms" for k, v in mesh.timings.items())
    components = counted(mesh.ops.n_components, "vertex-connected component")
    say(f"{args.mesh}: {len(V)} vertices, {len(F)} faces, {components}; "
        f"{'cache hit' if mesh.cache_hit else 'computed' if mesh.cache_error else 'computed and cached'} ({stages}; "
        f"total {1000 * (time.perf_counter() - t):.0f} ms, backend {mesh.solver.backend})")
    if mesh.cache_note:
        say(f"note: {mesh.cache_note}", file=sys.stderr)
    return 0


def _cmd_bench(args) -> int:
    from . import bench
    from .runtime import set_threads

    set_threads(args.threads)
    if not 1 <= args.repeat <= bench.MAX_REPEAT:
        raise OptionsError(f"bench: --repeat must be 1 to {bench.MAX_REPEAT:,}, got {args.repeat}")
    if args.soak is not None and not 0 < args.soak <= bench.MAX_SOAK:
        raise OptionsError(f"bench: --soak must be more than 0 and at most {bench.MAX_SOAK:,} seconds (a week), "
                           f"got {args.soak}")
    low, high = bench.SIZE_RANGE
    for size in args.sizes or ():
        if not low <= size <= high:
            raise OptionsError(f"bench: --sizes must be triangle counts from {low:,} to {high:,}, got {size}")
    if args.json:  # before minutes of timing, not after
        from .atomic import check_destination

        check_destination(args.json)
    if args.soak:
        record = bench.soak(args.soak, args.sizes[0] if args.sizes else 20_000, compile_modes=not args.no_compile)
    elif args.memory:
        record = bench.run_memory(tuple(args.sizes) if args.sizes else bench.MEMORY_SIZES)
    else:
        sizes = tuple(args.sizes) if args.sizes else (bench.SIZES[:3] if args.quick else bench.SIZES)
        bench.run(sizes, wks=not args.no_wks, compile_modes=not args.no_compile, repeat=args.repeat,
                  json_path=args.json)
        return 0
    if args.json:
        from .atomic import write_bytes_atomic

        write_bytes_atomic(args.json, json.dumps(record, indent=1).encode())
    return 0


class OneLineParser(argparse.ArgumentParser):
    """argparse's parser, whose usage errors are one line like every other error (argparse prints its usage
    block first, four lines for ``prepare --wks-dim abc``); its subcommands' parsers are of this class too."""

    def error(self, message):
        self.exit(2, _printable(f"error: {self.prog}: {' '.join(message.split())}; see python {self.prog} --help") + "\n")


def build_parser(extra=()) -> argparse.ArgumentParser:
    """The command line; ``extra`` holds ``add_parser(subparsers)`` functions of other layers (the viewer)."""
    p = OneLineParser(prog="main.py", description="NJF Viewer: Neural Jacobian Fields, fast, with a viewer.")
    sub = p.add_subparsers(dest="command", metavar="command")

    c = sub.add_parser("check", help="validate a mesh file and report every problem with counts")
    c.add_argument("mesh")
    c.add_argument("--repair", action="store_true",
                   help="drop unreferenced vertices and degenerate/duplicate faces, and report what changed")
    c.add_argument("--out", help="write the (repaired) mesh here")
    c.set_defaults(func=_cmd_check)

    r = sub.add_parser("prepare", help="preprocess a mesh (operators, WKS, factorization) into the on-disk cache")
    r.add_argument("mesh")
    r.add_argument("--repair", action="store_true")
    r.add_argument("--wks-dim", type=int, default=50)
    r.add_argument("--n-eigen", type=int, default=64)
    r.add_argument("--backend", default="auto", choices=["auto", *BACKENDS])
    r.set_defaults(func=_cmd_prepare)

    b = sub.add_parser("bench", help="time factorization, solves, MLP and whole frames vs libigl ARAP")
    b.add_argument("--sizes", type=int, nargs="+", help="target triangle counts (default 5K 20K 100K 400K)")
    b.add_argument("--quick", action="store_true", help="skip the 400K-triangle mesh")
    b.add_argument("--no-compile", action="store_true", help="skip the torch.compile'd MLP variants")
    b.add_argument("--no-wks", action="store_true", help="skip the WKS eigen-solve (timing only)")
    b.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's choice)")
    b.add_argument("--repeat", type=int, default=10)
    b.add_argument("--json", help="also write the records as JSON here")
    b.add_argument("--memory", action="store_true",
                   help="peak memory of preprocessing and the live path instead (default sizes 100K and 1M)")
    b.add_argument("--soak", type=float, metavar="SECONDS",
                   help="drive the live path this long (first --sizes, default 20K) and report memory over time")
    b.set_defaults(func=_cmd_bench)

    from .datagen import add_parser as add_generate
    from .evaluate import add_parser as add_evaluate
    from .train import add_parser as add_train

    add_generate(sub)
    add_train(sub)
    add_evaluate(sub)
    for add in extra:
        add(sub)
    return p


def _parsers(parser: argparse.ArgumentParser, args: argparse.Namespace) -> list[argparse.ArgumentParser]:
    """The parsers that took the command ``args`` ran, outermost first (``main.py``, ``generate``, ``uv``)."""
    chain = []
    while parser is not None:
        chain.append(parser)
        sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
        word = getattr(args, sub.dest, None) if sub is not None else None
        parser = sub.choices.get(word) if word else None
    return chain


def _command(parser: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[str, list[argparse.Action]]:
    """The words of the command ``args`` ran (``"generate uv"``) and the actions of the parsers that took them."""
    chain = _parsers(parser, args)
    actions = [a for p in chain for a in p._actions if not isinstance(a, argparse._SubParsersAction)]
    return " ".join(p.prog.split()[-1] for p in chain[1:]), actions


def _refuse_empty_strings(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """An empty (or blank) argument is a mistake, usually an unset shell variable: ``--out "$DIR"``.

    Left alone, ``Path("")`` is the current folder: ``generate --out ''`` wrote its samples there
    and ``train --data ''`` trained on whatever it found.
    """
    command, actions = _command(parser, args)
    for action in actions:
        value = getattr(args, action.dest, None)
        if isinstance(value, str) and not value.strip():
            name = action.option_strings[-1] if action.option_strings else action.dest
            raise OptionsError(f"{command}: {name} is empty")


def _in_flags(message: str, parser: argparse.ArgumentParser, args: argparse.Namespace) -> str:
    """An option error in the words of the command line: fields as the flags that set them.

    The option classes name their fields (``wks_dim must be ...``, ``UvOptions: need 0 < min_radius``,
    ``option 'hidden' must be``), which is right for the library; a command's user typed ``--wks-dim``.
    Replaced: ``option 'name'``, names with an underscore, and a bare flag's name that opens a clause
    ``NAME must`` (``generate: count must be ...``); a bare ``data`` elsewhere may be an English word, a
    quoted ``'seed'`` a handle's name.
    """
    command, actions = _command(parser, args)
    # The first long flag: a boolean option's is the one that sets it (``--compile``, not ``--no-compile``).
    flags = {a.dest: long[0] for a in actions if (long := [o for o in a.option_strings if o[:2] == "--"])}
    message = re.sub(r"^[A-Z]\w*Options: ", f"{command}: ", message)
    message = re.sub(r"option '(\w+)'", lambda m: f"option {flags[m[1]]}" if m[1] in flags else m[0], message)
    message = re.sub(r"(?:^|(?<=: ))([a-z]\w*)(?= must\b)", lambda m: flags.get(m[1], m[1]), message)
    return re.sub(r"\b[a-z]\w*_\w+\b", lambda m: flags.get(m[0], m[0]), message)


def _printable(text: str) -> str:
    """``text`` with control characters escaped (``\\n``, ``\\x1b``): a file named ``a<newline>b.obj`` made
    the one-line error two lines, and escape sequences in a name recoloured the terminal; and numbers of
    :data:`njf.options.LONG_NUMBER` digits or more shortened to their first digits and their length."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in shorten_numbers(text))


def say(text: str, file=None) -> None:
    """Print ``text`` as one line, through :func:`_printable`, to ``file`` (default: standard output).

    For every line a command prints that may hold a user's text (file names, handle names, numbers
    computed from their input): a summary, a ``wrote`` line, a ``note:`` or an ``error:``.
    """
    print(_printable(text), file=sys.stdout if file is None else file)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl+C so that the files being written are finished or removed.

    Python's default for SIGTERM ends the process at once: nothing is corrupted (every file is
    written atomically) but the temporary file of a write in progress stays behind.
    """


@contextlib.contextmanager
def terminate_as_interrupt():
    """Raise :class:`Terminated` on SIGTERM while the block runs (main thread, default handler only): a command,
    or a worker process of :mod:`njf.parallel`; SIGTERM's default is back at the end."""
    def terminate(signum, frame):
        raise Terminated

    if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        yield  # someone else's handler (a test runner, an embedding program) stays
        return
    try:
        signal.signal(signal.SIGTERM, terminate)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def main(argv=None, extra=(), default=None) -> int:
    """Run one command; with none, run ``default()`` (the viewer, from ``main.py``) or print the help."""
    try:
        # From the parsers' imports (torch, a second or two) to the command's end: a SIGTERM while the parsers
        # were built ended the process without a word (status -15).
        with terminate_as_interrupt():
            return _main(argv, extra, default)
    except Terminated:
        print("terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def _main(argv, extra, default) -> int:
    """:func:`main` less its signals: parse, run, and say a failure in one line."""
    parser = build_parser(extra)
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # said by the command's own parser: argparse's top-level one pointed at `python main.py --help`
        _parsers(parser, args)[-1].error(f"unrecognized arguments: {' '.join(unknown)}")
    if not getattr(args, "func", None) and default is None:
        parser.print_help()
        return 0
    try:
        _refuse_empty_strings(parser, args)
        return args.func(args) if getattr(args, "func", None) else default()
    except OptionsError as e:
        say(f"error: {_in_flags(str(e), parser, args)}", file=sys.stderr)
        return 2
    except NJFError as e:
        say(f"error: {e}", file=sys.stderr)
        return 2
    except MemoryError:
        print("error: out of memory", file=sys.stderr)
        return 2
    except OSError as e:  # a file or folder the OS refuses (permissions, a full disk): it names the file
        where = f"{e.filename}: " if e.filename else ""
        say(f"error: {where}{e.strerror or ' '.join(str(e).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
