"""Cache entries: the checksum vouches for names, dtypes and shapes; the key carries the format version."""
import json

import numpy as np
import pytest

from njf import cache
from njf.cache import cache_key, cached, load_entry, save_entry


def rewrite(path, edit):
    """Rewrite an entry as a valid .npz with its original header and ``edit(arrays)`` as the other members."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {name: z[name] for name in z.files}
    header = arrays.pop("__header__")
    np.savez(path, __header__=header, **edit(arrays))


@pytest.mark.parametrize("forgery", ["dtype", "shape", "name"])
def test_an_entry_whose_arrays_keep_their_bytes_but_not_their_meaning_is_a_miss(tmp_path, forgery):
    """Same bytes under another dtype (float64 read as int64), another shape or another name: not the entry."""
    path = tmp_path / "e.npz"
    x = np.linspace(0.0, 1.0, 6)
    save_entry(path, "k", {"x": x, "y": np.arange(4)})
    assert load_entry(path, "k")["x"].tolist() == x.tolist()
    edit = {"dtype": lambda a: {**a, "x": a["x"].view(np.int64)},
            "shape": lambda a: {**a, "x": a["x"].reshape(2, 3)},
            "name": lambda a: {"w": a["x"], "y": a["y"]}}[forgery]  # w sorts before y as x did
    rewrite(path, edit)
    assert load_entry(path, "k") is None


def test_a_header_that_is_not_utf8_is_a_miss(tmp_path):
    path = tmp_path / "e.npz"
    save_entry(path, "k", {"x": np.arange(3.0)})
    with np.load(path, allow_pickle=False) as z:
        x = z["x"]
    np.savez(path, __header__=np.frombuffer(b'{"key": "\xff\xfe"}', dtype=np.uint8), x=x)
    assert load_entry(path, "k") is None
    arrays, hit = cached("k", lambda: {"x": np.arange(3.0)}, tmp_path / "c")
    assert not hit


def test_a_new_format_version_is_a_new_key(monkeypatch, tmp_path):
    """Entries of an older layout (FORMAT_VERSION 1 pinned other vertices) are never read as the current one's."""
    old = cache_key("prepared", "h", {"wks_dim": 8})
    calls = []
    cached(old, lambda: calls.append(1) or {"x": np.arange(2)}, tmp_path)
    monkeypatch.setattr(cache, "FORMAT_VERSION", cache.FORMAT_VERSION + 1)
    new = cache_key("prepared", "h", {"wks_dim": 8})
    assert new != old
    arrays, hit = cached(new, lambda: calls.append(1) or {"x": np.arange(2)}, tmp_path)
    assert not hit and len(calls) == 2
    with np.load(tmp_path / f"{new}.npz", allow_pickle=False) as z:
        assert json.loads(bytes(z["__header__"]).decode())["version"] == cache.FORMAT_VERSION


@pytest.mark.parametrize("header", [b"[1]", b"null", b"7", b'"text"'])
def test_a_header_that_is_json_but_not_an_object_is_a_miss(tmp_path, header):
    """load_entry called header.get on whatever JSON the header held: [1], null, a number or a string raised
    AttributeError, through cached() and prepare, instead of being a miss that is rebuilt."""
    key = cache_key("not an object")
    path = tmp_path / f"{key}.npz"
    np.savez(path, __header__=np.frombuffer(header, dtype=np.uint8), x=np.arange(3.0))
    assert load_entry(path, key) is None
    arrays, hit = cached(key, lambda: {"x": np.arange(4.0)}, tmp_path)
    assert not hit and arrays["x"].tolist() == [0.0, 1.0, 2.0, 3.0]
