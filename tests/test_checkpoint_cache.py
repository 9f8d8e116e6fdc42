"""Model files (no code execution, clear errors) and the on-disk operator cache."""
import json
import os

import numpy as np
import pytest
import torch

from njf.cache import cache_key, cached
from njf.checkpoint import describe, load_model, read_description, save_model
from njf.errors import ModelFileError
from njf.features import FeatureOptions
from njf.model import NJF, JacobianMLP, PointNetEncoder
from njf.preprocess import prepare


def make_model(z_dim=6, encoder=False):
    torch.manual_seed(0)
    enc = PointNetEncoder(22, code_dim=z_dim) if encoder else None
    m = NJF(JacobianMLP(22, z_dim), enc)
    for p in m.parameters():
        p.data.normal_(0, 0.05)
    return m


@pytest.mark.parametrize("encoder", [False, True])
def test_saved_model_reloads_to_identical_predictions(tmp_path, knight, encoder):
    feats = FeatureOptions(wks_dim=16, n_eigen=24)
    mesh = prepare(*knight, feats, cache_dir=False)
    model = make_model(encoder=encoder)
    z_spec = {"kind": "handles", "handles": [{"name": "a", "rest": [0, 0, 0]}, {"name": "b", "rest": [1, 0, 0]}]}
    desc = describe(model, feats, z_spec, mesh_hash=mesh.hash, metrics={"L2-V": 0.5})
    path = tmp_path / "m.safetensors"
    save_model(path, model, desc, extras={"region.a": np.arange(5)})
    loaded, desc2, extras = load_model(path, z_dim=6)
    assert desc2 == json.loads(json.dumps(desc))
    np.testing.assert_array_equal(extras["region.a"], np.arange(5))
    inp = (torch.randn(1, 1024, 22) if encoder else torch.randn(1, 6))
    a, _ = model.eval()(mesh, inp)
    b, _ = loaded(mesh, inp)
    assert torch.equal(a, b)


