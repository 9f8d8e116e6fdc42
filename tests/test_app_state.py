"""The viewer's state without a window: handles, poses, undo, coalescing, ground truth, overlays, bad files."""
from __future__ import annotations

import argparse
import dataclasses
import json
import threading
import time
from pathlib import Path

import igl
import numpy as np
import pytest
import torch

from app import overlays
from app.options import ViewerOptions
from app.scene import DECIMATED, inference_options, open_scene, retriangulated
from app.state import ERROR, INFO, WARNING, ViewerState
from app.worker import LatestWorker
from njf import metrics
from njf.checkpoint import FORMAT, FORMAT_VERSION, describe, save_model, write_safetensors
from njf.errors import ModelFileError, NJFError, OptionsError
from njf.evaluate import map_metrics, place
from njf.features import FeatureOptions
from njf.model import NJF, JacobianMLP
from njf.options import options_from_dict
from njf.shapes import CRITTER_PARTS, critter, critter_handle_regions, patch, save_mesh
from tests.conftest import time_limit

EAGER = inference_options(False)


def write_model(path, V, F, kind: str = "handles", seed: int = 0, scale: float = 0.05, **extra) -> NJF:
    """A model file as training writes it, with random weights (its prediction depends on ``z``); ``extra``
    description entries (``training``) besides."""
    from njf import prepare

    mesh = prepare(V, F)
    if kind == "handles":
        regions = critter_handle_regions(V)
        z = {"kind": "handles", "handles": [{"name": n, "rest": V[r].mean(0).tolist()} for n, r in regions.items()]}
        extras = {f"region.{n}": r for n, r in regions.items()}
        z_dim = 3 * len(regions)
    else:
        from njf.datagen import POSE_PARAMETERS

        z = {"kind": "pose", "parameters": [{"name": p["name"], "min": np.radians(p["min_deg"]),
                                             "max": np.radians(p["max_deg"]), "default": 0.0}
                                            for p in POSE_PARAMETERS]}
        extras, z_dim = {}, len(POSE_PARAMETERS)
    torch.manual_seed(seed)
    net = JacobianMLP(mesh.features.shape[1], z_dim)
    torch.nn.init.normal_(net.last.weight, std=scale)
    model = NJF(net).eval()
    save_model(path, model, describe(model, FeatureOptions(), z=z, mesh_hash=mesh.hash, **extra),
               {"source_vertices": V, "source_faces": F, **extras})
    return model


@pytest.fixture(scope="module")
def coarse():
    return critter("coarse")


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    """One thread: two are several times slower when another process holds a core (see njf.runtime)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def files(tmp_path_factory, coarse):
    """``kind -> (model file, model, scene)`` for a handle model, a pose model and the untrained default."""
    root = tmp_path_factory.mktemp("models")
    out = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("NJF_CACHE_DIR", str(root / "cache"))
        for kind in ("handles", "pose"):
            path = root / f"{kind}.safetensors"
            out[kind] = (path, write_model(path, *coarse, kind=kind), open_scene(model_path=path, inference=EAGER))
        out["default"] = (None, None, open_scene(resolution="coarse", inference=EAGER))
    return out


def direct(model: NJF, scene, z) -> np.ndarray:
    """The prediction through NJF.forward (the reference model code), placed like the viewer places it."""
    with torch.no_grad():
        X, _ = model(scene.mesh, torch.as_tensor(np.asarray(z, dtype=np.float32))[None])
    return place(X[0].double().numpy(), scene.mesh, scene.z_spec, z, scene.regions)


def test_default_scene_is_the_untrained_critter_with_six_handles(coarse, files):
    scene = files["default"][2]
    assert scene.untrained and scene.mode == "handles" and scene.model_path is None
    assert [h.name for h in scene.handles] == list(CRITTER_PARTS)
    for h, (name, region) in zip(scene.handles, critter_handle_regions(coarse[0]).items()):
        np.testing.assert_array_equal(h.region, region)
        np.testing.assert_allclose(h.rest, coarse[0][region].mean(0))
    state = ViewerState(scene, threaded=False)
    state.wait()
    np.testing.assert_allclose(state.frame.X, coarse[0], atol=1e-9)  # identity map, placed at rest
    state.move_handle(4, [0.0, 0.1, 0.0])
    state.wait()
    # Identity jacobians: the map only translates so that the regions best follow their handles.
    assert np.ptp(state.frame.X - coarse[0], axis=0).max() < 1e-9
    assert state.frame.X[:, 1].mean() > coarse[0][:, 1].mean()


def test_drag_changes_z_and_prediction_as_the_model_says(files):
    _, model, scene = files["handles"]
    state = ViewerState(scene, threaded=False)
    assert not scene.untrained
    rest = scene.rest_code()
    np.testing.assert_array_equal(state.z(), rest)
    state.begin_drag(2)
    for step in ([0.02, 0.0, 0.0], [0.02, 0.03, 0.0], [0.0, 0.0, -0.01]):
        state.drag_by(step)
    state.end_drag()
    state.wait()
    z = rest.copy()
    z[6:9] += [0.04, 0.03, -0.01]
    np.testing.assert_allclose(state.z(), z)
    np.testing.assert_allclose(state.frame.z, z)
    X = state.frame.X
    diag = scene.diagonal
    assert np.abs(X - direct(model, scene, rest)).max() > 1e-3 * diag  # the handle move changed the shape
    np.testing.assert_allclose(X, direct(model, scene, z), atol=1e-5 * diag)
    np.testing.assert_allclose(X, place(scene.predictor.predict(z), scene.mesh, scene.z_spec, z, scene.regions),
                               atol=1e-12)


def test_save_mesh_writes_the_shown_prediction_exactly(files, tmp_path):
    """The viewer's "Save mesh": numbered files holding the prediction as drawn, bit for bit, in OBJ and PLY."""
    from njf.mesh import load_checked

    scene = files["handles"][2]
    state = ViewerState(scene, threaded=False)
    state.frame = None  # as before the first prediction arrives
    with pytest.raises(NJFError, match="^no prediction to save yet$"):
        state.save_mesh(str(tmp_path))
    state.move_handle(4, [0.0, 0.1, 0.0])
    state.wait()
    [first] = state.save_mesh(str(tmp_path / "out"))
    [second] = state.save_mesh(str(tmp_path / "out"), "ply")
    assert first.name == "handles.safetensors-0001.obj" and second.suffix == ".ply"  # numbered per file type
    assert second.name.endswith("-0001.ply") and state.save_mesh(str(tmp_path / "out"))[0].name.endswith("-0002.obj")
    for path in (first, second):
        V, F = load_checked(path)[:2]
        np.testing.assert_array_equal(V, state.frame.X)
        np.testing.assert_array_equal(F, scene.mesh.F)
    state.set_ground_truth(True)  # shown for these handles: written beside the prediction, same number
    state.wait()
    assert state.ground_truth_current
    prediction, truth = state.save_mesh(str(tmp_path / "out"))
    assert prediction.name == "handles.safetensors-0003.obj"
    assert truth.name == "handles.safetensors-0003-ground-truth.obj"
    np.testing.assert_array_equal(load_checked(truth)[0], state.ground_truth.X)
    assert state.save_mesh(str(tmp_path / "out"))[0].name.endswith("-0004.obj")
    with pytest.raises(NJFError, match=r"^mesh files are obj or ply, got 'stl'$"):
        state.save_mesh(str(tmp_path), "stl")
    (tmp_path / "file").write_text("x")
    with pytest.raises(NJFError, match="file"):
        state.save_mesh(str(tmp_path / "file"))
    state.close()


