"""njf/dataset.py: the reader's counts, notes, splits and checks, and the atomic sample writer."""
import json
import shutil

import numpy as np
import pytest

from njf import datagen
from njf.dataset import (Dataset, DatasetError, comparable, dropped_path, read_sample, read_uv_sample, sample_path,
                         table1, write_dropped, write_sample, write_uv_sample)
from njf.shapes import save_mesh, sphere

HANDLES = '{"a": [0, 2], "b": [1]}'


@pytest.fixture(scope="module")
def ball_set(tmp_path_factory):
    """A 5-sample ARAP set on a 42-vertex icosphere with two handles (fast; read only: copy before changing it)."""
    root = tmp_path_factory.mktemp("ball")
    save_mesh(root / "ball.obj", *sphere(1))
    out = root / "set"
    datagen.generate("arap", out, 5, seed=1, mesh=str(root / "ball.obj"), handles=HANDLES,
                     options={"tolerance": 1e-4, "max_displacement": 0.05}, progress=False)
    assert len(Dataset(out).indices()) == 5
    return out


@pytest.fixture
def copy(ball_set, tmp_path):
    out = tmp_path / "set"
    shutil.copytree(ball_set, out)
    return out


def test_the_sample_reader_checks_the_vertex_count(tmp_path):
    path = tmp_path / "000000.npz"
    write_sample(path, np.zeros(3), np.ones((4, 3)), 5, 1e-7, 0.5)
    assert read_sample(path, 3, 4)["X"].shape == (4, 3)
    for n in (3, 5):
        with pytest.raises(DatasetError, match=rf"z has shape \(3,\) and X \(4, 3\), expected \(3,\) and \({n}, 3\)"):
            read_sample(path, 3, n)


def test_sample_files_beyond_count_are_not_the_sets(copy):
    """Indices ``0 .. count - 1`` only: a stray sample 9 (or its drop record) of a 5-sample set is not listed or counted."""
    shutil.copy(sample_path(copy, 0), sample_path(copy, 9))
    write_dropped(dropped_path(copy, 12), "later")
    data = Dataset(copy)
    assert list(data.indices()) == [0, 1, 2, 3, 4] and data.dropped() == 0
    manifest = data.manifest()
    assert (manifest["n_ok"], manifest["n_dropped"], manifest["n_missing"], manifest["n_corrupt"]) == (5, 0, 0, 0)
    assert [r["index"] for r in manifest["samples"]] == [0, 1, 2, 3, 4]


def test_the_unfinished_note_counts_dropped_samples_as_finished(copy):
    data = Dataset(copy)
    assert data.unfinished_note() is None
    sample_path(copy, 1).unlink()
    write_dropped(dropped_path(copy, 1), "not converged")
    assert data.unfinished_note() is None  # dropped: finished, not missing
    sample_path(copy, 3).unlink()
    assert data.unfinished_note() == (f"{copy}: 4 of its 5 samples are finished, 1 not generated yet (rerun generate "
                                      "to finish them); using the 3 there")
    for k in (0, 2, 4):
        sample_path(copy, k).unlink()
    assert data.unfinished_note() is None  # nothing written: nothing to use, the caller says so


def test_a_corrupt_sample_is_corrupt_not_missing(copy):
    path = sample_path(copy, 2)
    path.write_bytes(path.read_bytes()[:60])
    write_dropped(dropped_path(copy, 4), "x")
    sample_path(copy, 4).unlink()
    dropped_path(copy, 3).write_text('{"why": "no reason"}')
    sample_path(copy, 3).unlink()
    manifest = Dataset(copy).manifest()
    assert (manifest["n_ok"], manifest["n_dropped"], manifest["n_missing"], manifest["n_corrupt"]) == (2, 1, 0, 2)
    assert manifest["missing"] == [] and [r["index"] for r in manifest["corrupt"]] == [2, 3]
    assert manifest["dropped"] == [{"index": 4, "reason": "x"}]
    assert "corrupt dropped-sample record" in manifest["corrupt"][1]["error"]


def test_the_manifest_summarises_the_solver_records(copy):
    data = Dataset(copy)
    for k, (iterations, rel) in enumerate([(1, 1e-5), (2, 3e-7), (10, 2e-6), (3, 4e-5), (4, 1e-9)]):
        s = data.sample(k)
        write_sample(sample_path(copy, k), s["z"], s["X"], iterations, rel, 0.5)
    manifest = data.manifest()
    assert manifest["iterations"] == {"min": 1, "median": 3.0, "max": 10}
    assert manifest["rel_change_max"] == 4e-5
    assert manifest["samples"][2] == {"index": 2, "iterations": 10, "rel_change": 2e-6, "energy": 0.5}


