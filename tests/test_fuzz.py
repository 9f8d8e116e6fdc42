"""Property tests and fuzzing of everything that reads user files.

* The mesh loader over mutated, truncated and garbage OBJ/OFF/PLY/STL/GLB bytes: every input
  loads to well-formed arrays or raises :class:`njf.errors.MeshError` with one line naming the
  file, within a time limit. ``NJF_FUZZ_INPUTS`` sets how many inputs (default 1500; the
  README records a larger run).
* Mesh validation: counts do not depend on the order of vertices and faces; saving and
  loading keeps a mesh.
* File formats: data set samples and ``dataset.json``, model files (safetensors weights and
  their JSON description) and operator cache entries, mutated at random, are refused with
  their own error type or read back exactly; nothing else is ever raised.
* Presets: any value of a shipped ``preset.json`` replaced by random JSON is refused with one
  line or loads with models that fit.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from njf.cache import load_entry, save_entry
from njf.checkpoint import describe, load_model, save_model
from njf.dataset import Dataset, DatasetError, read_sample, read_spec, write_json, write_sample
from njf.errors import MeshError, ModelFileError, NJFError
from njf.features import FeatureOptions
from njf.mesh import load_checked, mesh_hash, read_mesh, validate_mesh
from njf.model import NJF, JacobianMLP
from njf.shapes import save_mesh, sphere

from conftest import time_limit

BAD = Path(__file__).resolve().parents[1].parent / "shared" / "meshes" / "bad"
SHARED_SEEDS = ("cgal/fused_vertices.off", "cgal/non_manifold_face_graph.off", "geometry-central/triple_vierbein.obj",
                "libigl-unit-tests/degenerated.obj", "trimesh/soup.stl", "common-3d-test-models/suzanne.obj")
TOKENS = (b"nan", b"inf", b"-1", b"0", b"1e999", b"99999999999999999999", b"-9223372036854775809", b"a", b"1/2/3",
          b"//", b"", b"3.5", b"-0", b"4294967295", b"\xff\xfe", b"\n", b"f", b"v", b"#")
DEFAULT_INPUTS = 1500


# ---------------------------------------------------------------------------
# The mesh loader fuzz


def seed_files(folder: Path) -> dict[str, bytes]:
    """Small meshes in every format the loader reads (procedural) plus small files of the collection."""
    import trimesh

    V, F = sphere(1)
    mesh = trimesh.Trimesh(V, F, process=False)
    save_mesh(folder / "s.obj", V, F)
    seeds = {
        "s.obj": (folder / "s.obj").read_bytes(),
        "s.off": ("OFF\n%d %d 0\n" % (len(V), len(F)) + "".join("%.6f %.6f %.6f\n" % tuple(v) for v in V)
                  + "".join("3 %d %d %d\n" % tuple(f) for f in F)).encode(),
        "s_ascii.ply": trimesh.exchange.ply.export_ply(mesh, encoding="ascii"),
        "s_binary.ply": trimesh.exchange.ply.export_ply(mesh, encoding="binary"),
        "s_ascii.stl": trimesh.exchange.stl.export_stl_ascii(mesh).encode(),
        "s_binary.stl": trimesh.exchange.stl.export_stl(mesh),
        "s.glb": mesh.export(file_type="glb"),
    }
    for rel in SHARED_SEEDS:
        if (BAD / rel).exists():
            seeds[Path(rel).name] = (BAD / rel).read_bytes()
    return seeds


def mutate(data: bytes, rng: np.random.Generator) -> bytes:
    """One random corruption of ``data``: truncation, byte flips, inserted, deleted or repeated chunks,
    a number or word replaced (huge, negative, non-finite, not a number), a header count changed, or garbage."""
    n = len(data)
    kind = int(rng.integers(9))
    pos = int(rng.integers(n + 1))
    span = int(rng.integers(1, max(2, n // 8)))
    if kind == 0:  # truncated
        return data[:pos]
    if kind == 1:  # bytes flipped
        out = bytearray(data)
        for i in rng.integers(0, max(n, 1), size=int(rng.integers(1, 9))):
            if n:
                out[i] = int(rng.integers(256))
        return bytes(out)
    if kind == 2:  # random bytes inserted
        return data[:pos] + rng.bytes(span) + data[pos:]
    if kind == 3:  # a chunk deleted
        return data[:pos] + data[pos + span:]
    if kind == 4:  # a chunk repeated
        return data[:pos + span] + data[pos:pos + span] + data[pos + span:]
    if kind in (5, 6):  # a token replaced; kind 6 aims at the header
        tokens = data.split(b" ") if kind == 5 else data[:300].split(b" ") + [data[300:]]
        i = int(rng.integers(len(tokens)))
        tokens[i] = TOKENS[int(rng.integers(len(TOKENS)))] + (b"\n" if tokens[i].endswith(b"\n") else b"")
        return b" ".join(tokens)
    if kind == 7:  # lines shuffled (text) or blocks swapped (binary)
        lines = data.split(b"\n")
        order = rng.permutation(len(lines))
        return b"\n".join(lines[i] for i in order)
    return rng.bytes(int(rng.integers(0, 4096)))  # garbage


class _Records(logging.Handler):
    """Collects what a library logs (a trimesh warning goes to stderr with a traceback)."""

    def __init__(self):
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record):
        self.records.append(record)


@contextlib.contextmanager
def library_logs(name: str = "trimesh"):
    """Yield the list of records logged under ``name`` meanwhile."""
    handler = _Records()
    logger = logging.getLogger(name)
    logger.addHandler(handler)
    try:
        yield handler.records
    finally:
        logger.removeHandler(handler)


def check_loader(path: Path) -> str:
    """Load ``path`` as the commands do; returns ``"loaded"``, ``"repaired"`` or ``"refused"``, or fails the test.

    Nothing may be logged or warned by the readers or their libraries either: it would reach the user's terminal.
    """
    with library_logs() as records, warnings.catch_warnings(record=True) as warned:
        warnings.simplefilter("always")
        outcome = _load_as_commands_do(path)
    assert not records, f"{path.name}: trimesh logged {records[0].getMessage()!r}"
    assert not warned, f"{path.name}: warning {warned[0].message}"
    return outcome


def _load_as_commands_do(path: Path) -> str:
    try:
        with time_limit(10):
            V, F, n_poly = read_mesh(path)
            report = validate_mesh(V, F, path.name, n_poly)
            assert V.dtype == np.float64 and V.ndim == 2 and V.shape[1] == 3 and V.flags.c_contiguous
            assert F.dtype == np.int64 and F.ndim == 2 and F.shape[1] == 3 and len(F) > 0 and n_poly >= 0
            V2, F2, after, repaired = load_checked(path, repair=True)
            assert not after.blocking and F2.min() >= 0 and F2.max() < len(V2) and np.isfinite(V2).all()
            return "repaired" if repaired.changed or report.blocking else "loaded"
    except MeshError as err:
        text = str(err)
        assert "\n" not in text and path.name in text, f"{path.name}: {text!r}"
        return "refused"


def fuzz_loader(inputs: int, seed: int, folder: Path) -> dict[str, int]:
    """Run ``inputs`` mutated files through :func:`check_loader`; counts of each outcome and the slowest input."""
    seeds = seed_files(folder)
    names = sorted(seeds)
    rng = np.random.default_rng(seed)
    counts = {"loaded": 0, "repaired": 0, "refused": 0}
    slowest = 0.0
    for i in range(inputs):
        name = names[i % len(names)]
        data = seeds[name]
        for _ in range(int(rng.integers(1, 4))):  # up to three corruptions on top of each other
            data = mutate(data, rng)
        path = folder / f"fuzz{i % 2}{Path(name).suffix}"
        path.write_bytes(data)
        t = time.perf_counter()
        try:
            counts[check_loader(path)] += 1
        except BaseException:
            (folder / f"failing{Path(name).suffix}").write_bytes(data)  # kept to reproduce
            raise
        slowest = max(slowest, time.perf_counter() - t)
    return {**counts, "inputs": inputs, "slowest_ms": round(1000 * slowest)}


def test_mesh_loader_fuzz(tmp_path):
    """Every mutated input loads, repairs or is refused with one line naming the file; none hangs."""
    inputs = int(os.environ.get("NJF_FUZZ_INPUTS", DEFAULT_INPUTS))
    result = fuzz_loader(inputs, seed=2026, folder=tmp_path)
    print(f"mesh loader fuzz: {result}")
    assert sum(result[k] for k in ("loaded", "repaired", "refused")) == inputs
    # both sides hit (5% each: with the collection's seeds 11% of the inputs load or repair, with the
    # procedural seeds alone, as on a clone without ../shared, 9%)
    assert result["refused"] > inputs // 20 and result["loaded"] + result["repaired"] > inputs // 20


def test_unmutated_seeds_load(tmp_path):
    """The seeds themselves: the procedural ones load unchanged in every format."""
    seeds = seed_files(tmp_path)
    for name, data in seeds.items():
        (tmp_path / name).write_bytes(data)
        if name.startswith(("s.", "s_")):
            V, F, _ = read_mesh(tmp_path / name)
            assert len(F) == 80 and len(V) == 42, name  # STL too: its 240 corners merge into the 42 vertices


# ---------------------------------------------------------------------------
# Mesh validation properties


@st.composite
def meshes(draw):
    """Small meshes with shared, repeated, degenerate and out-of-range faces."""
    n = draw(st.integers(1, 9))
    V = np.array(draw(st.lists(st.sampled_from([0.0, 1.0, -1.0, 0.5, 2.0, np.nan]), min_size=3 * n,
                               max_size=3 * n))).reshape(n, 3)
    m = draw(st.integers(1, 14))
    F = np.array(draw(st.lists(st.integers(-1, n), min_size=3 * m, max_size=3 * m)), dtype=np.int64).reshape(m, 3)
    return V, F


@settings(max_examples=300, deadline=None)
@given(meshes(), st.randoms(use_true_random=False))
def test_validation_does_not_depend_on_element_order(mesh, random):
    """Relabelling vertices and reordering faces (and their corners, cyclically) changes no count."""
    V, F = mesh
    perm = np.array(random.sample(range(len(V)), len(V)))  # new index of each old vertex
    inverse = np.argsort(perm)
    order = np.array(random.sample(range(len(F)), len(F)))
    F2 = F[order]
    in_range = (F2 >= 0) & (F2 < len(V))
    F2 = np.where(in_range, perm[np.clip(F2, 0, len(V) - 1)], F2)
    F2 = np.roll(F2, random.randrange(3), axis=1)  # cyclic: keeps each face's orientation
    a, b = validate_mesh(V, F), validate_mesh(V[inverse], F2)
    assert {k: v for k, v in vars(a).items() if k != "name"} == {k: v for k, v in vars(b).items() if k != "name"}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, 2), st.floats(-1e3, 1e3), st.sampled_from([".obj", ".ply"]), st.integers(0, 2**31),
       st.integers(-15, 15))
def test_saved_meshes_load_back(tmp_path, subdivisions, offset, suffix, seed, exponent):
    """save_mesh then load: faces and vertices exactly, at any scale, same report. (trimesh's OBJ export
    rounded to 8 decimals: a sphere 1e-8 across came back as zero-area faces.)"""
    V, F = sphere(subdivisions)
    V = (V * np.random.default_rng(seed).uniform(0.1, 10.0) + offset) * 10.0 ** exponent
    path = tmp_path / f"m{suffix}"
    save_mesh(path, V, F)
    V2, F2, report, _ = load_checked(path)
    np.testing.assert_array_equal(F2, F)
    np.testing.assert_array_equal(V2, V)
    assert report.ok and report.components == 1 and report.boundary_loops == 0


# ---------------------------------------------------------------------------
# Data set files


finite = st.floats(-1e6, 1e6, allow_nan=False)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(1, 12), st.integers(1, 30), st.data())
def test_sample_files_round_trip_and_corruption_is_caught(tmp_path, z_dim, n, data):
    """write_sample/read_sample are exact and byte-reproducible; a mutated file reads back exactly or is refused."""
    z = np.array(data.draw(st.lists(finite, min_size=z_dim, max_size=z_dim)))
    X = np.array(data.draw(st.lists(finite, min_size=3 * n, max_size=3 * n))).reshape(n, 3)
    iterations, energy = data.draw(st.integers(0, 10**6)), data.draw(st.floats(0, 1e9))
    path = tmp_path / "000000.npz"
    write_sample(path, z, X, iterations, 1e-7, energy)
    blob = path.read_bytes()
    write_sample(tmp_path / "again.npz", z, X, iterations, 1e-7, energy)
    assert (tmp_path / "again.npz").read_bytes() == blob
    s = read_sample(path, z_dim, n)
    assert np.array_equal(s["z"], z) and np.array_equal(s["X"], X) and s["iterations"] == iterations
    corrupt = mutate(blob, np.random.default_rng(data.draw(st.integers(0, 2**32 - 1))))
    path.write_bytes(corrupt)
    try:
        s = read_sample(path, z_dim, n)
    except DatasetError as err:
        assert "\n" not in str(err) and str(path) in str(err)
    else:  # the change hit no array, or zip bookkeeping zipfile does not check
        assert np.array_equal(s["z"], z) and np.array_equal(s["X"], X) and s["iterations"] == iterations


json_values = st.recursive(st.none() | st.booleans() | st.integers(-10**20, 10**20) | st.floats() | st.text(max_size=8),
                           lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                                       max_size=4),
                           max_leaves=12)


def _paths(obj, prefix=()):
    """Every key path into a JSON object."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