def test_undo_redo_reset_one_step_per_gesture(files):
    scene = files["handles"][2]
    state = ViewerState(scene, threaded=False)
    rest = state.targets.copy()
    state.begin_drag(0)
    state.end_drag()  # a click without motion is no step
    assert not state.can_undo
    state.begin_drag(1)
    for _ in range(5):
        state.drag_by([0.01, 0.0, 0.0])
    state.end_drag()
    moved = state.targets.copy()
    state.move_handle(3, [0.0, 0.05, 0.0])
    assert state.undo()
    np.testing.assert_allclose(state.targets, moved)
    assert state.undo()
    np.testing.assert_allclose(state.targets, rest)
    assert not state.undo()
    assert state.redo() and state.redo() and not state.redo()
    state.reset_handle(1)
    np.testing.assert_allclose(state.targets[1], rest[1])
    assert state.targets[3, 1] == pytest.approx(rest[3, 1] + 0.05)
    state.reset()
    np.testing.assert_allclose(state.targets, rest)
    state.undo()
    np.testing.assert_allclose(state.targets[3], rest[3] + [0.0, 0.05, 0.0])
    state.move_handle(0, [0.01, 0.0, 0.0])  # a new gesture clears the redo list
    assert not state.can_redo
    state.wait()
    np.testing.assert_allclose(state.frame.z, state.z())
    assert state.selected == 0


def test_undo_waits_for_the_gesture_to_end_and_the_ground_truth_follows_undo_and_redo(files):
    """Undo (Ctrl+Z) while a handle is held is refused: it would put back a code under the hand still dragging."""
    state = ViewerState(files["handles"][2], threaded=False)
    rest = state.targets.copy()
    state.move_handle(0, [0.05, 0.0, 0.0])
    moved = state.targets.copy()
    state.begin_drag(1)
    state.drag_by([0.0, 0.05, 0.0])
    assert not state.undo() and not state.redo()
    np.testing.assert_array_equal(state.targets[:2], rest[:2] + [[0.05, 0.0, 0.0], [0.0, 0.05, 0.0]])
    state.end_drag()
    assert state.undo() and state.undo() and not state.undo()
    np.testing.assert_array_equal(state.targets, rest)
    state.set_ground_truth(True)
    assert state.redo()
    state.wait()
    np.testing.assert_array_equal(state.targets, moved)
    np.testing.assert_array_equal(state.ground_truth.z, moved.ravel())  # solved again for the redone code
    state.close()


def test_handle_indices_outside_the_model_are_refused(files):
    state = ViewerState(files["handles"][2], threaded=False)
    targets = state.targets.copy()
    for i in (6, -1):
        with pytest.raises(IndexError, match=f"^no handle {i}; there are 6$"):
            state.select(i)
        with pytest.raises(IndexError, match=f"^no handle {i}; there are 6$"):
            state.move_handle(i, [0.0, 0.1, 0.0])
    np.testing.assert_array_equal(state.targets, targets)
    assert state.selected == 0 and not state.can_undo
    state.close()


def test_pose_sliders_ranges_from_the_model_file(files):
    _, model, scene = files["pose"]
    state = ViewerState(scene, threaded=False)
    assert scene.mode == "pose" and not scene.handles
    from njf.datagen import POSE_PARAMETERS

    assert [p.name for p in scene.parameters] == [p["name"] for p in POSE_PARAMETERS]
    assert scene.parameters[0].max == pytest.approx(np.radians(POSE_PARAMETERS[0]["max_deg"]))
    state.begin_gesture()
    for v in (0.1, 0.2, 0.3):
        state.set_parameter(3, v)
    state.end_gesture()
    state.set_parameter(0, 10.0)  # clamped to the range
    assert state.values[0] == pytest.approx(scene.parameters[0].max)
    state.set_parameter(1, -10.0)  # at both ends
    assert state.values[1] == pytest.approx(scene.parameters[1].min)
    assert state.undo() and state.values[1] == 0.0
    z = np.zeros(len(POSE_PARAMETERS))
    z[3], z[0] = 0.3, scene.parameters[0].max
    np.testing.assert_allclose(state.z(), z)
    state.wait()
    np.testing.assert_allclose(state.frame.X, direct(model, scene, z), atol=1e-5 * scene.diagonal)
    assert state.undo() and state.values[0] == 0.0 and state.values[3] == pytest.approx(0.3)
    assert state.undo() and not state.values.any()
    state.redo()
    state.reset()
    assert not state.values.any()
    with pytest.raises(IndexError):
        state.move_handle(0, [0.0, 0.0, 0.0])


def test_worker_runs_only_the_latest_request():
    started, gate, ran = threading.Event(), threading.Event(), []
    worker = LatestWorker("test")

    def job(k):
        def run(cancelled):
            if k == 0:
                started.set()
                gate.wait(10)
            ran.append(k)
            return k
        return run

    worker.submit(job(0))
    started.wait(10)  # the first request is running; the next nine wait, each replacing the one before
    for k in range(1, 10):
        worker.submit(job(k))
    gate.set()
    assert worker.wait(10)
    assert ran == [0, 9] and worker.coalesced == 8 and worker.ran == 2
    assert worker.poll().value == 9 and worker.poll() is None
    worker.submit(lambda cancelled: 1 / 0)
    worker.wait(10)
    assert worker.poll().error == "internal error: ZeroDivisionError: division by zero"
    worker.close()


def test_worker_cancels_only_what_it_is_asked_to():
    """A plain request waits for the running job, whose result is still handed out (a drag shows each prediction
    as the next one computes); ``supersede`` cancels the running job; ``cancel`` drops the waiting one unrun."""
    gates, ran = [threading.Event() for _ in range(4)], []
    worker = LatestWorker("test")

    def job(k):
        def run(cancelled):
            ran.append(k)
            deadline = time.monotonic() + 5
            while not (gates[k].is_set() or cancelled()) and time.monotonic() < deadline:
                time.sleep(0.001)
            return k
        return run

    def until(condition):
        deadline = time.monotonic() + 10
        while not condition() and time.monotonic() < deadline:
            time.sleep(0.001)
        assert condition()

    worker.submit(job(0))
    until(lambda: ran == [0])
    worker.submit(job(1))
    gates[0].set()
    until(lambda: worker.ran == 1)
    first = worker.poll()
    assert (first.value, first.cancelled, worker.cancelled) == (0, False, 0)  # job 1 runs meanwhile
    gates[2].set()
    worker.submit(job(2), supersede=True)  # cancels job 1, which returns at once
    assert worker.wait(10)
    assert ran == [0, 1, 2] and worker.cancelled == 1 and worker.poll().value == 2 and worker.poll() is None
    worker.submit(job(3))
    until(lambda: ran[-1] == 3)
    worker.submit(job(0))
    worker.cancel()  # job 0 waiting: dropped; job 3 running: cancelled
    assert worker.wait(10)
    assert ran == [0, 1, 2, 3] and worker.ran == 4 and worker.cancelled == 2 and worker.poll() is None
    worker.close()
    with pytest.raises(RuntimeError, match="^worker 'test' is closed$"):
        worker.submit(job(3))
    assert ran == [0, 1, 2, 3]


def test_state_coalesces_predictions_and_shows_the_latest(files):
    state = ViewerState(files["handles"][2], threaded=True)
    state.begin_drag(5)
    for _ in range(40):
        state.drag_by([0.002, 0.0, 0.0])
        state.poll()
    state.end_drag()
    assert state.wait(30)
    assert state.predictions.ran < state.predictions.submitted  # some requests were overtaken, never run
    np.testing.assert_allclose(state.frame.z, state.z())
    state.close()


