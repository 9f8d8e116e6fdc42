"""The model file's mesh arrays: the training mesh's faces and the handle regions must index its
vertices; the first index past the last vertex is refused on load (the last one is accepted)."""
import numpy as np
import pytest

from njf.checkpoint import describe, load_model, save_model
from njf.errors import ModelFileError
from njf.features import FeatureOptions
from tests.test_checkpoint_cache import make_model

V = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
F = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)
Z = {"kind": "handles", "handles": [{"name": "a", "rest": [0, 0, 0]}, {"name": "b", "rest": [1, 0, 0]}]}


def _saved(tmp_path, **extras):
    model = make_model()
    path = tmp_path / "m.safetensors"
    save_model(path, model, describe(model, FeatureOptions(wks_dim=16), Z),
               extras={"source_vertices": V, "source_faces": F, **extras})
    return path


@pytest.mark.parametrize("last, refused", [(3, False), (4, True)])
def test_training_faces_must_index_the_training_vertices(tmp_path, last, refused):
    path = _saved(tmp_path, source_faces=np.array([[0, 1, 2], [0, 2, last]], dtype=np.int64))
    if refused:
        with pytest.raises(ModelFileError, match=r"broken training mesh \(extra.source_vertices must be finite"):
            load_model(path)
    else:
        assert load_model(path)[2]["source_faces"].max() == 3


@pytest.mark.parametrize("last, refused", [(3, False), (4, True)])
def test_handle_regions_must_index_the_training_vertices(tmp_path, last, refused):
    path = _saved(tmp_path, **{"region.a": np.array([0, last], dtype=np.int64)})
    if refused:
        with pytest.raises(ModelFileError, match=r"broken handle region extra.region.a \(a non-empty list"):
            load_model(path)
    else:
        np.testing.assert_array_equal(load_model(path)[2]["region.a"], [0, 3])


def test_training_vertices_must_be_finite(tmp_path):
    path = _saved(tmp_path, source_vertices=np.where(np.arange(12).reshape(4, 3) == 5, np.nan, V))
    with pytest.raises(ModelFileError, match=r"broken training mesh"):
        load_model(path)