def _replaced(obj, path, value):
    if not path:
        return value
    out = dict(obj) if isinstance(obj, dict) else list(obj)
    out[path[0]] = _replaced(obj[path[0]], path[1:], value)
    return out


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    """A 3-sample handle data set on an icosphere."""
    root = tmp_path_factory.mktemp("fuzzset")
    (root / "samples").mkdir()
    save_mesh(root / "source.obj", *sphere(1))
    V, F, _, _ = load_checked(root / "source.obj")
    for k in range(3):
        write_sample(root / "samples" / f"{k:06d}.npz", np.full(6, float(k)), V + k, 1, 0.0, 0.0)
    spec = {"format": "njf-dataset", "version": 1, "kind": "arap", "source": "source.obj", "mesh_hash": mesh_hash(V, F),
            "z": {"kind": "handles", "handles": [{"name": "a", "rest": [0, 0, 0], "region": [0, 1]},
                                                 {"name": "b", "rest": [1, 0, 0], "region": [5]}]},
            "params": {}, "seed": 0, "count": 3}
    write_json(root / "dataset.json", spec)
    return root, spec


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_hand_edited_dataset_json_is_refused_with_one_line(tiny_set, data):
    """Any value anywhere in dataset.json replaced: the reader refuses with a DatasetError or reads on safely."""
    root, spec = tiny_set
    path = data.draw(st.sampled_from(list(_paths(spec))))
    edited = _replaced(spec, path, data.draw(json_values))
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        for name in ("source.obj", "samples"):
            os.symlink(root / name, folder / name)
        (folder / "dataset.json").write_text(json.dumps(edited))
        try:
            ds = Dataset(folder)
            ds.source()
            for k in ds.indices():
                ds.sample(int(k))
            ds.manifest()
            ds.split(0.5)
        except NJFError as err:
            assert "\n" not in str(err)
        else:
            assert read_spec(folder / "dataset.json")["format"] == "njf-dataset"


