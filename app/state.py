"""The viewer's interaction state in plain Python, drivable without a window.

:class:`ViewerState` holds the open :class:`app.scene.Scene`, the handle targets or
pose values, the selection, the undo history, the overlay and ground-truth settings,
and three :class:`app.worker.LatestWorker` threads:

* ``predictions``: ``z -> MLP -> solve -> placement (+ the chosen overlay)``. Every change
  asks for one; while one runs, newer requests replace each other (only the latest
  runs), and :meth:`ViewerState.poll` shows the latest finished one, so the
  interface never waits for the network, however large the mesh;
* ``ground_truth``: converged ARAP (:mod:`app.groundtruth`) for the current code,
  cancelled and restarted when the handles move, started when a gesture ends;
* ``analysis``: the fold-over count of the latest shown prediction;
* ``loading``: opening files (meshing, preprocessing, compilation take seconds), and swapping
  the mesh for another triangulation of its surface (:meth:`ViewerState.retriangulate`), which
  keeps the handle targets or pose values, the selection and the undo history;
* ``uv_worker``: the UV maps of a UV scene (:attr:`ViewerState.uv`, :mod:`app.uvstate`), computed
  when the panel asks for a map not yet computed.

The code ``z`` is built exactly as the model file says (:meth:`ViewerState.z`):
handles -> their target positions concatenated in the model's handle order; pose ->
the parameter values in the model's order. A drag or slider gesture is one undo
step. Failures become one-line messages (:attr:`ViewerState.messages`); a file that
does not open leaves the previous scene as it was. Files that open go to the front of
:attr:`ViewerState.recent`, kept between sessions when a ``recent_file`` is given (:mod:`app.recent`).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from njf.errors import NJFError
from njf.files import typed_path

from . import overlays, recent as recent_files
from .groundtruth import GroundTruth, GroundTruthProcess, GroundTruthSolver, Problem
from .options import ViewerOptions
from .scene import Scene, compile_note, inference_options, open_scene, retriangulated
from .stats import Stats
from .uvstate import UVInspection
from .worker import LatestWorker, error_line

#: What :meth:`ViewerState.save_mesh` writes, and where when no folder is typed.
MESH_FILE_TYPES, MESH_FOLDER = ("obj", "ply"), "meshes"

#: Message levels.
INFO, WARNING, ERROR = "info", "warning", "error"
_MAX_MESSAGES = 50


@dataclass(frozen=True, eq=False)
class Frame:
    """A finished prediction, ready to draw.

    Attributes
    ----------
    scene : Scene
        The scene it belongs to (frames of a scene no longer open are dropped).
    z : (z_dim,) float64
    X : (n, 3) float64
        Vertex positions placed in the world frame (:func:`njf.evaluate.place`).
    overlay : Overlay or None
        The overlay chosen when it was requested, for these vertices.
    timings : dict of str to float
        Seconds of ``mlp``, ``solve``, ``place``, ``overlay`` (stages that ran).
    """

    scene: Scene
    z: np.ndarray
    X: np.ndarray
    overlay: overlays.Overlay | None
    timings: dict


@dataclass(frozen=True)
class Message:
    """One line of the messages panel; ``count`` times in a row (the panel shows ``(x3)``)."""

    level: str
    text: str
    time: float
    count: int = 1

    @property
    def shown(self) -> str:
        """The line as the panel shows it."""
        return self.text if self.count == 1 else f"{self.text} (x{self.count})"


class _LivePath:
    """The prediction job's body for one scene; caches the last prediction (overlay-only changes skip the MLP).

    Only the ``predictions`` worker calls it, one call at a time.
    """

    def __init__(self, scene: Scene):
        self.scene = scene
        self._key: bytes | None = None
        self._X: np.ndarray | None = None

    def __call__(self, z: np.ndarray, overlay: str | None, threshold: float, truth: GroundTruth | None,
                 look: tuple[str, tuple[float, float] | None] = (overlays.CMAP, None)) -> Frame:
        from njf.evaluate import place

        scene, timings = self.scene, {}
        if z.tobytes() != self._key:
            self._key = None
            X = scene.predictor.predict(z)
            timings |= {k: scene.predictor.timings[k] for k in ("mlp", "solve")}
            t = time.perf_counter()
            self._X = place(X, scene.mesh, scene.z_spec, z, scene.regions)
            timings["place"] = time.perf_counter() - t
            self._key = z.tobytes()
        t = time.perf_counter()
        shown = self._overlay(overlay, threshold, truth)
        if shown is not None:
            cmap, vminmax = look
            shown = dataclasses.replace(shown, cmap=cmap, vminmax=vminmax or shown.vminmax)
            timings["overlay"] = time.perf_counter() - t
        return Frame(scene, z, self._X, shown, timings)

    def _overlay(self, name: str | None, threshold: float, truth: GroundTruth | None) -> overlays.Overlay | None:
        mesh, X = self.scene.mesh, self._X
        if name == "distortion":
            return overlays.distortion(mesh, X, threshold)
        if name == "inverted":
            return overlays.inverted(mesh, X)
        if truth is None:
            return None
        if name == "jacobian error":
            return overlays.jacobian_error(mesh, X, truth.X)
        if name == "vertex error":
            return overlays.vertex_error(mesh, X, truth.X)
        return None


def _count_flips(scene: Scene, X: np.ndarray) -> int:
    from njf.metrics import inverted_3d

    return int(inverted_3d(scene.mesh.F, X, scene.mesh.V).sum())


class ViewerState:
    """Everything the viewer shows and edits, without a window.

    Parameters
    ----------
    scene : Scene
        The scene to start with (:func:`app.scene.open_scene`).
    options : ViewerOptions, optional
    threaded : bool
        Run predictions, ground truth and loading in background threads (``False``: inline, for tests).
    recent_file : path-like, optional
        Where the recent-files list persists (:func:`app.recent.default_path` in the viewer; none: in memory).

    Attributes
    ----------
    scene : Scene
    targets : (h, 3) float64
        Handle targets, in the model's order (handle scenes).
    values : (p,) float64
        Pose parameter values, in the model's order (pose scenes).
    selected : int or None
        Selected handle.
    frame : Frame or None
        The prediction on display.
    ground_truth : GroundTruth or None
        The latest finished ground truth (it may be for an older code: see :attr:`ground_truth_current`).
    show_ground_truth : bool
    overlay : str or None
        One of :data:`app.overlays.OVERLAYS`.
    overlay_cmap : str
        The overlay's colormap (a preset's, else :data:`app.overlays.CMAP`).
    overlay_range : (float, float) or None
        The overlay's colormap range, set by a preset (``None``: the overlay's own fixed range; the
        distortion overlay's is ``[1, threshold]``).
    threshold : float
        Distortion threshold.
    flips : int or None
        Fold-overs of the frame on display (counted in the background; ``None`` until counted).
    loading : str or None
        Stage of the file being opened.
    recent : list of str
        Files opened successfully, newest first.
    uv : UVInspection or None
        The UV maps of a UV scene (``None`` in deformation scenes).
    messages : list of Message
    stats : Stats
    """

    def __init__(self, scene: Scene, options: ViewerOptions | None = None, threaded: bool = True,
                 recent_file=None):
        self.options, self.threaded = options or ViewerOptions(), threaded
        self.predictions = LatestWorker("njf-predict", threaded)
        self.ground_truth_worker = LatestWorker("njf-arap", threaded)
        self.analysis = LatestWorker("njf-analysis", threaded)
        self.loading_worker = LatestWorker("njf-open", threaded)
        self.uv_worker = LatestWorker("njf-uv", threaded)
        self.messages: list[Message] = []
        self.recent_file = recent_file
        self.recent: list[str] = []
        if recent_file is not None:
            self.recent, problem = recent_files.load(recent_file)
            if problem is not None:
                self.say(problem, WARNING)
        self.uv: UVInspection | None = None
        self.stats = Stats()
        self.overlay: str | None = None
        self.overlay_cmap = overlays.CMAP
        self.overlay_range: tuple[float, float] | None = None
        self.threshold = self.options.distortion_threshold
        self.show_ground_truth = False
        self.loading: str | None = None
        self._truth: GroundTruthSolver | GroundTruthProcess | None = None
        self._compile_seen = None  # the predictor whose background compilation was last noticed
        self._remember(scene)
        self._set_scene(scene)

    # ------------------------------------------------------------------ scene

    def _set_scene(self, scene: Scene) -> None:
        self.scene = scene
        #: The scene is another triangulation of the previous one's surface, swapped in with its code kept (the
        #: viewer keeps its camera then).
        self.swapped = False
        self._live = _LivePath(scene)
        if self._truth is not None:
            self._truth.close()
        solver = GroundTruthProcess if self.threaded else GroundTruthSolver
        self._truth = None if scene.mode == "uv" else solver(Problem.of(scene), self.options.arap_chunk)
        if self.uv is not None:
            self.uv.close()
        self.uv_worker.cancel()
        self.uv = None if scene.mode != "uv" else \
            UVInspection(scene.mesh, scene.uv, scene.mesh_label, self.threaded)
        self.targets = np.array([h.rest for h in scene.handles], dtype=np.float64).reshape(-1, 3)
        self.values = np.array([p.default for p in scene.parameters], dtype=np.float64)
        self.selected: int | None = 0 if scene.handles else None
        self.frame: Frame | None = None
        self.ground_truth: GroundTruth | None = None
        self.flips: int | None = None
        self._counting: Frame | None = None
        self._undo: list[np.ndarray] = []
        self._redo: list[np.ndarray] = []
        self._gesture: np.ndarray | None = None
        self.ground_truth_worker.cancel()
        for note in scene.notes:
            self.say(note, WARNING)
        self._request_prediction()
        self._request_ground_truth()

    def open(self, mesh=None, model=None, resolution: str | None = None, repair: bool = False,
             uv: str | None = None, uv_fallback: str | None = None) -> None:
        """Open files in the background; :meth:`poll` swaps the scene in, or reports why not.

        ``uv`` (``"file"``, ``"slim"``, ``"lscm"``) opens the mesh as a UV scene showing that map, and
        ``uv_fallback`` the map shown instead where the file has none to show (:func:`app.scene.open_scene`).
        """
        inference = inference_options(self.options.compile)

        def job(cancelled):
            return open_scene(mesh, model, resolution, repair, inference, progress=self._progress, uv=uv,
                              uv_fallback=uv_fallback), False

        self.loading = "starting"
        self.loading_worker.submit(job)

    def retriangulate(self, choice: str) -> None:
        """Swap the mesh for another triangulation of its surface (:func:`app.scene.triangulations`) in the
        background, with the same model; the handle targets or pose values, the selection and the undo
        history carry over when the new scene is swapped in."""
        scene, inference = self.scene, inference_options(self.options.compile)

        def job(cancelled):
            return retriangulated(scene, choice, inference, progress=self._progress), True

        self.loading = "starting"
        self.loading_worker.submit(job)

    def _progress(self, stage: str) -> None:
        self.loading = stage  # one attribute store: safe from the loading thread

    def open_path(self, path: str, repair: bool = False, uv: str | None = None) -> None:
        """Open a model file (``.safetensors``) with its training mesh, or a mesh file.

        A mesh opens as ``uv`` says: ``None``, like the scene now (a deformation scene with the current
        model, or a UV scene with its UV model showing the map shown now, SLIM's where a file's map was shown
        and the new file has none); ``"deformation"``, a deformation scene (with the current model if it is
        a deformation model); ``"file"``, ``"slim"`` or ``"lscm"``, a UV scene showing that map (with the
        current UV model, if any).
        """
        path = path.strip()
        if not path:
            self.say("type a mesh or model file to open", WARNING)
            return
        path = str(typed_path(path))
        uv_model = self.scene.model_path if self.uv is not None else None
        if Path(path).suffix.lower() == ".safetensors":
            self.open(model=path)
        elif uv == "deformation" or (uv is None and self.uv is None):
            self.open(mesh=path, model=None if self.uv is not None else self.scene.model_path, repair=repair)
        elif uv is None:
            shown = self.uv.source
            self.open(mesh=path, model=uv_model, repair=repair, uv=None if shown == "model" else shown,
                      uv_fallback="slim")
        else:
            self.open(mesh=path, model=uv_model, repair=repair, uv=uv)

    def open_dropped(self, paths: list[str], repair: bool = False) -> None:
        """Files dropped onto the window: one mesh, one model, or a model and a mesh to apply it to."""
        models = [p for p in paths if Path(p).suffix.lower() == ".safetensors"]
        meshes = [p for p in paths if p not in models]
        if not paths or len(models) > 1 or len(meshes) > 1:
            self.say(f"drop one mesh, one model file, or one of each ({len(paths)} files dropped)", WARNING)
        elif models and meshes:
            self.open(mesh=meshes[0], model=models[0], repair=repair)
        else:
            self.open_path(paths[0], repair)

    # -------------------------------------------------------------- messages

    def say(self, text: str, level: str = INFO) -> None:
        """Add a line to the messages panel; the same line again counts up the last one instead (a slider holding
        a typed "inf" refused it every frame, and its warning pushed every other line out of the panel)."""
        last = self.messages[-1] if self.messages else None
        if last is not None and (last.level, last.text) == (level, text):
            self.messages[-1] = dataclasses.replace(last, time=time.time(), count=last.count + 1)
            return
        self.messages.append(Message(level, text, time.time()))
        del self.messages[:-_MAX_MESSAGES]

    # -------------------------------------------------------------- saving

    def save_mesh(self, folder: str, file_type: str = "obj") -> list[Path]:
        """Write what the 3D view shows as the next numbered mesh file of ``folder``
        (:func:`app.screenshots.next_path`).

        A deformation scene writes its current prediction, placed as drawn, with the mesh's faces (what
        ``predict`` writes), and, while the ARAP ground truth of the same handles or pose is shown, that too
        (``<stem>-NNNN-ground-truth.obj``, placed where it is drawn overlaid). A UV scene writes the mesh with
        the shown map as the ``vt`` of an ``.obj`` (per vertex, or per face corner where the map has seams):
        a file's own texture coordinates as read,
        SLIM and a model's map as computed, LSCM at the surface's area. Coordinates are written exactly
        (:func:`njf.shapes.save_mesh`), atomically.

        Parameters
        ----------
        folder : str
            Created when needed; ``~`` is expanded.
        file_type : {"obj", "ply"}

        Returns
        -------
        list of Path
            The files written: the prediction or UV map, then the ground truth if there is one.

        Raises
        ------
        NJFError
            Nothing to write yet (no prediction, the shown map not computed), a UV map asked for as ``.ply``,
            or the file cannot be written (one line naming it).
        """
        from njf.shapes import save_mesh

        from .screenshots import next_path

        if file_type not in MESH_FILE_TYPES:
            raise NJFError(f"mesh files are {' or '.join(MESH_FILE_TYPES)}, got {file_type!r}")
        scene, UV = self.scene, None
        if self.uv is not None:
            shown = self.uv.maps.get(self.uv.source)
            if shown is None and self.uv.source in self.uv.errors:
                raise NJFError(f"no {self.uv.source} UV map to save: {self.uv.errors[self.uv.source]}")
            if shown is None:
                raise NJFError(f"the {self.uv.source} UV map is not computed yet; save it when it is shown")
            if file_type != "obj":
                raise NJFError("a UV map is written as the texture coordinates of an .obj, not a .ply")
            V = scene.mesh.V
            uv = self.uv.inputs.file if self.uv.source == "file" else shown.uv  # the file's own scale, not the measured
            UV = uv.vertices if uv.vertices is not None else uv.corners
            label = f"{scene.mesh_label} {self.uv.source}"
        elif self.frame is None or self.frame.scene is not scene:
            raise NJFError("no prediction to save yet")
        else:
            V, label = self.frame.X, scene.label
        path = next_path(folder.strip() or MESH_FOLDER, label, f".{file_type}")
        save_mesh(path, V, scene.mesh.F, UV)
        if self.uv is not None or not (self.show_ground_truth and self.ground_truth_current):
            return [path]
        truth = path.with_name(f"{path.stem}-ground-truth{path.suffix}")
        save_mesh(truth, self.ground_truth.X, scene.mesh.F)
        return [path, truth]

    # ------------------------------------------------------------------ code

    @property
    def mode(self) -> str:
        return self.scene.mode

    def z(self) -> np.ndarray:
        """The model's code for the current handles or pose, as the model file defines it."""
        return self._edited().ravel().copy()

    def _edited(self) -> np.ndarray:
        return self.targets if self.mode == "handles" else self.values

    # ------------------------------------------------------------- gestures

    def begin_gesture(self) -> None:
        """Start one undo step (a drag, a slider movement); nested calls are ignored."""
        if self._gesture is None:
            self._gesture = self._edited().copy()
            self.ground_truth_worker.cancel()

    def end_gesture(self) -> None:
        """Close the undo step (dropped if nothing changed) and ask for the ground truth if shown."""
        if self._gesture is None:
            return
        before, self._gesture = self._gesture, None
        if not np.array_equal(before, self._edited()):
            self._undo.append(before)
            del self._undo[:-self.options.history]
            self._redo.clear()
        self._request_ground_truth()

    @property
    def in_gesture(self) -> bool:
        return self._gesture is not None

    def _edit(self, values: np.ndarray) -> None:
        """Set the targets or values to ``values`` inside a gesture, its own one if none is open."""
        own = self._gesture is None
        self.begin_gesture()
        self._edited()[...] = values
        self._request_prediction()
        if own:
            self.end_gesture()

    # --------------------------------------------------------------- handles

    def _check_handle(self, i: int | None) -> int:
        if self.mode != "handles":
            raise IndexError("this scene has no handles (pose model)")
        if i is None:
            raise IndexError("no handle is selected")
        if not 0 <= i < len(self.scene.handles):
            raise IndexError(f"no handle {i}; there are {len(self.scene.handles)}")
        return i

    def _moved(self, i: int, position) -> np.ndarray:
        """The targets with handle ``i`` at ``position``."""
        targets = self.targets.copy()
        targets[i] = np.asarray(position, dtype=np.float64)
        return targets

    def select(self, i: int | None) -> None:
        """Select handle ``i`` (``None``: nothing)."""
        self.selected = None if i is None else self._check_handle(i)

    def begin_drag(self, i: int) -> None:
        """Grab handle ``i``: select it and open the gesture (one undo step until :meth:`end_drag`)."""
        self.select(i)
        self.begin_gesture()

    def drag_to(self, position) -> None:
        """Move the selected handle's target to ``position`` (3,); a non-finite position is refused (a warning)."""
        i = self._check_handle(self.selected)
        if self._finite(position, f"handle {self.scene.handles[i].name}"):
            self._edit(self._moved(i, position))

    def drag_by(self, delta) -> None:
        """Move the selected handle's target by ``delta`` (3,)."""
        self.drag_to(self.targets[self._check_handle(self.selected)] + np.asarray(delta, dtype=np.float64))

    def end_drag(self) -> None:
        """Release the handle: the gesture becomes one undo step."""
        self.end_gesture()

    def move_handle(self, i: int, delta) -> None:
        """Select handle ``i`` and move it by ``delta``: one undo step."""
        self.begin_drag(i)
        self.drag_by(delta)
        self.end_drag()

    def handle_move(self, i: int) -> tuple[float, float | None]:
        """How far handle ``i`` is from rest (mesh units), and that as a fraction of the farthest move the
        model was trained on (``None`` when the model records none): above 1 the prediction extrapolates."""
        distance = float(np.linalg.norm(self.targets[self._check_handle(i)] - self.scene.handles[i].rest))
        reach = self.scene.handle_reach
        return distance, None if reach is None else distance / reach

    def reset_handle(self, i: int) -> None:
        """Put handle ``i`` back at rest (one undo step)."""
        self._edit(self._moved(self._check_handle(i), self.scene.handles[i].rest))

    def reset(self) -> None:
        """Every handle back at rest, or every pose parameter at its default (one undo step)."""
        self._edit(self.scene.rest_code().reshape(self._edited().shape))

    # ------------------------------------------------------------------ pose

    def set_parameter(self, i: int, value: float) -> None:
        """Set pose parameter ``i``, clamped to its range (one undo step unless a gesture is open)."""
        if self.mode != "pose":
            raise IndexError("this scene has no pose parameters (handle model)")
        p = self.scene.parameters[i]
        if not self._finite(value, p.name):
            return
        values = self.values.copy()
        values[i] = float(np.clip(value, p.min, p.max))
        self._edit(values)

    # ------------------------------------------------------------------ undo

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)

    def undo(self) -> bool:
        """Go back one gesture; ``False`` if there is none."""
        return self._travel(self._undo, self._redo)

    def redo(self) -> bool:
        """Redo one undone gesture; ``False`` if there is none."""
        return self._travel(self._redo, self._undo)

    def _travel(self, source: list, dest: list) -> bool:
        if not source or self.in_gesture:
            return False
        dest.append(self._edited().copy())
        self._edited()[...] = source.pop()
        self._request_prediction()
        self._request_ground_truth()
        return True

    # --------------------------------------------------------------- settings

    def set_overlay(self, name: str | None, colormap: str | None = None,
                    vminmax: tuple[float, float] | None = None) -> None:
        """Show one of :data:`app.overlays.OVERLAYS` on the prediction, or none; ``colormap`` and ``vminmax``
        (a preset's) set its colours (default: the colormap kept, the overlay's own range)."""
        if name not in (None, *overlays.OVERLAYS):
            raise ValueError(f"unknown overlay {name!r}; valid overlays are {', '.join(overlays.OVERLAYS)}")
        if name != self.overlay or vminmax is not None:
            self.overlay_range = vminmax  # a range set for one overlay means nothing for another
        if colormap is not None:
            self.overlay_cmap = colormap
        self.overlay = name
        if name in overlays.NEEDS_GROUND_TRUTH and not self.show_ground_truth:
            self.set_ground_truth(True)
        self._request_prediction()

    def set_threshold(self, threshold: float) -> None:
        """Distortion threshold (> 1; a non-finite one, typed with Ctrl+click, is refused with a warning)."""
        if not self._finite(threshold, "threshold"):
            return
        self.threshold = max(float(threshold), 1.0 + 1e-6)
        if self.overlay == "distortion":
            self._request_prediction()

    def set_ground_truth(self, on: bool) -> None:
        """Show (and compute) the ARAP ground truth, or stop (UV scenes have none); stopping it also turns off
        an overlay measured against it (it would keep its stale colours, then wait for a solve never asked)."""
        self.show_ground_truth = bool(on) and self.mode != "uv"
        if on:
            self._request_ground_truth()
        else:
            self.ground_truth_worker.cancel()
            if self.overlay in overlays.NEEDS_GROUND_TRUTH:
                self.set_overlay(None)

    def _finite(self, value, what: str) -> bool:
        """``True`` if every number of ``value`` is finite; otherwise say so (nothing changes)."""
        try:
            numbers = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            numbers = np.array(np.nan)
        finite = bool(np.all(np.isfinite(numbers)))
        if not finite:
            self.say(f"{what}: {numbers.tolist()} is not finite; kept the previous value", WARNING)
        return finite

    @property
    def ground_truth_current(self) -> bool:
        """The ground truth on hand is for the current code."""
        return self.ground_truth is not None and np.array_equal(self.ground_truth.z, self.z())

    # -------------------------------------------------------------- requests

    def _request_prediction(self) -> None:
        if self.mode == "uv":
            return
        z, overlay, threshold, live = self.z(), self.overlay, self.threshold, self._live
        truth = self.ground_truth if self.ground_truth_current else None
        look = self.overlay_cmap, self.overlay_range
        self.predictions.submit(lambda cancelled: live(z, overlay, threshold, truth, look))

    def _request_ground_truth(self) -> None:
        if not self.show_ground_truth or self.in_gesture or self._truth is None:
            return
        if self.ground_truth_current:
            # Back at a code whose ground truth is on hand (an undo during a solve): the solve still running is
            # for another code, and finishing, it would replace this one and leave "solving..." shown for good.
            self.ground_truth_worker.cancel()
            return
        z, solver = self.z(), self._truth
        self.ground_truth_worker.submit(lambda cancelled: (solver, solver.solve(z, cancelled)), supersede=True)

    # ------------------------------------------------------------------ poll

    def poll(self) -> bool:
        """Take finished background work; ``True`` when something shown changed.

        Call once per interface frame (main thread).
        """
        changed = [self._take_scene(), self._take_ground_truth(), self._take_frame(), self._take_flips(),
                   self._take_uv(), self._take_compiled()]
        return any(changed)

    def _take_compiled(self) -> bool:
        """Notice the end of the scene's background compilation once; warn if it failed (frames stay eager)."""
        predictor = self.scene.predictor
        if predictor is None or not predictor.options.background or predictor.compiling \
                or predictor is self._compile_seen:
            return False
        self._compile_seen = predictor
        for note in compile_note(predictor):
            self.say(note, WARNING)
        return True

    def _take_scene(self) -> bool:
        loaded = self.loading_worker.poll()
        if loaded is None:
            return False
        self.loading = None
        if loaded.error is not None:
            self.say(loaded.error, ERROR)
            return False
        scene, keep = loaded.value
        same_code = [h.name for h in scene.handles] == [h.name for h in self.scene.handles] and \
            [p.name for p in scene.parameters] == [p.name for p in self.scene.parameters]
        # A gesture open across the swap (a drag while the new triangulation loaded) stays one undo step.
        kept = (self.targets, self.values, self.selected, self._undo, self._redo, self._gesture) \
            if keep and same_code and scene.mode == self.mode != "uv" else None
        self._remember(scene)
        self._set_scene(scene)
        if kept is not None:
            self.swapped = True
            self.targets, self.values, self.selected, self._undo, self._redo, self._gesture = kept
            self._request_prediction()
            if self.in_gesture:  # end_gesture asks for the kept code's; _set_scene asked for the rest code's
                self.ground_truth_worker.cancel()
            else:
                self._request_ground_truth()
        self.say(f"opened {scene.label}")
        return True

    def _take_uv(self) -> bool:
        """Take computed UV maps; ask for the shown ones not computed yet (after a change of source)."""
        uv, changed = self.uv, False
        done = self.uv_worker.poll()
        if done is not None and done.error is not None:
            self.say(done.error, ERROR)
        elif done is not None and done.value is not None and done.value[0] is uv:
            uv.take(done.value[1])
            for source in done.value[1]:
                if source in uv.errors:
                    self.say(uv.errors[source], ERROR)
            changed = True
        if uv is not None and not self.uv_worker.busy and uv.wanted():
            wanted = uv.wanted()

            def job(cancelled):
                results = {}
                for source in wanted:
                    try:
                        shown = uv.compute(source, cancelled)
                    except Exception as e:  # noqa: BLE001 - recorded for this source, so it is not asked again
                        results[source] = error_line(e)
                        continue
                    if shown is None:
                        return None
                    results[source] = shown
                return uv, results

            self.uv_worker.submit(job)
            return True  # maps are on the way (an inline worker already has them)
        return changed

    def _take_ground_truth(self) -> bool:
        done = self.ground_truth_worker.poll()
        if done is None:
            return False
        if done.error is not None:
            self.say(done.error, ERROR)
            self.set_ground_truth(False)  # and an overlay measured against it (it stayed selected, never drawn)
            return False
        solver, truth = done.value
        if solver is not self._truth or truth is None:  # another scene's, or the solver was closed
            return False
        if self.ground_truth_current and not np.array_equal(truth.z, self.z()):
            return False  # an older code's, finished after the current code's came back (see _request_ground_truth)
        self.ground_truth = truth
        if not truth.converged:
            self.say(f"ground truth: ARAP stopped after {truth.iterations} iterations without converging", WARNING)
        if self.overlay in overlays.NEEDS_GROUND_TRUTH and self.ground_truth_current:
            self._request_prediction()
        return True

    def _take_frame(self) -> bool:
        done = self.predictions.poll()
        if done is None:
            return False
        if done.error is not None:
            self.say(done.error, ERROR)
            return False
        if done.value.scene is not self.scene:
            return False
        self.frame, self.flips = done.value, None
        for stage, seconds in done.value.timings.items():
            self.stats.record(stage, seconds)
        self.stats.tick("prediction")
        return True

    def _take_flips(self) -> bool:
        """Count the fold-overs of the frame on display once the predictions have caught up (not every frame)."""
        if self.frame is not None and self.flips is None and self._counting is not self.frame \
                and not self.predictions.busy:
            self._counting, scene, X = self.frame, self.scene, self.frame.X
            self.analysis.submit(lambda cancelled: (scene, X, _count_flips(scene, X)))
        done = self.analysis.poll()
        if done is None or done.value is None:
            return False
        scene, X, flips = done.value
        if self.frame is None or scene is not self.scene or X is not self.frame.X:
            return False
        self.flips = flips
        return True

    def wait(self, timeout: float = 120.0) -> bool:
        """Block until all background work is done and taken (tests, scripts); ``False`` on timeout."""
        end = time.monotonic() + timeout
        while True:
            for w in self._workers:
                if not w.wait(max(0.0, end - time.monotonic())):
                    return False
            if not self.poll() and not any(w.busy for w in self._workers):
                return True
            if time.monotonic() >= end:  # inline workers: every poll may hand out new work
                return False

    def _remember(self, scene: Scene) -> None:
        before = list(self.recent)
        for path in (scene.model_path, scene.mesh_path):
            if path is not None:
                path = str(Path(path).resolve())
                self.recent = [path] + [p for p in self.recent if p != path]
        del self.recent[self.options.recent:]
        if self.recent_file is not None and self.recent != before:
            try:
                recent_files.save(self.recent_file, self.recent)
            except OSError as e:
                self.say(f"recent files: not saved ({' '.join(str(e).split())})", WARNING)

    def close(self) -> None:
        """Stop the background threads."""
        for w in self._workers:
            w.close()
        if self._truth is not None:
            self._truth.close()
        if self.uv is not None:
            self.uv.close()

    @property
    def _workers(self) -> tuple[LatestWorker, ...]:
        return self.loading_worker, self.ground_truth_worker, self.predictions, self.analysis, self.uv_worker