def test_ground_truth_is_libigl_arap_to_convergence(coarse, files):
    scene = files["default"][2]
    state = ViewerState(scene, threaded=False)
    state.move_handle(0, [0.0, 0.08, 0.05])
    state.move_handle(5, [-0.05, 0.0, 0.0])
    state.set_ground_truth(True)
    state.wait()
    truth = state.ground_truth
    assert state.ground_truth_current and truth.converged and truth.iterations > 10
    V, F = coarse
    regions = list(critter_handle_regions(V).values())
    b = np.concatenate(regions)
    offsets = state.targets - [h.rest for h in scene.handles]
    bc = V[b] + np.repeat(offsets, [len(r) for r in regions], axis=0)
    data = igl.ARAPData()
    data.energy = igl.ARAP_ENERGY_TYPE_SPOKES
    data.max_iter = truth.iterations
    igl.arap_precomputation(V, F, 3, b.astype(np.int32), data)
    U = igl.arap_solve(bc, data, V.copy())
    np.testing.assert_allclose(truth.X, U, atol=1e-6 * scene.diagonal)
    np.testing.assert_allclose(truth.X[b], bc, atol=1e-12)


def test_ground_truth_is_cancelled_when_handles_move(files):
    state = ViewerState(files["handles"][2], options_from_dict(ViewerOptions, {"arap_chunk": 1}), threaded=True)
    state.move_handle(0, [0.0, 0.1, 0.0])
    state.set_ground_truth(True)
    deadline = time.monotonic() + 10
    while not state.ground_truth_worker.running and time.monotonic() < deadline:
        time.sleep(0.001)
    state.begin_drag(1)  # cancels the solve under way; nothing is solved until the gesture ends
    state.drag_by([0.0, 0.05, 0.0])
    state.ground_truth_worker.wait(30)
    assert state.ground_truth_worker.cancelled == 1 and state.ground_truth is None
    state.end_drag()
    assert state.wait(60)
    assert state.ground_truth_current and state.ground_truth.converged
    state.move_handle(1, [0.0, -0.05, 0.0])  # solving for these handles...
    state.set_ground_truth(False)  # ...stops when the ground truth is turned off
    assert state.wait(60)
    assert not state.ground_truth_current and state.ground_truth_worker.ran == state.ground_truth_worker.cancelled + 1
    state.close()


def test_an_undo_back_to_a_solved_code_keeps_its_ground_truth(files):
    """Ground truth shown, a handle moved again and Ctrl+Z before that solve ended: the ground truth on hand was the
    undone-to code's, so nothing was asked and the solve under way went on; finished, it replaced the current code's
    ground truth with the undone move's, and the panel said "solving... (showing an older one)" for good (seen
    under Xvfb). The running solve is now cancelled (a result arriving for another code anyway is dropped: below)."""
    state = ViewerState(files["handles"][2], options_from_dict(ViewerOptions, {"arap_chunk": 1}), threaded=True)
    state.set_ground_truth(True)
    state.move_handle(4, [0.0, 0.05, 0.0])
    assert state.wait(60)
    state.poll()
    first, cancelled = state.z().copy(), state.ground_truth_worker.cancelled
    assert state.ground_truth_current
    state.move_handle(4, [0.0, 0.3, 0.1])
    deadline = time.monotonic() + 10
    while not state.ground_truth_worker.running and time.monotonic() < deadline:
        time.sleep(0.001)
    assert state.ground_truth_worker.running
    assert state.undo()
    assert state.wait(60)
    state.poll()
    assert state.ground_truth_current and np.array_equal(state.ground_truth.z, first)
    assert state.ground_truth_worker.cancelled == cancelled + 1
    assert state.redo() and state.wait(60)  # and the redone code is solved again
    state.poll()
    assert state.ground_truth_current and not np.array_equal(state.ground_truth.z, first)
    state.close()


def test_a_late_ground_truth_of_another_code_does_not_replace_the_current_one(files):
    """A solve finishing for a code left behind (an undo back to a solved code while it ran, its cancellation
    arriving too late) is dropped while the ground truth on hand is the current code's."""
    import dataclasses

    state = ViewerState(files["handles"][2], threaded=False)
    state.set_ground_truth(True)
    state.poll()
    current = state.ground_truth
    assert state.ground_truth_current
    stale = dataclasses.replace(current, z=current.z + 0.1, X=current.X + 0.1)
    solver = state._truth
    state.ground_truth_worker.submit(lambda cancelled: (solver, stale))
    state.poll()
    assert state.ground_truth is current and state.ground_truth_current
    state.close()


def test_the_ground_truth_is_solved_once_per_code_and_not_during_a_gesture(files):
    state = ViewerState(files["handles"][2], threaded=False)
    state.set_ground_truth(True)
    state.wait()
    truth, solves = state.ground_truth, state.ground_truth_worker.submitted
    state.set_ground_truth(False)
    state.set_ground_truth(True)  # shown again for the same handles: nothing to solve
    state.wait()
    assert state.ground_truth is truth and state.ground_truth_worker.submitted == solves
    state.set_ground_truth(False)
    state.begin_drag(2)
    state.drag_by([0.0, 0.04, 0.0])
    state.set_ground_truth(True)  # turned on while dragging: solved when the handle is released
    state.wait()
    assert state.ground_truth is truth and state.ground_truth_worker.submitted == solves
    state.end_drag()
    state.wait()
    assert state.ground_truth_current and state.ground_truth_worker.submitted == solves + 1
    state.close()


def test_a_failing_ground_truth_is_said_once_and_turned_off(files, monkeypatch):
    state = ViewerState(files["handles"][2], threaded=False)

    def diverge(z, cancelled):
        raise NJFError("ground truth: ARAP diverged after 3 iterations")

    monkeypatch.setattr(state._truth, "solve", diverge)
    state.move_handle(4, [0.0, 0.05, 0.0])
    state.set_overlay("vertex error")  # turns the ground truth on
    state.wait()
    assert not state.show_ground_truth and state.ground_truth is None
    assert state.overlay is None and state.frame.overlay is None  # it stayed selected, never drawn
    state.move_handle(4, [0.0, 0.05, 0.0])  # not asked again for every later edit
    state.wait()
    assert state.ground_truth_worker.submitted == 1
    assert [(m.level, m.shown) for m in state.messages] == [(ERROR, "ground truth: ARAP diverged after 3 iterations")]
    state.close()


@pytest.mark.parametrize("chunk", [1, 3, 10])
def test_a_ground_truth_stopped_at_the_iteration_cap_says_it_did_not_converge(files, chunk):
    """The cap of the model's data (``max_iterations``), met exactly whatever the iterations between checks (the
    cap was checked between chunks only: a cap of 4 ran 10 iterations with the default chunk of 10, 25 ran 30)."""
    from app.groundtruth import GroundTruthSolver, Problem
    from njf.datagen import ArapEnergyOptions

    scene = dataclasses.replace(files["handles"][2], ground_truth_options=ArapEnergyOptions(energy="spokes",
                                                                                            max_iterations=4))
    state = ViewerState(scene, ViewerOptions(arap_chunk=chunk), threaded=False)
    state.move_handle(4, [0.0, 0.1, 0.0])
    state.set_ground_truth(True)
    state.wait()
    truth = state.ground_truth
    assert state.ground_truth_current and not truth.converged and truth.iterations == 4
    assert [(m.level, m.text) for m in state.messages] == [
        (WARNING, "ground truth: ARAP stopped after 4 iterations without converging")]
    uninterrupted = GroundTruthSolver(Problem.of(scene), chunk=4).solve(state.z())  # the same 4 iterations at once
    assert uninterrupted.iterations == 4 and not uninterrupted.converged
    np.testing.assert_allclose(truth.X, uninterrupted.X, rtol=0, atol=1e-12 * scene.diagonal)
    state.close()