def test_model_file_errors(tmp_path):
    model = make_model()
    path = tmp_path / "m.safetensors"
    save_model(path, model, describe(model, FeatureOptions(wks_dim=16)))
    with pytest.raises(ModelFileError, match="length 6, this needs 9"):
        load_model(path, z_dim=9)
    trunc = tmp_path / "trunc.safetensors"
    trunc.write_bytes(path.read_bytes()[: os.path.getsize(path) // 2])
    with pytest.raises(ModelFileError, match="trunc.safetensors"):
        load_model(trunc)
    png = tmp_path / "image.safetensors"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(200))
    with pytest.raises(ModelFileError, match="not a model file"):
        load_model(png)
    with pytest.raises(ModelFileError, match="no such model file"):
        load_model(tmp_path / "missing.safetensors")
    os.mkfifo(tmp_path / "pipe.safetensors")  # was "no such model file" (it exists) for a pipe and a folder
    for other, kind in ((tmp_path / "pipe.safetensors", "not a regular file (a named pipe)"),
                        (tmp_path, "is a directory")):
        with pytest.raises(ModelFileError) as err:
            load_model(other)
        assert str(err.value) == f"{other}: {kind}, not a model file"
    pickle_file = tmp_path / "model.pt"
    torch.save(model.state_dict(), pickle_file)  # a pickle: refused, never unpickled
    with pytest.raises(ModelFileError):
        load_model(pickle_file)


def test_names_that_are_not_printable_are_refused(tmp_path):
    """A handle or pose parameter named "a\\nb" split the one-line errors that name them (found by fuzzing)."""
    model = make_model()
    z = {"kind": "handles", "handles": [{"name": "a\nb", "rest": [0, 0, 0]}, {"name": "c", "rest": [1, 0, 0]}]}
    with pytest.raises(ModelFileError) as err:
        save_model(tmp_path / "m.safetensors", model, describe(model, FeatureOptions(wks_dim=16), z))
    assert "\n" not in str(err.value) and "distinct names of 1 to 64 printable characters" in str(err.value)


def test_hand_edited_description_is_refused(tmp_path):
    from safetensors.torch import load_file, save_file
    model = make_model()
    path = tmp_path / "m.safetensors"
    desc = describe(model, FeatureOptions(wks_dim=16))
    save_model(path, model, desc)
    tensors = load_file(str(path))
    for edit, pattern in (({**desc, "n_layers": 7}, "do not match"), ({**desc, "arch": "resnet"}, "unknown architecture")):
        save_file(tensors, str(path), metadata={"format": "njf-model", "format_version": "1",
                                                 "description": json.dumps(edit)})
        with pytest.raises(ModelFileError, match=pattern):
            load_model(path)
    save_file(tensors, str(path), metadata={"format": "njf-model", "format_version": "99", "description": "{}"})
    with pytest.raises(ModelFileError, match="version '99'"):
        read_description(path)


def test_cache_hit_miss_and_corruption(tmp_path, knight):
    V, F = knight
    cdir = tmp_path / "c"
    a = prepare(V, F, FeatureOptions(wks_dim=8, n_eigen=16), cache_dir=cdir)
    b = prepare(V, F, FeatureOptions(wks_dim=8, n_eigen=16), cache_dir=cdir)
    assert not a.cache_hit and b.cache_hit
    np.testing.assert_array_equal(a.wks, b.wks)
    assert abs(a.ops.laplacian - b.ops.laplacian).max() == 0
    # Other settings are another entry.
    assert not prepare(V, F, FeatureOptions(wks_dim=9, n_eigen=16), cache_dir=cdir).cache_hit
    # A different mesh is another entry.
    assert not prepare(V * 2, F, FeatureOptions(wks_dim=8, n_eigen=16), cache_dir=cdir).cache_hit
    entry = next(p for p in cdir.iterdir() if p.suffix == ".npz")
    for corrupt in (lambda d: d[: len(d) // 3], lambda d: d[:2000] + bytes([d[2000] ^ 0xFF]) + d[2001:], lambda d: b""):
        for p in cdir.iterdir():
            p.write_bytes(corrupt(p.read_bytes()))
        c = prepare(V, F, FeatureOptions(wks_dim=8, n_eigen=16), cache_dir=cdir)
        assert not c.cache_hit
        np.testing.assert_array_equal(c.wks, a.wks)
        assert prepare(V, F, FeatureOptions(wks_dim=8, n_eigen=16), cache_dir=cdir).cache_hit
    assert entry.exists()


def test_a_valid_archive_with_other_arrays_under_the_header_is_a_miss(tmp_path, knight):
    """The checksum in the header, not the zip CRC, vouches for the arrays: an entry rewritten as a well-formed
    ``.npz`` with its original header and other values of the same shapes and dtypes was trusted without it."""
    V, F = knight
    feats, cdir = FeatureOptions(wks_dim=8, n_eigen=16), tmp_path / "c"
    a = prepare(V, F, feats, cache_dir=cdir)
    (entry,) = cdir.glob("*.npz")
    with np.load(entry, allow_pickle=False) as z:
        arrays = {name: z[name] for name in z.files}
    assert json.loads(bytes(arrays["__header__"]).decode())["key"] == entry.stem
    forged = {name: (x if name == "__header__" or x.dtype.kind != "f" else x + 1.0) for name, x in arrays.items()}
    assert forged.keys() == arrays.keys() and not np.array_equal(forged["wks"], arrays["wks"])
    np.savez(entry, **forged)
    with np.load(entry, allow_pickle=False) as z:  # a valid archive: every member passes its CRC
        assert all(np.array_equal(z[n], forged[n]) and z[n].dtype == forged[n].dtype for n in z.files)
    b = prepare(V, F, feats, cache_dir=cdir)
    assert not b.cache_hit
    np.testing.assert_array_equal(b.wks, a.wks)
    np.testing.assert_array_equal(b.ops.masses, a.ops.masses)
    c = prepare(V, F, feats, cache_dir=cdir)  # rebuilt and stored again: the next open is a hit of the true arrays
    assert c.cache_hit
    np.testing.assert_array_equal(c.wks, a.wks)


def test_cache_entry_with_wrong_key_is_not_trusted(tmp_path):
    calls = []

    def build():
        calls.append(1)
        return {"x": np.arange(3)}

    k1, k2 = cache_key("a"), cache_key("b")
    cached(k1, build, tmp_path)
    (tmp_path / f"{k1}.npz").rename(tmp_path / f"{k2}.npz")  # stale: an entry filed under another key
    arrays, hit = cached(k2, build, tmp_path)
    assert not hit and len(calls) == 2


def test_a_model_replaced_while_it_loads_gives_the_file_it_opened(tmp_path, monkeypatch):
    """A training replaces its best model file (atomically) while the viewer loads it: the loader returns the
    weights and training mesh of the file it opened, not the new file's bytes at the old file's offsets
    (what safetensors' torch framework gave: it maps the tensors again by file name)."""
    import shutil
    from pathlib import Path

    from njf import checkpoint

    presets = Path(__file__).resolve().parents[1] / "presets"
    first, other = presets / "critter-arap" / "model.safetensors", presets / "critter-pose" / "model.safetensors"
    path = tmp_path / "model.safetensors"
    shutil.copyfile(first, path)
    describe_open = checkpoint._describe

    def replaced_after_the_header(p, f):
        out = describe_open(p, f)
        shutil.copyfile(other, tmp_path / "new")
        os.replace(tmp_path / "new", path)  # the header of the old file is read; the path is a new file now
        return out

    monkeypatch.setattr(checkpoint, "_describe", replaced_after_the_header)
    model, desc, extras = load_model(path)
    monkeypatch.undo()
    want_model, want_desc, want_extras = load_model(first)
    assert desc == want_desc and extras.keys() == want_extras.keys()
    assert all(np.array_equal(extras[k], want_extras[k]) for k in extras)
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), want_model.state_dict().values()))
