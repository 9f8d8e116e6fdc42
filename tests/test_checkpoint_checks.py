"""The model file's mesh arrays: the training mesh's faces and the handle regions must index its
vertices; the first index past the last vertex is refused on load (the last one is accepted)."""
import json

import numpy as np
import pytest
import torch

from njf.checkpoint import FORMAT, FORMAT_VERSION, describe, load_model, save_model, write_safetensors
from njf.errors import ModelFileError
from njf.features import FeatureOptions
from tests.test_checkpoint_cache import make_model

V = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
F = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)
Z = {"kind": "handles", "handles": [{"name": "a", "rest": [0, 0, 0]}, {"name": "b", "rest": [1, 0, 0]}]}


def _saved(tmp_path, refused: str | None = None, **extras):
    """A model file with these extras, written as :func:`save_model` writes one but past its checks (a file edited
    by hand). ``refused``: the message ``save_model`` gives for it, which writes nothing then (else it writes it)."""
    model = make_model()
    desc = describe(model, FeatureOptions(wks_dim=16), Z)
    extras = {"source_vertices": V, "source_faces": F, **extras}
    path, checked = tmp_path / "m.safetensors", tmp_path / "checked.safetensors"
    write_safetensors(path, {**{f"model.{k}": v for k, v in model.state_dict().items()},
                             **{f"extra.{k}": torch.as_tensor(v) for k, v in extras.items()}},
                      {"format": FORMAT, "format_version": str(FORMAT_VERSION), "description": json.dumps(desc)})
    if refused:
        with pytest.raises(ModelFileError, match=refused):
            save_model(checked, model, desc, extras)
        assert not checked.exists()
    else:
        save_model(checked, model, desc, extras)
        assert load_model(checked)[1] == desc
    return path


@pytest.mark.parametrize("last, refused", [(3, False), (4, True)])
def test_training_faces_must_index_the_training_vertices(tmp_path, last, refused):
    message = r"broken training mesh \(extra.source_vertices must be finite"
    path = _saved(tmp_path, message if refused else None,
                  source_faces=np.array([[0, 1, 2], [0, 2, last]], dtype=np.int64))
    if refused:
        with pytest.raises(ModelFileError, match=message):
            load_model(path)
    else:
        assert load_model(path)[2]["source_faces"].max() == 3


@pytest.mark.parametrize("last, refused", [(3, False), (4, True)])
def test_handle_regions_must_index_the_training_vertices(tmp_path, last, refused):
    message = r"broken handle region extra.region.a \(a non-empty list"
    path = _saved(tmp_path, message if refused else None, **{"region.a": np.array([0, last], dtype=np.int64)})
    if refused:
        with pytest.raises(ModelFileError, match=message):
            load_model(path)
    else:
        np.testing.assert_array_equal(load_model(path)[2]["region.a"], [0, 3])


def test_training_vertices_must_be_finite(tmp_path):
    path = _saved(tmp_path, r"broken training mesh",
                  source_vertices=np.where(np.arange(12).reshape(4, 3) == 5, np.nan, V))
    with pytest.raises(ModelFileError, match=r"broken training mesh"):
        load_model(path)


@pytest.mark.parametrize("case", ["another code size", "a NaN weight", "half a training mesh", "no architecture",
                                  "an unknown architecture", "no object"])
def test_save_model_writes_no_file_that_load_model_refuses(tmp_path, case):
    """The module's promise, "save_model runs the same checks": these were written and then refused on load
    (weights for a 9-number code under a 6-number description, a NaN bias, the training vertices without their
    faces), or ended in KeyError 'arch' and TypeError instead of one ModelFileError line."""
    model = make_model()
    desc = describe(model, FeatureOptions(wks_dim=16), Z)
    extras = None
    if case == "another code size":
        desc = describe(make_model(z_dim=9), FeatureOptions(wks_dim=16), {"kind": "raw"})
    elif case == "a NaN weight":
        with torch.no_grad():
            model.net.last.bias[0] = float("nan")
    elif case == "half a training mesh":
        extras = {"source_vertices": V}
    elif case == "no architecture":
        desc = {k: v for k, v in desc.items() if k != "arch"}
    elif case == "an unknown architecture":
        desc = {**desc, "arch": "transformer"}
    else:
        desc = [desc]
    message = {"another code size": r"weights do not match the description \(.*first.weight has shape",
               "a NaN weight": r"non-finite weights in model.net.last.bias$",
               "half a training mesh": r"holds only one of extra.source_vertices and extra.source_faces$",
               "no architecture": r"broken model description \(unknown architecture None\)$",
               "an unknown architecture": r"broken model description \(unknown architecture 'transformer'\)$",
               "no object": r"broken model description \(a JSON list, not an object\)$"}[case]
    path = tmp_path / "m.safetensors"
    with pytest.raises(ModelFileError, match=r"^" + str(path).replace(".", r"\.") + ": " + message):
        save_model(path, model, desc, extras)
    assert not path.exists()