def test_the_ground_truth_on_another_triangulation_moves_each_region_by_its_handles_offset(files):
    """The model's rest positions are its training mesh's region centroids; on another triangulation the regions'
    centroids differ a little, and a region is moved by ``target - rest``, not put with its centroid at the target."""
    from app.groundtruth import GroundTruthSolver, Problem

    scene = retriangulated(files["handles"][2], DECIMATED, EAGER)
    V, offset = scene.mesh.V, np.array([0.0, 0.06, 0.02])
    centroids = np.array([V[h.region].mean(axis=0) for h in scene.handles])
    assert np.abs(centroids - [h.rest for h in scene.handles]).max() > 1e-4 * scene.diagonal  # they differ
    z = scene.rest_code().reshape(-1, 3)
    z[4] += offset
    truth = GroundTruthSolver(Problem.of(scene)).solve(z.ravel())
    assert truth.converged
    for i, h in enumerate(scene.handles):
        np.testing.assert_allclose(truth.X[h.region], V[h.region] + (offset if i == 4 else 0.0), rtol=0, atol=1e-12)
    at_rest = GroundTruthSolver(Problem.of(scene)).solve(scene.rest_code())
    np.testing.assert_allclose(at_rest.X, V, rtol=0, atol=1e-6 * scene.diagonal)  # nothing moves
    assert at_rest.converged


def test_a_cancelled_ground_truth_solve_stops_at_the_next_check(files):
    """Checked between two chunks of iterations: a superseded solve in the ARAP child would otherwise run to the
    end before the child takes the next request."""
    from app.groundtruth import GroundTruthSolver, Problem

    scene = files["handles"][2]
    z = scene.rest_code().reshape(-1, 3)
    z[4] += [0.0, 0.03, 0.0]
    checks = []
    solver = GroundTruthSolver(Problem.of(scene), chunk=1)
    assert solver.solve(z.ravel(), lambda: checks.append(1) or len(checks) > 3) is None and len(checks) == 4
    truth = solver.solve(z.ravel())  # not cancelled: many more iterations
    assert truth.converged and truth.iterations > 10


def test_non_finite_input_is_refused_and_nothing_changes(files):
    """Ctrl+click on an ImGui slider lets a user type ``nan`` or ``inf``: refused with a warning, no undo step."""
    for kind in ("handles", "pose"):
        state = ViewerState(files[kind][2], threaded=False)
        state.wait()
        code, threshold = state.z(), state.threshold
        state.set_threshold(float("nan"))
        state.set_threshold(float("inf"))
        if kind == "handles":
            state.begin_drag(0)
            state.drag_to([0.0, float("nan"), 0.0])
            state.end_drag()
        else:
            state.set_parameter(0, float("nan"))
        state.wait()
        assert state.threshold == threshold and not state.can_undo
        np.testing.assert_array_equal(state.z(), code)
        np.testing.assert_array_equal(state.frame.z, code)
        texts = [m.text for m in state.messages if m.level == WARNING]
        assert "threshold: nan is not finite; kept the previous value" in texts
        assert "threshold: inf is not finite; kept the previous value" in texts
        assert (f"handle {state.scene.handles[0].name}: [0.0, nan, 0.0] is not finite; kept the previous value"
                if kind == "handles" else
                f"{state.scene.parameters[0].name}: nan is not finite; kept the previous value") in texts
        # A slider holding a typed "inf" reports it every frame: one line counted up, not 50 that push out the rest
        before = len(state.messages)
        for _ in range(60):
            state.set_threshold(float("inf"))
        assert len(state.messages) == before + 1
        assert state.messages[-1].shown == "threshold: inf is not finite; kept the previous value (x60)"
        assert state.messages[-2].count == 1 and state.messages[-2].shown == state.messages[-2].text
        state.close()


def test_messages_keep_the_newest_50_lines_and_count_up_only_the_same_line_at_the_same_level(files):
    state = ViewerState(files["default"][2], threaded=False)
    for k in range(60):
        state.say(f"line {k}")
    assert [m.text for m in state.messages] == [f"line {k}" for k in range(10, 60)]  # the oldest 10 pushed out
    state.say("line 59", WARNING)  # the same text as a warning is a line of its own
    state.say("line 59", WARNING)
    assert [(m.level, m.shown) for m in state.messages[-2:]] == [(INFO, "line 59"), (WARNING, "line 59 (x2)")]
    assert len(state.messages) == 50
    state.close()


def test_turning_the_ground_truth_off_turns_off_the_overlay_measured_against_it(files):
    state = ViewerState(files["handles"][2], threaded=False)
    state.move_handle(4, [0.05, 0.1, 0.0])
    state.set_overlay("vertex error")
    state.wait()
    assert state.show_ground_truth and state.frame.overlay is not None
    state.set_ground_truth(False)
    state.wait()
    assert state.overlay is None and state.frame.overlay is None
    state.set_overlay("distortion")
    state.set_ground_truth(True)
    state.set_ground_truth(False)
    assert state.overlay == "distortion"  # an overlay of the prediction alone stays
    state.close()


def test_the_value_under_a_click_is_the_overlays_value_there():
    F = np.array([[0, 1, 2], [2, 1, 3]])
    faces = overlays.Overlay("distortion", np.array([1.5, 7.25]), "faces", (1.0, 10.0), overlays.CMAP, "")
    vertices = overlays.Overlay("vertex error", np.array([0.0, 1.0, 2.0, 3.0]), "vertices", (0.0, 5.0),
                                overlays.CMAP, "")
    assert overlays.value_at(faces, F, 1, np.array([0.2, 0.3, 0.5])) == "face 1: distortion 7.25"
    assert overlays.value_at(vertices, F, 1, np.array([0.2, 0.7, 0.1])) == "vertex 1: vertex error 1"  # nearest corner
    assert overlays.value_at(vertices, F, 1, np.array([0.1, 0.2, 0.7])) == "vertex 3: vertex error 3"


def test_overlays_equal_njf_metrics(files):
    _, model, scene = files["handles"]
    state = ViewerState(scene, threaded=False)
    state.move_handle(4, [0.05, 0.1, 0.0])
    state.set_ground_truth(True)
    state.wait()
    X, X_gt, z = state.frame.X, state.ground_truth.X, state.z()
    mesh, ops = scene.mesh, scene.mesh.ops
    J = mesh.solver.jacobians(X)
    shown = {}
    for name in overlays.OVERLAYS:
        state.set_overlay(name)
        state.wait()
        shown[name] = state.frame.overlay
    np.testing.assert_array_equal(shown["distortion"].values, metrics.distortion(J))
    assert shown["distortion"].vminmax == (1.0, 10.0)
    flips = metrics.inverted_3d(ops.F, X, ops.V)
    np.testing.assert_array_equal(shown["inverted"].values, flips)
    assert state.flips == flips.sum()
    J_gt = mesh.solver.jacobians(X_gt)
    err = shown["jacobian error"].values  # the solved map's jacobians, what eval's L2-J measures (it used the
    # network's R_i = P_i B_i: 0.81 where eval said 0.67 on the shipped pose model)
    np.testing.assert_allclose(err, np.linalg.norm((J - J_gt).reshape(len(J), -1), axis=1), rtol=0, atol=1e-12)
    assert f"L2-J {map_metrics(mesh, X, X_gt, J_gt, full=False)['L2-J']:.4g}" in shown["jacobian error"].summary
    with torch.no_grad():
        R = model.jacobians(mesh, torch.as_tensor(z, dtype=torch.float32)[None])[0].double().numpy()
    assert abs(metrics.l2_j(R, J_gt, ops.areas) - metrics.l2_j(J, J_gt, ops.areas)) > 1e-3  # the two differ
    assert shown["vertex error"].values.mean() == pytest.approx(metrics.l2_v(X, X_gt, ops.masses), rel=1e-12)
    assert f"L2-V {metrics.l2_v(X, X_gt, ops.masses):.4g}" in shown["vertex error"].summary
    state.set_overlay("distortion")
    state.set_threshold(1.05)
    state.wait()
    assert shown["distortion"].vminmax != state.frame.overlay.vminmax
    assert f"{int((metrics.distortion(J) > 1.05).sum())} triangles above 1.05" in state.frame.overlay.summary


