"""The ``view`` command: ``python main.py view [--mesh FILE] [--model FILE] [--resolution R] ...``.

``add_parser`` registers it on the project's command line (:mod:`njf.cli`);
``run_default`` is what a bare ``python main.py`` and a bare ``view`` open: the default
scene (the ``critter-arap`` preset; the critter with an untrained model where the shipped
model file is missing). Failures while
starting (a missing file, no display) raise :class:`njf.NJFError` with one line for
the caller to print; once the window is open, they become lines in its messages panel.
"""
from __future__ import annotations

import sys

from njf.errors import NJFError
from njf.options import options_from_dict
from njf.shapes import CRITTER_RESOLUTIONS

from . import ROOT, require_checkout
from .options import ViewerOptions

#: Resolutions the command offers (``huge`` is left out: 400K triangles are not interactive on a CPU).
RESOLUTIONS = tuple(r for r in CRITTER_RESOLUTIONS if r != "huge")


def start(options: ViewerOptions, mesh=None, model=None, resolution: str | None = None, repair: bool = False,
          backend: str = "auto", preset=None, uv: str | None = None) -> int:
    """Open the scene (progress on stderr), then the window; returns the exit status when it closes.

    ``preset`` (an :class:`app.preset.Preset` of this scene) sets the handles or pose, overlay and view;
    ``uv`` (``file``, ``slim``, ``lscm``) opens the mesh for UV inspection showing that map.
    """
    from njf.runtime import set_threads, tune_malloc, usable_cores

    from . import recent, viewer
    from .scene import inference_options, open_scene
    from .state import ViewerState

    # The interface thread needs a core of its own: torch's threads spin-wait for each other, and one that
    # shares a core with the render loop slows every MLP call several times over.
    viewer.check_display(backend)  # in a moment, not after preparing the scene
    set_threads(options.threads or max(1, usable_cores() - 1))
    tune_malloc()
    if mesh is None and model is None and resolution is None and uv is None:
        resolution = options.resolution
    scene = open_scene(mesh, model, resolution, repair, inference_options(options.compile),
                       progress=lambda stage: print(f"  {stage}...", file=sys.stderr, flush=True), uv=uv)
    viewer.init(backend)  # before ViewerState: without a display, fail before any worker starts
    state = ViewerState(scene, options, recent_file=recent.default_path())
    if preset is not None:
        from .preset import session

        session(state).adopt(state, preset)
    viewer.run(state)
    from njf.cli import say
    from njf.inference import compilations_running

    if compilations_running():  # the interpreter waits for them (leaving one behind aborts the process)
        say("view: finishing the live path's compilation before exiting (torch.compile cannot be stopped)",
            file=sys.stderr)
    return 0


def _cmd_view(args) -> int:
    require_checkout()  # before a preset or the default model is looked for there
    options = options_from_dict(ViewerOptions, {"threads": args.threads, "compile": not args.no_compile}, "view")
    if args.preset is not None:
        from .preset import load_preset, scene_arguments

        given = [flag for flag, value in (("--mesh", args.mesh), ("--model", args.model),
                                          ("--resolution", args.resolution), ("--uv", args.uv),
                                          ("--repair", args.repair)) if value]
        if given:  # the preset names all of these; one given too would be ignored
            raise NJFError(f"view: give --preset or {', '.join(given)}, not both (the preset names its mesh, "
                           f"model and repair)")
        preset = load_preset(args.preset)
        scene = scene_arguments(preset)
        return start(options, scene["mesh_path"], scene["model_path"], scene["resolution"], scene["repair"],
                     preset=preset)
    if args.mesh is None and args.model is None and args.uv is None:
        if args.resolution is None:
            return run_default(options)  # what a bare `python main.py` opens, with these options
        if DEFAULT_MODEL.exists():  # the shipped model is triangulation-agnostic: any resolution of the critter
            return start(options, None, DEFAULT_MODEL, args.resolution)
    return start(options, args.mesh, args.model, args.resolution, args.repair, uv=args.uv)


def add_parser(subparsers) -> None:
    """Register the ``view`` command on an ``argparse`` subparsers object."""
    v = subparsers.add_parser("view", help="the interactive viewer: drag handles or pose sliders, see the prediction")
    v.add_argument("--mesh", help="mesh file to deform (default: the model's training mesh, or the critter)")
    v.add_argument("--model", help="model file from train (default: the shipped critter-arap model on the critter, "
                                   "an untrained model, the identity map, on a mesh file)")
    v.add_argument("--resolution", choices=RESOLUTIONS,
                   help=f"use the procedural critter at this resolution (without a model: "
                        f"{ViewerOptions.resolution})")
    v.add_argument("--preset", help="open a preset (presets/NAME, a folder or its preset.json): its mesh, first "
                                    "model, first configuration and first view")
    v.add_argument("--uv", metavar="file|slim|lscm",
                   help="inspect the mesh's UV map instead of deforming it: its OBJ texture coordinates, SLIM or "
                        "LSCM (a UV model given with --model is compared with it)")
    v.add_argument("--repair", action="store_true",
                   help="repair a mesh file's blocking problems instead of refusing it")
    v.add_argument("--threads", type=int, default=0,
                   help="torch CPU threads (0: all cores but one, which the interface keeps)")
    v.add_argument("--no-compile", action="store_true",
                   help="fp32 eager live path: no compilation wait at start, slower frames")
    v.set_defaults(func=_cmd_view)


#: The default scene's preset and its shipped ARAP model (see presets/critter-arap/README.md).
DEFAULT_PRESET = ROOT / "presets" / "critter-arap"
DEFAULT_MODEL = DEFAULT_PRESET / "model.safetensors"


def run_default(options: ViewerOptions | None = None) -> int:
    """Open the default scene (what a bare ``python main.py`` or ``view`` does): the ``critter-arap`` preset, the
    shipped ARAP model on the medium (20K-triangle) critter at rest, in the preset's first view; the critter with
    the untrained model if the model file is missing."""
    from .preset import load_preset, scene_arguments

    require_checkout()  # before the default model is looked for there
    options = options or ViewerOptions()
    if not DEFAULT_MODEL.exists():
        print(f"note: {DEFAULT_MODEL} is missing: the critter opens with the untrained model (the identity map)",
              file=sys.stderr)
        return start(options)
    preset = load_preset(DEFAULT_PRESET)
    scene = scene_arguments(preset)
    return start(options, scene["mesh_path"], scene["model_path"], scene["resolution"], scene["repair"],
                 preset=preset)