# ---------------------------------------------------------------------------
# Model files


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    """A small handle model with its training mesh and regions, as training writes it."""
    root = tmp_path_factory.mktemp("fuzzmodel")
    V, F = sphere(1)
    opts = FeatureOptions(wks_dim=4, n_eigen=8)
    torch.manual_seed(0)
    model = NJF(JacobianMLP(opts.dim, 6, hidden=8, n_layers=3))
    z = {"kind": "handles", "handles": [{"name": "a", "rest": [0, 0, 0]}, {"name": "b", "rest": [1, 0, 0]}]}
    path = root / "m.safetensors"
    save_model(path, model, describe(model, opts, z, mesh_hash=mesh_hash(V, F)),
               {"source_vertices": V, "source_faces": F, "region.a": np.array([0, 1]), "region.b": np.array([5])})
    return path, model


def _load_or_refuse(path: Path) -> bool:
    """load_model raises only ModelFileError (one line naming the file); a loaded model is finite. True if loaded."""
    try:
        model, desc, extras = load_model(path)
    except ModelFileError as err:
        assert "\n" not in str(err) and path.name in str(err), str(err)
        return False
    assert all(torch.isfinite(t).all() for t in model.state_dict().values() if t.is_floating_point())
    return True


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, 2**32 - 1))
def test_mutated_model_files_are_refused_or_load_finite(model_file, tmp_path, seed):
    """Truncated, flipped, spliced or garbage bytes: a ModelFileError, or a model with finite weights.
    (safetensors has no checksum: a flipped mantissa bit loads as a slightly different weight.)"""
    path, _ = model_file
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(mutate(path.read_bytes(), np.random.default_rng(seed)))
    _load_or_refuse(bad)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_hand_edited_model_descriptions_are_refused_or_consistent(model_file, tmp_path, data):
    """Any value of the JSON description replaced: a ModelFileError, or a model that loads and predicts."""
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    path, _ = model_file
    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
    desc = json.loads(meta["description"])
    where = data.draw(st.sampled_from(list(_paths(desc))))
    edited = _replaced(desc, where, data.draw(json_values))
    bad = tmp_path / "edited.safetensors"
    save_file(load_file(str(path)), str(bad), metadata={**meta, "description": json.dumps(edited)})
    if _load_or_refuse(bad):
        model, desc2, _ = load_model(bad)
        n_in = desc2.get("z_dim")
        if isinstance(model.net, JacobianMLP):
            out = model.net(torch.zeros(1, n_in), torch.zeros(5, desc2["feature_dim"]))
            assert out.shape == (1, 5, 3, 3) and torch.isfinite(out).all()