def test_a_threshold_at_or_below_1_is_raised_just_above_it(files):
    state = ViewerState(files["handles"][2], threaded=False)
    state.set_overlay("distortion")
    for typed in (0.5, 1.0, -3.0):
        state.set_threshold(typed)
        state.wait()
        assert state.threshold == 1.0 + 1e-6 and state.frame.overlay.vminmax == (1.0, 1.0 + 1e-6)
    state.set_threshold(4)
    assert state.threshold == 4.0
    state.close()


def test_a_colormap_range_belongs_to_the_overlay_it_was_set_for(files):
    state = ViewerState(files["handles"][2], threaded=False)
    state.set_overlay("distortion", "viridis", (1.0, 3.0))
    state.set_overlay("distortion")  # the same overlay again keeps its range
    state.wait()
    assert state.overlay_range == (1.0, 3.0) and state.frame.overlay.vminmax == (1.0, 3.0)
    state.set_overlay("inverted")  # another overlay: its own range, the colormap kept
    state.wait()
    assert state.overlay_range is None and state.frame.overlay.vminmax == (0.0, 1.0)
    assert state.frame.overlay.cmap == "viridis"
    state.close()


def test_every_frame_shown_gets_its_own_fold_over_count(tmp_path, coarse):
    """A larger random network folds the critter, differently for different handles."""
    write_model(tmp_path / "folds.safetensors", *coarse, scale=2.0)
    state = ViewerState(open_scene(model_path=tmp_path / "folds.safetensors", inference=EAGER), threaded=False)
    counts = []
    for delta in ([0.0, 0.0, 0.0], [0.0, 0.3, 0.0], [0.3, 0.0, 0.3]):
        state.move_handle(4, delta)
        state.wait()
        counts.append(state.flips)
        assert state.flips == metrics.inverted_3d(state.scene.mesh.F, state.frame.X, state.scene.mesh.V).sum()
    assert len(set(counts)) > 1 and state.analysis.submitted == 3, counts
    state.close()


def test_a_fold_over_count_that_finishes_after_the_next_frame_is_not_shown_for_it(files, monkeypatch):
    """The counting thread is still counting the previous frame when the next one is shown."""
    from app import state as state_module

    gates, counted, count = [threading.Event(), threading.Event()], [], state_module._count_flips

    def held(scene, X):
        counted.append(X)
        gates[len(counted) - 1].wait(10)
        return count(scene, X)

    def until(condition):
        deadline = time.monotonic() + 30
        while not condition() and time.monotonic() < deadline:
            state.poll()
            time.sleep(0.001)
        assert condition()

    monkeypatch.setattr(state_module, "_count_flips", held)
    state = ViewerState(files["handles"][2], threaded=True)
    until(lambda: len(counted) == 1)  # the first frame shown, its count held up
    state.move_handle(4, [0.0, 0.1, 0.0])
    until(lambda: state.frame.z[13] != state.scene.handles[4].rest[1])  # the second frame shown, its count waits
    gates[0].set()
    until(lambda: len(counted) == 2)  # the first count finished, the second one held up
    state.poll()
    assert state.flips is None
    gates[1].set()
    until(lambda: state.flips is not None)
    mesh = state.scene.mesh
    assert counted[1] is state.frame.X and state.flips == metrics.inverted_3d(mesh.F, state.frame.X, mesh.V).sum()
    state.close()


def test_model_on_another_triangulation_transfers_regions(tmp_path, files):
    from njf.shapes import save_mesh

    V, F = critter(target_faces=4000)
    save_mesh(tmp_path / "other.obj", V, F)
    scene = open_scene(tmp_path / "other.obj", files["handles"][0], inference=EAGER)
    for h in scene.handles:
        anchor = np.array(CRITTER_PARTS[h.name])
        assert len(h.region) > 5 and np.linalg.norm(V[h.region] - anchor, axis=1).max() < 0.12
    scene = open_scene(tmp_path / "other.obj", files["pose"][0], inference=EAGER)  # a pose model takes it too
    assert scene.mesh.ops.n_faces == len(F) and not scene.handles
    save_mesh(tmp_path / "stretched.obj", V * [1.5, 1, 1], F)
    for kind in ("handles", "pose"):
        with pytest.raises(NJFError, match="stretched.obj: not a triangulation of the training surface"):
            open_scene(tmp_path / "stretched.obj", files[kind][0], inference=EAGER)