@pytest.mark.parametrize("fraction, seed", [(0.3, 0), (0.5, 4), (0.2, 1)])
def test_the_split_is_the_documented_permutation(copy, fraction, seed):
    """The first round(val_fraction * count) of np.random.default_rng(seed).permutation(count) are validation."""
    sample_path(copy, 1).unlink()
    train, val = Dataset(copy).split(fraction, seed)
    chosen = set(np.random.default_rng(seed).permutation(5)[:round(fraction * 5)].tolist())
    assert val.tolist() == sorted(chosen - {1}) and train.tolist() == sorted({0, 2, 3, 4} - chosen)


def test_table1():
    assert table1([0, 1, 5, 2], [0, 3, 0, 1]) == {"avg_d10": 2.0, "med_d10": 1.5, "avg_flips": 1.0,
                                                  "flipped_percent": 50.0}


def test_a_failed_write_leaves_the_previous_sample_and_no_temporary(tmp_path, monkeypatch):
    """Every file is written atomically: a write that fails half-way (after the first array) leaves the sample that
    was there, readable, and nothing else."""
    path = tmp_path / "000000.npz"
    write_sample(path, np.zeros(3), np.ones((4, 3)), 5, 1e-7, 0.5)
    before = path.read_bytes()
    real, calls = np.lib.format.write_array, []

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        return real(*args, **kwargs)

    monkeypatch.setattr(np.lib.format, "write_array", failing)
    with pytest.raises(OSError):
        write_sample(path, np.ones(3), np.zeros((4, 3)), 6, 1e-7, 0.5)
    monkeypatch.undo()
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["000000.npz"]
    assert read_sample(path, 3, 4)["iterations"] == 5


@pytest.mark.parametrize("edit, problem", [
    ({"seed": -1}, "seed"), ({"count": True}, "count"), ({"seed": False}, "seed"),
])
def test_the_description_refuses_a_negative_seed_and_booleans(copy, edit, problem):
    spec = json.loads((copy / "dataset.json").read_text())
    (copy / "dataset.json").write_text(json.dumps({**spec, **edit}))
    with pytest.raises(DatasetError, match=rf"corrupt data set description \(missing or mistyped .*{problem}"):
        Dataset(copy)


def test_a_handle_of_the_source_s_vertex_count_is_refused(copy):
    spec = json.loads((copy / "dataset.json").read_text())
    n = len(Dataset(copy).source()[0])
    spec["z"]["handles"][1]["region"] = [n]
    (copy / "dataset.json").write_text(json.dumps(spec))
    with pytest.raises(DatasetError, match=rf"handle 'b' has vertex indices outside 0\.\.{n - 1} of source\.obj"):
        Dataset(copy).source()


def test_a_pose_default_outside_its_range_is_refused(tmp_path):
    spec = {"format": "njf-dataset", "version": 1, "kind": "pose", "source": "source.obj", "mesh_hash": "0" * 64,
            "z": {"kind": "pose", "parameters": [{"name": "bend", "min": -1, "max": 1, "default": 0}]},
            "params": {}, "seed": 1, "count": 2}
    (tmp_path / "dataset.json").write_text(json.dumps(spec))
    assert Dataset(tmp_path).z_dim == 1
    spec["z"]["parameters"][0]["default"] = 2
    (tmp_path / "dataset.json").write_text(json.dumps(spec))
    with pytest.raises(DatasetError, match="min <= default <= max"):
        Dataset(tmp_path)


def test_the_uv_reader_refuses_a_face_index_of_the_vertex_count(tmp_path):
    rng = np.random.default_rng(0)
    arrays = {"V": rng.random((4, 3)), "F": np.array([[0, 1, 2], [0, 2, 3]]), "UV": rng.random((4, 2)),
              "points": rng.random((8, 56)), "iterations": 3, "rel_change": 1e-7, "energy": 4.0, "energy_init": 5.0,
              "distortion_max": 1.5, "distortion_gt": 0, "flips": 0, "source": "critter:1000", "seed_face": 2,
              "radius": 0.1}
    path = tmp_path / "000000.npz"
    write_uv_sample(path, arrays)
    assert read_uv_sample(path, (8, 56))["F"].max() == 3
    write_uv_sample(path, {**arrays, "F": np.array([[0, 1, 2], [0, 2, 4]])})
    with pytest.raises(DatasetError, match=r"face indices outside 0\.\.3"):
        read_uv_sample(path, (8, 56))


def test_a_file_sources_hash_is_compared_a_procedural_ones_is_not():
    spec = {"kind": "uv", "sources": [{"label": "cat.obj", "hash": "a", "faces": 3},
                                      {"label": "critter:1000", "hash": "b", "faces": 4}]}
    assert comparable(spec)["sources"] == [{"label": "cat.obj", "hash": "a", "faces": 3},
                                           {"label": "critter:1000", "faces": 4}]