# ---------------------------------------------------------------------------
# Cache entries


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(1, 200), st.integers(0, 2**32 - 1))
def test_mutated_cache_entries_are_rebuilt_never_trusted(tmp_path, n, seed):
    """A cache entry with any corruption reads back exactly or as a miss (None), never as other data."""
    rng = np.random.default_rng(seed)
    arrays = {"L.data": rng.standard_normal(n), "F": rng.integers(0, 100, (n, 3)), "wks": rng.random((n, 4))}
    path = tmp_path / "entry.npz"
    save_entry(path, "key", arrays)
    path.write_bytes(mutate(path.read_bytes(), rng))
    got = load_entry(path, "key")
    if got is not None:
        assert got.keys() == arrays.keys() and all(np.array_equal(got[k], arrays[k]) for k in arrays)


# ---------------------------------------------------------------------------
# Presets


_PRESETS = Path(__file__).resolve().parents[1] / "presets"


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_hand_edited_presets_are_refused_with_one_line(data):
    """Any value of a shipped preset.json replaced: an NJFError of one line, or a preset whose models fit.
    (A list where the material or the critter's resolution belongs was "unhashable type: 'list'".)"""
    from app.preset import check_models, load_preset

    name = data.draw(st.sampled_from(sorted(p.name for p in _PRESETS.iterdir() if (p / "preset.json").is_file())))
    spec = json.loads((_PRESETS / name / "preset.json").read_text())
    edited = _replaced(spec, data.draw(st.sampled_from(list(_paths(spec)))), data.draw(json_values))
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        for f in (_PRESETS / name).iterdir():
            if f.name != "preset.json":
                os.symlink(f, folder / f.name)
        (folder / "preset.json").write_text(json.dumps(edited))
        try:
            check_models(load_preset(folder))
        except NJFError as err:
            assert "\n" not in str(err), str(err)