def test_bad_files_leave_a_message_and_the_scene(tmp_path, files):
    scene = files["handles"][2]
    state = ViewerState(scene, threaded=True)
    state.wait()
    frame = state.frame
    (tmp_path / "junk.safetensors").write_bytes(b"not a model at all")
    (tmp_path / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n")
    wrong_z = tmp_path / "wrong_z.safetensors"
    model = NJF(JacobianMLP(scene.mesh.features.shape[1], 9))
    # 6 handles, 9 inputs: save_model refuses to write this, so it is written as an edited file would be
    write_safetensors(wrong_z, {f"model.{k}": v for k, v in model.state_dict().items()},
                      {"format": FORMAT, "format_version": str(FORMAT_VERSION),
                       "description": json.dumps(describe(model, FeatureOptions(), z=scene.z_spec))})
    with pytest.raises(ModelFileError, match="6 handles make a code of length 18, but the network takes 9"):
        save_model(tmp_path / "refused.safetensors", model, describe(model, FeatureOptions(), z=scene.z_spec))
    pose = files["pose"][2].z_spec  # a pose parameter whose default is outside its range, edited in
    pose = {**pose, "parameters": [{**p, "default": p["max"] + 0.5} for p in pose["parameters"]]}
    model = NJF(JacobianMLP(scene.mesh.features.shape[1], len(pose["parameters"])))
    write_safetensors(tmp_path / "bad_default.safetensors", {f"model.{k}": v for k, v in model.state_dict().items()},
                      {"format": FORMAT, "format_version": str(FORMAT_VERSION),
                       "description": json.dumps(describe(model, FeatureOptions(), z=pose))})
    assert not (tmp_path / "refused.safetensors").exists()
    attempts = [(state.open_path, (str(tmp_path / "missing.obj"),), "missing.obj"),
                (state.open_path, (str(tmp_path / "junk.safetensors"),), "not a model file"),
                (state.open_path, (str(tmp_path / "broken.obj"),), "broken.obj"),
                (state.open_path, (str(wrong_z),), "6 handles make a code of length 18, but the network takes 9"),
                (state.open_path, (str(tmp_path / "bad_default.safetensors"),),
                 "broken pose description in the model file ("),
                (state.open, (None, None, "gigantic"), "unknown resolution"),
                (state.open, (str(tmp_path / "broken.obj"), None, "coarse"),
                 "open a mesh file or the critter at a resolution, not both")]
    for call, args, expected in attempts:
        call(*args)
        assert state.wait(60)
        last = state.messages[-1]
        assert last.level == ERROR and expected in last.text and "\n" not in last.text, last.text
        assert state.scene is scene and state.frame is frame
    state.close()


def test_a_file_opened_again_starts_at_rest(files):
    """Only a triangulation swap keeps the handles and the undo history; opening a model file, even the same one,
    is a new scene."""
    path, _, scene = files["handles"]
    state = ViewerState(scene, ViewerOptions(compile=False), threaded=False)
    state.move_handle(4, [0.0, 0.05, 0.0])
    state.select(2)
    state.open_path(str(path))
    state.wait()
    assert state.scene is not scene and state.messages[-1].text == f"opened {state.scene.label}"
    np.testing.assert_array_equal(state.targets.ravel(), state.scene.rest_code())
    assert state.selected == 0 and not state.can_undo and not state.can_redo
    np.testing.assert_array_equal(state.frame.z, state.scene.rest_code())
    state.close()


def test_a_prediction_that_finishes_after_the_scene_changed_is_not_shown(files, tmp_path, monkeypatch):
    """The prediction thread is still computing the old scene's frame when another file opens."""
    scene = files["handles"][2]
    gate, predict = threading.Event(), scene.predictor.predict
    monkeypatch.setattr(scene.predictor, "predict", lambda z: gate.wait(10) and predict(z))
    save_mesh(tmp_path / "disk.obj", *patch("cap", 200))
    state = ViewerState(scene, threaded=True)  # its first frame is held up
    state.open(tmp_path / "disk.obj", uv="slim")
    assert state.loading_worker.wait(60)
    state.poll()
    assert state.scene is not scene and state.predictions.running
    gate.set()
    assert state.predictions.wait(30)
    state.poll()
    assert state.predictions.ran == 1 and state.frame is None and state.stats.mean("mlp") is None
    state.close()


def test_a_ground_truth_left_over_from_the_previous_scene_is_dropped(files):
    """A solve finished but not yet taken when the mesh is swapped (here: turned off before the swap): it is
    the old mesh's vertices, and with the handles kept it would have passed for the new mesh's."""
    state = ViewerState(files["handles"][2], ViewerOptions(compile=False), threaded=False)
    state.move_handle(4, [0.0, 0.05, 0.0])
    state.set_ground_truth(True)  # solved, left in the worker until the next poll
    state.set_ground_truth(False)
    state.retriangulate(DECIMATED)
    state.poll()
    assert state.scene.label.endswith("decimated") and state.ground_truth is None
    state.set_ground_truth(True)
    state.wait()
    assert state.ground_truth_current and state.ground_truth.X.shape == state.scene.mesh.V.shape
    state.close()


def test_options_reject_unknown_keys_and_bad_values():
    with pytest.raises(OptionsError, match="unknown option.*'handle_size'.*valid options are"):
        options_from_dict(ViewerOptions, {"handle_size": 0.1})
    with pytest.raises(OptionsError, match="ground_truth_layout"):
        ViewerOptions(ground_truth_layout="above")
    assert options_from_dict(ViewerOptions, {"distortion_threshold": 5}).distortion_threshold == 5.0


def test_view_command_parses_and_refuses_a_missing_mesh_before_opening_a_window(tmp_path, monkeypatch):
    import argparse

    from app.cli import add_parser, start
    from njf.errors import MeshError

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    args = parser.parse_args(["view", "--mesh", "m.obj", "--resolution", "fine", "--threads", "1", "--no-compile"])
    assert (args.mesh, args.model, args.resolution, args.threads, args.no_compile) == ("m.obj", None, "fine", 1, True)
    with pytest.raises(SystemExit):
        parser.parse_args(["view", "--resolution", "huge"])
    monkeypatch.setenv("DISPLAY", ":nowhere")  # a display is claimed: the files are checked before the window
    with pytest.raises(MeshError, match="missing.obj: no such file"):
        start(ViewerOptions(compile=False), mesh=tmp_path / "missing.obj")


def test_shipped_default_model_opens_on_the_medium_critter():
    """The default scene: the shipped ARAP model, trained on the coarse critter, on the 20K one."""
    from app.cli import DEFAULT_MODEL
    from app.scene import open_scene
    from njf.inference import InferenceOptions

    scene = open_scene(model_path=DEFAULT_MODEL, resolution="medium", inference=InferenceOptions())
    assert not scene.untrained and scene.mesh.ops.n_faces > 15_000
    assert [h.name for h in scene.handles] == ["foot_fl", "foot_fr", "foot_bl", "foot_br", "head", "tail"]
    assert all(len(r) > 0 for r in scene.regions.values())
    # The panel shows each move as a share of the farthest training move (0.25 of the diagonal), past 100% in colour.
    from njf.checkpoint import load_model
    from njf.operators import bbox_diagonal

    _, _, extras = load_model(DEFAULT_MODEL)
    assert scene.handle_reach == pytest.approx(0.25 * bbox_diagonal(extras["source_vertices"]), rel=1e-12)
    state = ViewerState(scene, threaded=False)
    assert state.handle_move(4) == (0.0, 0.0)
    state.move_handle(4, [0.0, 1.5 * scene.handle_reach, 0.0])
    distance, fraction = state.handle_move(4)
    assert distance == pytest.approx(1.5 * scene.handle_reach) and fraction == pytest.approx(1.5)
    assert state.handle_move(0) == (0.0, 0.0)
    state.close()


def test_no_display_is_said_before_the_scene_is_prepared(monkeypatch):
    """Over ssh without X forwarding the viewer prepared the mesh (seconds at 100K triangles) and only then
    found it had no window to open."""
    import sys as _sys

    import app.cli as cli
    import app.scene as scene_module
    from app import viewer

    def never(*args, **kw):
        raise AssertionError("the scene was prepared before the display was checked")

    monkeypatch.setattr(scene_module, "open_scene", never)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(_sys, "platform", "linux")
    with pytest.raises(NJFError, match=r"no display: neither DISPLAY nor WAYLAND_DISPLAY is set; .* xvfb-run\)$"):
        cli.start(ViewerOptions(), resolution="fine")
    viewer.check_display("openGL_mock")  # a named backend is the caller's choice
    monkeypatch.setenv("WAYLAND_DISPLAY", "wayland-0")
    viewer.check_display()


def test_a_cache_that_cannot_be_written_is_a_warning(tmp_path, monkeypatch):
    """A cache folder that is a file: every open recomputes the WKS, and the messages panel says why."""
    (tmp_path / "file").write_text("x")
    monkeypatch.setenv("NJF_CACHE_DIR", str(tmp_path / "file"))
    state = ViewerState(open_scene(resolution="coarse", inference=inference_options(False)), threaded=False)
    warning, = [m for m in state.messages if m.level == WARNING]
    assert warning.text.startswith("not cached, so the next open computes it again: ")
    assert warning.text.endswith(f"cannot write ({tmp_path / 'file'} is a file, not a folder)")
    state.close()


def test_default_scene_is_the_critter_arap_preset_at_rest(monkeypatch, capsys):
    """A bare ``python main.py`` opens the shipped model on the medium critter, at rest, in the preset's view."""
    import app.cli as cli

    seen = {}
    monkeypatch.setattr(cli, "start", lambda options, *args, **kw: seen.update(options=options, args=args, kw=kw) or 0)
    assert cli.run_default() == 0
    mesh, model, resolution, repair = seen["args"]
    assert mesh is None and Path(model) == cli.DEFAULT_MODEL and resolution == "medium" and not repair
    preset = seen["kw"]["preset"]
    assert next(iter(preset.configurations)) == "rest" and next(iter(preset.views)) == "three-quarter"
    # a bare `view` opened the critter with an untrained model; now it is the same scene, with its options
    parser = argparse.ArgumentParser()
    cli.add_parser(parser.add_subparsers())
    views = {}
    for argv in ([], ["--threads", "1", "--no-compile"], ["--resolution", "fine"], ["--mesh", "m.obj"]):
        args = parser.parse_args(["view", *argv])
        assert args.func(args) == 0
        views[tuple(argv)] = (seen["options"], seen["args"], seen["kw"])
    assert Path(views[()][1][1]) == cli.DEFAULT_MODEL and views[()][2]["preset"] == preset
    options, _, kw = views[("--threads", "1", "--no-compile")]
    assert options.threads == 1 and not options.compile and kw["preset"] == preset
    _, (mesh, model, resolution), kw = views[("--resolution", "fine")]
    assert mesh is None and Path(model) == cli.DEFAULT_MODEL and resolution == "fine" and "preset" not in kw
    assert views[("--mesh", "m.obj")][1][:2] == ("m.obj", None)  # a mesh file: the identity map
    monkeypatch.setattr(cli, "DEFAULT_MODEL", cli.DEFAULT_PRESET / "missing.safetensors")
    capsys.readouterr()
    assert cli.run_default() == 0 and seen["args"] == () and "preset" not in seen["kw"]
    assert capsys.readouterr().err == (f"note: {cli.DEFAULT_MODEL} is missing: the critter opens with the untrained "
                                       f"model (the identity map)\n")  # it said nothing


def test_the_viewer_render_and_shaders_refuse_to_run_outside_the_checkout(monkeypatch, tmp_path, capsys):
    """A non-editable install carries njf/ and app/, not presets/ and shaders/: render said "no such preset
    (shipped presets: none)", shaders wrote into site-packages, the viewer opened the untrained critter."""
    import app
    from njf import cli as njf_cli
    from app import cli, preset, render, shaders

    site = tmp_path / "site-packages"  # where an installed copy's app/ looks for its folders
    monkeypatch.setattr(app, "ROOT", site)
    monkeypatch.setattr(preset, "PRESETS", site / "presets")
    monkeypatch.setattr(cli, "DEFAULT_PRESET", site / "presets" / "critter-arap")
    monkeypatch.setattr(cli, "DEFAULT_MODEL", site / "presets" / "critter-arap" / "model.safetensors")
    monkeypatch.setattr(shaders, "SHADERS", site / "shaders")
    expected = (f"error: {site / 'presets'}: no such folder: the viewer, render and shaders run "
                f"from the project's checkout (pip install -e . there); an installed copy (pip install .) does not "
                f"carry presets/ and shaders/\n")
    commands = (cli.add_parser, render.add_parser, shaders.add_parser)
    # a bare main.py said first that the default model was missing; view --preset, "no such preset"
    for argv in ([], ["view", "--no-compile"], ["view", "--preset", "critter-arap"],
                 ["render", "critter-arap", "--out", str(tmp_path / "r")], ["shaders"]):
        assert njf_cli.main(argv, extra=commands, default=cli.run_default) == 2
        assert capsys.readouterr().err == expected, argv
    assert not (tmp_path / "r").exists()
    assert njf_cli.main(["shaders", "--out", str(tmp_path / "s"), "--size", "16"], extra=commands) == 0  # elsewhere


def test_view_says_it_waits_for_a_compilation_at_exit(monkeypatch, capsys, tmp_path):
    """The window closed while a live path compiles: the interpreter waits for it (leaving it behind aborted the
    process), and the command says why it has not exited yet; nothing is said when none runs."""
    import njf.inference
    from app import cli, recent, viewer

    monkeypatch.setattr(recent, "default_path", lambda: tmp_path / "recent.json")
    for name in ("check_display", "init", "run"):
        monkeypatch.setattr(viewer, name, lambda *a, **k: None)
    for running, said in ((1, True), (0, False)):
        monkeypatch.setattr(njf.inference, "compilations_running", lambda: running)
        assert cli.start(ViewerOptions(compile=False, threads=1), resolution="coarse") == 0
        line = "view: finishing the live path's compilation before exiting (torch.compile cannot be stopped)"
        assert (line in capsys.readouterr().err) is said


def test_a_failed_background_compilation_is_said_once_and_the_frames_stay_eager(monkeypatch):
    """The viewer compiles its live path in the background (the mesh shows at once); a failure arrives after
    the scene opened, as one warning, and the frames go on eager."""
    from njf.inference import InferenceOptions

    release = threading.Event()

    def broken(*a, **k):
        def fail(*a, **k):
            release.wait(60)  # still compiling until the test has seen a frame
            raise RuntimeError("no C++ compiler")
        return fail

    monkeypatch.setattr(torch, "compile", broken)
    assert inference_options(True).background and inference_options(True).compile
    scene = open_scene(resolution="coarse", inference=InferenceOptions(compile=True, background=True))
    state = ViewerState(scene, threaded=False)
    state.poll()
    assert scene.predictor.compiling and state.frame is not None  # a frame before the compilation ended
    assert not state.poll()  # nothing to say while it compiles
    release.set()
    assert not scene.predictor.wait_compiled(60)
    assert state.poll() and not state.poll()
    warnings = [m.text for m in state.messages if m.level == WARNING]
    assert warnings == ["torch.compile failed, running eager (slower): no C++ compiler"]
    state.close()


def test_editing_follows_an_undo_model_under_random_operations(files):
    """Random sequences of moves, drags, resets, undo and redo (hypothesis' state machine) against a plain
    undo/redo model: the targets, what can be undone and redone, and the prediction's code always agree."""
    from hypothesis import settings
    from hypothesis import strategies as st
    from hypothesis.stateful import RuleBasedStateMachine, invariant, rule

    scene = files["handles"][2]
    n = len(scene.handles)
    rest = np.array([h.rest for h in scene.handles])
    handle = st.integers(0, n - 1)
    delta = st.lists(st.floats(-0.1, 0.1, allow_nan=False), min_size=3, max_size=3)

    class Editing(RuleBasedStateMachine):
        def __init__(self):
            super().__init__()
            self.state = ViewerState(scene, ViewerOptions(history=2), threaded=False)
            self.current, self.undone, self.redone = rest.copy(), [], []

        def _edited(self, targets):
            if not np.array_equal(targets, self.current):  # an edit that changes nothing is no undo step
                self.undone = (self.undone + [self.current])[-2:]
                self.redone, self.current = [], targets

        @rule(i=handle, d=delta)
        def move(self, i, d):
            self.state.move_handle(i, d)
            targets = self.current.copy()
            targets[i] = targets[i] + np.asarray(d)
            self._edited(targets)

        @rule(i=handle, steps=st.lists(delta, max_size=4))
        def drag(self, i, steps):
            self.state.begin_drag(i)
            targets = self.current.copy()
            for d in steps:
                self.state.drag_by(d)
                targets[i] = targets[i] + np.asarray(d)
            self.state.end_drag()
            self._edited(targets)

        @rule(i=handle)
        def reset_handle(self, i):
            self.state.reset_handle(i)
            targets = self.current.copy()
            targets[i] = rest[i]
            self._edited(targets)

        @rule()
        def reset(self):
            self.state.reset()
            self._edited(rest.copy())

        def _travel(self, went: bool, source: list, dest: list):
            assert went == bool(source)
            if source:
                dest.append(self.current)
                self.current = source.pop()

        @rule()
        def undo(self):
            self._travel(self.state.undo(), self.undone, self.redone)

        @rule()
        def redo(self):
            self._travel(self.state.redo(), self.redone, self.undone)

        @rule()
        def predict(self):
            self.state.wait()
            assert np.array_equal(self.state.frame.z, self.state.z()) and np.isfinite(self.state.frame.X).all()

        @invariant()
        def agrees(self):
            np.testing.assert_array_equal(self.state.targets, self.current)
            assert (self.state.can_undo, self.state.can_redo) == (bool(self.undone), bool(self.redone))
            np.testing.assert_array_equal(self.state.z(), self.current.reshape(-1))

        def teardown(self):
            self.state.close()

    Editing.TestCase.settings = settings(max_examples=40, stateful_step_count=25, deadline=None)
    Editing.TestCase().runTest()


def test_the_ground_truth_uses_the_energy_of_the_models_data(knight):
    """A model trained on --energy spokes-and-rims data is shown against that energy's ARAP: the spokes, which the
    viewer and render always used, bend the knight by 0.13 of its diagonal with every handle at rest."""
    from app.groundtruth import GroundTruthSolver, Problem
    from njf.datagen import ArapEnergyOptions, PoseOptions
    from njf.evaluate import ground_truth_options

    def options(params, kind="handles"):
        return ground_truth_options({"z": {"kind": kind}, "training": {"dataset": {"params": params}}}, "m")

    assert options({"energy": "spokes-and-rims", "max_displacement": 0.1}) == ArapEnergyOptions(
        energy="spokes-and-rims")
    assert options({}) == ground_truth_options({}, "m") == ArapEnergyOptions(energy="spokes")
    assert ground_truth_options({"training": {"dataset": None}}, "m").energy == "spokes"  # was an AttributeError
    assert options({"core_radius": 0.2, "core_gap": 0.05, "tolerance": 1e-2, "mesh": "critter"}, "pose") == \
        PoseOptions(energy="spokes", core_radius=0.2, core_gap=0.05, tolerance=1e-2)
    with pytest.raises(ModelFileError, match="^m: its training data records the ARAP energy 'rims'; valid energies"):
        options({"energy": "rims"})
    with pytest.raises(ModelFileError, match=r"^m: its training data records settings the generators do not take "
                                             r"\(PoseOptions: core_radius must be finite and > 0, got -1\)$"):
        options({"core_radius": -1}, "pose")
    V, F = knight
    regions = {"low": np.argsort(V[:, 1])[:20], "high": np.argsort(-V[:, 1])[:20]}
    rests = np.array([V[r].mean(axis=0) for r in regions.values()])
    diag = np.linalg.norm(np.ptp(V, axis=0))
    moved = {}
    for energy in ("spokes", "spokes-and-rims"):
        problem = Problem(V, F, "handles", regions, rests, (), ArapEnergyOptions(energy=energy))
        truth = GroundTruthSolver(problem).solve(rests.ravel())
        moved[energy] = np.linalg.norm(truth.X - V, axis=1).max() / diag
    assert moved["spokes-and-rims"] < 1e-4 < 0.01 < moved["spokes"]


def test_the_pose_ground_truth_uses_the_bone_cores_and_tolerance_of_the_models_data(tmp_path):
    """A set made with --core-radius 0.2 --core-gap 0.05 --tolerance 1e-3 was shown against the default cores'
    ARAP to 1e-6: up to 1.5% of the diagonal from the set's own samples (render's ground truth too)."""
    from app.groundtruth import GroundTruthSolver, Problem
    from njf import datagen
    from njf.dataset import Dataset
    from njf.evaluate import ground_truth_options

    mesh = tmp_path / "critter.obj"
    save_mesh(mesh, *critter(target_faces=2000))
    options = {"core_radius": 0.2, "core_gap": 0.05, "tolerance": 1e-3}
    datagen.generate("pose", tmp_path / "set", 1, seed=3, mesh=str(mesh), options=options, progress=False)
    data = Dataset(tmp_path / "set", kind="pose")
    sample = data.sample(data.indices()[0])
    names = tuple(p["name"] for p in data.z_spec["parameters"])
    recorded = ground_truth_options({"z": {"kind": "pose"}, "training": {"dataset": data.spec}}, "m")
    V, F = data.source()
    diag = np.linalg.norm(np.ptp(V, axis=0))
    error = {}
    for which, settings in (("recorded", recorded), ("defaults", None)):
        truth = GroundTruthSolver(Problem(V, F, "pose", {}, np.zeros((0, 3)), names, settings)).solve(sample["z"])
        error[which] = np.linalg.norm(truth.X - sample["X"], axis=1).max() / diag
    assert error["recorded"] < 1e-9 < 1e-3 < error["defaults"]


def test_a_scene_takes_the_ground_truths_energy_from_its_models_data(tmp_path, coarse):
    from app.groundtruth import Problem

    training = {"dataset": {"kind": "arap", "params": {"energy": "spokes-and-rims"}}}
    write_model(tmp_path / "rims.safetensors", *coarse, training=training)
    scene = open_scene(model_path=tmp_path / "rims.safetensors", inference=EAGER)
    assert scene.ground_truth_options.energy == Problem.of(scene).options.energy == "spokes-and-rims"
    write_model(tmp_path / "spokes.safetensors", *coarse)
    spokes = Problem.of(open_scene(model_path=tmp_path / "spokes.safetensors", inference=EAGER))
    assert spokes.options.energy == "spokes"


def test_stats_rates_and_means_over_their_window():
    """The stats panel's numbers: a rate over the last ``window`` intervals (an off-by-one counted one event too
    many and passed every other test), means and peaks over the last ``window`` samples."""
    from app.stats import Stats

    stats = Stats(window=4)
    for k in range(10):  # a frame every 50 ms, then one every 20 ms: the window holds only the fast ones
        stats.tick("frame", now=0.05 * k if k < 6 else 0.25 + 0.02 * (k - 5))
    assert stats.rate("frame") == pytest.approx(50.0, rel=1e-9)
    assert stats.rate("prediction") is None
    stats.tick("prediction", now=1.0)
    assert stats.rate("prediction") is None  # one event is no rate
    for seconds in (0.5, 0.001, 0.002, 0.003, 0.010):
        stats.record("mlp", seconds)
    assert stats.mean("mlp") == pytest.approx(0.004) and stats.peak("mlp") == 0.010
    assert stats.mean("solve") is None
    assert stats.lines() == ["mlp           4.0 ms  (peak 10.0)", "frames               50.0 Hz"]


def test_a_closed_ground_truth_process_starts_no_child(files):
    """A solve taken up after the scene changed (the old solver closed) started a child process no one would close."""
    from app.groundtruth import GroundTruthProcess, Problem

    problem = Problem.of(files["handles"][2])
    solver = GroundTruthProcess(problem)
    solver.close()
    assert solver.solve(problem.rests.ravel()) is None and solver._process is None


def test_wait_gives_up_at_its_timeout_even_while_every_poll_hands_out_work(files, monkeypatch):
    state = ViewerState(files["handles"][2], threaded=False)
    state.wait()
    monkeypatch.setattr(state, "poll", lambda: True)  # inline workers: new work after every poll
    t = time.monotonic()
    with time_limit(10):
        assert state.wait(0.2) is False
    assert time.monotonic() - t < 2.0
    state.close()
