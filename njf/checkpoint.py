"""Model files: safetensors weights plus a JSON description; loading never executes code.

A model file is a ``.safetensors`` file whose metadata holds

* ``format`` = ``"njf-model"`` and ``format_version``;
* ``description``: JSON with ``arch`` (``"njf-mlp"`` or ``"global-mlp"``), the
  architecture's sizes, ``encoder`` (``null`` or the PointNet's ``in_dim`` and
  ``code_dim``), ``features`` (:class:`njf.features.FeatureOptions`),
  ``z`` (what the code means: ``{"kind": "handles", "handles": [...]}``,
  ``{"kind": "pose", "parameters": [...]}``, ``{"kind": "pointnet", ...}`` or
  ``{"kind": "raw"}``), ``mesh_hash`` of the training mesh, ``metrics``, and from
  training ``z_standardization`` and ``training`` (options, data set, history).

Tensors are the model's ``state_dict`` under ``model.*`` and optional extra
arrays (e.g. handle vertex regions) under ``extra.*``.

Loading checks the file before trusting it: the description holds no key but
those above (:data:`DESCRIPTION_KEYS`, :data:`CODE_KEYS`, :data:`ITEM_KEYS`), its
sizes, feature settings, code description and encoder must agree with each other
(a handle code has 3 numbers per handle, a pose code one per parameter; the
feature settings give ``feature_dim`` numbers per triangle, a PointNet code's
the encoder's ``in_dim`` numbers per point), what commands read of the training
record must be as training writes it (:func:`_training_problem`), every weight
must be float32, have the shape the description implies (compared on torch's
``meta`` device before anything is allocated, so a hand-edited size cannot make
the loader allocate gigabytes) and be finite, and the mesh arrays
(``extra.source_vertices``, ``extra.source_faces``, ``extra.region.<handle>``)
must index each other. Any failure is one :class:`ModelFileError` line naming
the file. :func:`save_model` runs the same checks, so that no command writes a
file that no command reads.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save

from .atomic import write_bytes_atomic
from .dataset import KINDS as DATASET_KINDS, Z_ITEMS
from .errors import ModelFileError, NJFError, OptionsError
from .features import FeatureOptions, point_code_problem
from .files import NotARegularFile, parse_json, regular_size
from .mesh import solve_blockers
from .model import NJF, GlobalMLP, JacobianMLP, PointNetEncoder
from .options import (FLOAT32_MAX, MAX_NAME, check_keys, is_finite_number, is_integer, is_name, is_number_list, options_from_dict,
                      shown)

FORMAT = "njf-model"
FORMAT_VERSION = 1
ARCHS = ("njf-mlp", "global-mlp")
#: Integer sizes each architecture's description must give.
SIZES = {"njf-mlp": ("feature_dim", "z_dim", "hidden", "n_layers", "groups"),
         "global-mlp": ("z_dim", "n_faces", "hidden", "n_layers", "groups")}
#: What ``z`` can mean (see the module docstring).
CODE_KINDS = ("handles", "pose", "pointnet", "raw")
#: The keys of a description besides an architecture's :data:`SIZES` (what :func:`describe` and training write).
DESCRIPTION_KEYS = ("arch", "encoder", "features", "z", "mesh_hash", "metrics", "training", "z_standardization")
#: The keys of ``z`` of each kind, and of each of its handles or pose parameters (none for the other kinds): a data
#: set's (:data:`njf.dataset.Z_ITEMS`), less the handles' regions, which training stores as ``extra.region.*``.
CODE_KEYS = {**{kind: ("kind", items) for kind, (items, _) in Z_ITEMS.items()},
             "pointnet": ("kind", "points", "features"), "raw": ("kind",)}
ITEM_KEYS = {kind: tuple(k for k in keys if k != "region") for kind, (_, keys) in Z_ITEMS.items()}
#: The type of every weight (safetensors' name): what training writes, and what the model computes in.
WEIGHT_DTYPE = "F32"
#: What building a network from a description raises for sizes the layers refuse.
_BUILD_ERRORS = (TypeError, ValueError, RuntimeError, NJFError)


def describe(model: NJF, features: FeatureOptions, z: dict | None = None, **extra) -> dict:
    """The JSON description of ``model`` (architecture, features, meaning of ``z``, and ``extra`` keys)."""
    net = model.net
    if isinstance(net, JacobianMLP):
        arch = {"arch": "njf-mlp", "feature_dim": net.feature_dim, "z_dim": net.z_dim, "hidden": net.hidden,
                "n_layers": net.n_layers, "groups": net.groups}
    else:
        arch = {"arch": "global-mlp", "z_dim": net.z_dim, "n_faces": net.n_faces, "hidden": net.hidden,
                "n_layers": net.n_layers, "groups": net.groups}
    enc = model.encoder
    encoder = None if enc is None else {"in_dim": enc.in_dim, "code_dim": enc.code_dim}
    return {**arch, "encoder": encoder, "features": dataclasses.asdict(features), "z": z or {"kind": "raw"}, **extra}


def build_model(desc: dict) -> NJF:
    """Instantiate the (untrained) model a description names."""
    enc = desc.get("encoder")
    encoder = PointNetEncoder(enc["in_dim"], enc["code_dim"]) if enc else None
    if desc["arch"] == "njf-mlp":
        net = JacobianMLP(desc["feature_dim"], desc["z_dim"], desc["hidden"], desc["n_layers"], desc["groups"])
    else:
        net = GlobalMLP(desc["z_dim"], desc["n_faces"], desc["hidden"], desc["n_layers"], desc["groups"])
    return NJF(net, encoder)


def save_model(path, model: NJF, description: dict, extras: dict[str, np.ndarray] | None = None) -> None:
    """Write a model file atomically.

    Parameters
    ----------
    path : path-like
    model : NJF
    description : dict
        From :func:`describe`, possibly with ``metrics`` etc. added.
    extras : dict of str to array, optional
        Arrays stored beside the weights (``extra.<name>``).

    Raises
    ------
    ModelFileError
        The file would be one :func:`load_model` refuses (nothing is written): the description, the weights'
        types, shapes (another code size than the description's, say) or values (not finite), or the extras.
    """
    path = Path(path)
    _check_description(path, description)
    weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    _check_dtypes(path, {f"model.{n}": str(t.dtype).removeprefix("torch.") for n, t in weights.items()
                         if t.dtype != torch.float32})
    _check_shapes(path, description, {f"model.{n}": tuple(t.shape) for n, t in weights.items()})
    _check_finite(path, weights)
    arrays = {k: np.ascontiguousarray(v) for k, v in (extras or {}).items()}
    _check_extras(path, description, arrays)
    tensors = {**{f"model.{n}": t for n, t in weights.items()},
               **{f"extra.{k}": torch.as_tensor(v) for k, v in arrays.items()}}
    meta = {"format": FORMAT, "format_version": str(FORMAT_VERSION), "description": json.dumps(description)}
    write_safetensors(path, tensors, meta)


def write_safetensors(path, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> None:
    """Write a safetensors file atomically; a full disk or read-only folder raises :class:`njf.atomic.WriteError`.

    The file is serialized in memory first, so every failure to write is an
    ``OSError`` of the write itself (``safetensors.torch.save_file`` reports a
    full disk as its own ``SafetensorError``) and the destination keeps its
    old content.
    """
    write_bytes_atomic(path, save(tensors, metadata=metadata))


def read_description(path) -> dict:
    """The JSON description of a model file, without loading weights."""
    path = Path(path)
    with open_safetensors(path, ModelFileError, "model file") as f:
        return _describe(path, f)[0]


def open_safetensors(path: Path, error: type, noun: str):
    """``safe_open`` a file with the numpy framework, or raise ``error`` naming the file as a ``noun``.

    Deliberately not the torch framework: safetensors 0.8 builds torch tensors by mapping the
    file again *by name*, so a file replaced atomically (a training writing its best model) after
    its header was read gives the new file's bytes at the old offsets (seen as garbage training
    meshes in a test that reads a model while it is being trained). The numpy framework reads every
    tensor from the one open file.
    """
    try:
        regular_size(path)
    except NotARegularFile as e:  # a pipe, a device, a folder: "no such model file" was not true
        raise error(f"{path}: {e}, not a {noun}") from None
    except OSError:
        raise error(f"{path}: no such {noun}") from None
    try:
        return safe_open(str(path), framework="numpy")
    except (SafetensorError, OSError, ValueError) as e:
        raise error(f"{path}: not a {noun} (unreadable safetensors: {_first_line(e)})") from None


def _describe(path: Path, f) -> tuple[dict, list[str]]:
    """``(description, tensor names)`` of an open model file, checked (see :func:`_check_description`)."""
    meta = f.metadata() or {}
    names = list(f.keys())
    if meta.get("format") != FORMAT:
        raise ModelFileError(f"{path}: not an NJF model file (format {meta.get('format')!r})")
    if meta.get("format_version") != str(FORMAT_VERSION):
        raise ModelFileError(f"{path}: model format version {meta.get('format_version')!r} is not supported "
                             f"(this version reads {FORMAT_VERSION})")
    try:
        desc = parse_json(meta["description"])
    except (KeyError, ValueError, TypeError) as e:
        raise ModelFileError(f"{path}: broken model description ({e})") from None
    _check_description(path, desc)
    return desc, names


def _check_description(path: Path, desc) -> None:
    """Raise :class:`ModelFileError` unless the description is an object naming a known architecture, holds only
    known keys, and its sizes, feature settings, code description, encoder and training record agree (see the
    module docstring)."""
    if not isinstance(desc, dict):
        raise ModelFileError(f"{path}: broken model description (a JSON {type(desc).__name__}, not an object)")
    if desc.get("arch") not in ARCHS:
        raise ModelFileError(f"{path}: broken model description (unknown architecture {desc.get('arch')!r})")
    try:
        check_keys(desc, (*SIZES[desc["arch"]], *DESCRIPTION_KEYS), "model description", "key")
    except OptionsError as e:
        raise ModelFileError(f"{path}: broken model description ({str(e).removeprefix('model description: ')})") \
            from None
    bad = [key for key in SIZES[desc["arch"]] if not (is_integer(desc.get(key)) and desc[key] >= 1)]
    if bad:
        raise ModelFileError(f"{path}: broken model description ({', '.join(bad)} must be positive integers)")
    if not isinstance(desc.get("features"), dict):  # predict and the viewer read it: no defaults in its place
        raise ModelFileError(f"{path}: broken model description ('features' must be an object of feature settings)")
    try:
        features = options_from_dict(FeatureOptions, desc["features"], "model features")
    except (OptionsError, TypeError, ValueError) as e:
        raise ModelFileError(f"{path}: broken model description ({e})") from None
    if desc["arch"] == "njf-mlp" and features.dim != desc["feature_dim"]:
        raise ModelFileError(f"{path}: the network takes {desc['feature_dim']} features per triangle, its "
                             f"feature settings make {features.dim}")
    z = desc.get("z") or {"kind": "raw"}
    _check_code(path, z, desc["z_dim"])
    _check_encoder(path, desc.get("encoder"), z, desc["z_dim"])
    problem = _training_problem(desc.get("training"))
    if problem:
        raise ModelFileError(f"{path}: broken training record in the model file ({problem})")


def _check_code(path: Path, z, z_dim: int) -> None:
    """Raise :class:`ModelFileError` unless ``z`` is a well-formed code description of length ``z_dim``."""
    kind = z.get("kind") if isinstance(z, dict) else None
    if kind not in CODE_KINDS:
        raise ModelFileError(f"{path}: broken model description ('z' must be an object with kind "
                             f"{', '.join(map(repr, CODE_KINDS))})")
    _check_keys_of(path, kind, z, CODE_KEYS[kind], "'z'")
    if kind == "pointnet" and point_code_problem(z):
        raise ModelFileError(f"{path}: broken pointnet description in the model file ({point_code_problem(z)})")
    if kind in ("pointnet", "raw"):
        return
    key, what = ("handles", "handles") if kind == "handles" else ("parameters", "pose parameters")
    items = z.get(key) if isinstance(z.get(key), list) else []
    if kind == "handles":
        ok = all(isinstance(h, dict) and is_name(h.get("name")) and is_number_list(h.get("rest"), 3, FLOAT32_MAX)
                 for h in items)
        size, shape = 3 * len(items), "{name, rest: [x, y, z]} (numbers finite in float32)"
    else:
        ok = all(isinstance(p, dict) and is_name(p.get("name"))
                 and all(is_finite_number(p.get(k), FLOAT32_MAX) for k in ("min", "max", "default"))
                 and p["min"] <= p["default"] <= p["max"] for p in items)
        size, shape = len(items), "{name, min <= default <= max} (numbers finite in float32)"
    if not (items and ok) or len({item["name"] for item in items}) != len(items):
        raise ModelFileError(f"{path}: broken {kind} description in the model file ('z.{key}' must be a non-empty "
                             f"list of {shape} with distinct names of 1 to {MAX_NAME} printable characters)")
    for item in items:
        _check_keys_of(path, kind, item, ITEM_KEYS[kind], f"{what[:-1]} {item['name']!r}")
    if size != z_dim:
        raise ModelFileError(f"{path}: the model's {len(items)} {what} make a code of length {size}, "
                             f"but the network takes {z_dim}")


def _check_keys_of(path: Path, kind: str, entry: dict, valid, what: str) -> None:
    """Raise :class:`ModelFileError` naming the unknown keys of a ``kind`` code description's ``entry`` (``what``)
    and the valid ones, as a preset's unknown options are named."""
    try:
        check_keys(entry, valid, what, "key")
    except OptionsError as e:
        raise ModelFileError(f"{path}: broken {kind} description in the model file ({e})") from None


def _check_encoder(path: Path, encoder, z: dict, z_dim: int) -> None:
    """Raise :class:`ModelFileError` unless ``encoder`` is null or a PointNet's sizes that fit the network and, for a
    PointNet code, the points its feature settings make (``predict`` samples them so, ``eval`` reads a set's)."""
    if encoder is None:
        return
    if not (isinstance(encoder, dict) and set(encoder) == {"in_dim", "code_dim"}
            and all(is_integer(v) and v >= 1 for v in encoder.values())):
        raise ModelFileError(f"{path}: broken model description ('encoder' must be null or {{in_dim, code_dim}}, "
                             f"positive integers, got {shown(encoder)})")
    if encoder["code_dim"] != z_dim:
        raise ModelFileError(f"{path}: the model's PointNet makes codes of length {encoder['code_dim']}, but the "
                             f"network takes {z_dim}")
    if z["kind"] == "pointnet":
        point_dim = options_from_dict(FeatureOptions, z["features"]).dim  # checked by _check_code
        if encoder["in_dim"] != point_dim:
            raise ModelFileError(f"{path}: the model's PointNet takes {encoder['in_dim']} numbers per point, its "
                                 f"code's feature settings make {point_dim}")


def _training_problem(training) -> str | None:
    """What is wrong with a model's training record, or None (also for no record).

    The record is what :mod:`njf.train` writes, and each entry may be missing (a record written by hand, or by a
    test): its ``options`` must be training options (``eval --split`` splits by their ``val`` and ``seed``), its
    data set's ``params`` options of that set's generator (the viewer's and ``predict``'s notes measure handle
    moves against ``max_displacement``), its ``history`` a list (``train --init`` counts it). The options classes
    check them, as they check the command lines.

    Returns
    -------
    str or None
        One clause naming the entry and what is wrong with it.
    """
    from .datagen import recorded_options  # both modules import this one
    from .train import TrainOptions

    if training is None:
        return None
    if not isinstance(training, dict):
        return f"'training' must be an object, got {shown(training)}"
    for key, kind, what in (("options", dict, "an object"), ("dataset", dict, "an object"), ("history", list, "a list")):
        if key in training and not isinstance(training[key], kind):
            return f"'training.{key}' must be {what}, got {shown(training[key])}"
    dataset = training.get("dataset", {})
    if "params" in dataset and not (isinstance(dataset["params"], dict) and dataset.get("kind") in DATASET_KINDS):
        return (f"'training.dataset' must name its kind, {', '.join(DATASET_KINDS)}, and its params, got "
                f"{shown(dataset)}")
    try:
        if "options" in training:
            options_from_dict(TrainOptions, training["options"], "'training.options'")
        if "params" in dataset:
            recorded_options(dataset["kind"], dataset["params"], "'training.dataset.params'")
    except OptionsError as e:
        return str(e)
    return None


def _check_shapes(path: Path, desc: dict, stored: dict[str, tuple[int, ...]]) -> None:
    """Compare the shapes of the ``model.*`` tensors (name to shape) with those the description implies, allocating
    nothing."""
    if desc["n_layers"] > len(stored):  # every layer stores a weight: a larger count is an edit (and slow to build)
        raise ModelFileError(f"{path}: weights do not match the description (n_layers {desc['n_layers']}, but the "
                             f"file holds {len(stored)} weight tensors)")
    try:
        with torch.device("meta"):
            expected = {f"model.{k}": tuple(v.shape) for k, v in build_model(desc).state_dict().items()}
    except _BUILD_ERRORS as e:  # e.g. "JacobianMLP needs at least 2 layers"
        raise ModelFileError(f"{path}: weights do not match the description ({_first_line(e)})") from None
    problems = ([f"{n} missing" for n in expected if n not in stored]
                + [f"unexpected {n}" for n in stored if n not in expected]
                + [f"{n} has shape {stored[n]}, the description implies {expected[n]}"
                   for n in expected if n in stored and stored[n] != expected[n]])
    if problems:
        more = f" and {len(problems) - 1} more" if len(problems) > 1 else ""
        raise ModelFileError(f"{path}: weights do not match the description ({problems[0]}{more})")


def _check_dtypes(path: Path, wrong: dict[str, str]) -> None:
    """Raise :class:`ModelFileError` naming the first of the weights ``wrong`` (name to its type) that are not
    float32: converted, an integer or boolean weight predicted another map (the same bytes relabelled ``I32``,
    vertices 4e9 units off)."""
    if wrong:
        name, more = next(iter(wrong)), f" and {len(wrong) - 1} more" if len(wrong) > 1 else ""
        raise ModelFileError(f"{path}: weights must be float32: {name} is {wrong[name]}{more}")


def _check_finite(path: Path, state: dict[str, torch.Tensor]) -> None:
    """Raise :class:`ModelFileError` naming the first weight of ``state`` (a ``state_dict``) that is not finite."""
    bad = [n for n, t in state.items() if t.is_floating_point() and not torch.isfinite(t).all()]
    if bad:
        raise ModelFileError(f"{path}: non-finite weights in model.{bad[0]}" + (f" and {len(bad) - 1} more"
                                                                               if len(bad) > 1 else ""))


def _check_extras(path: Path, desc: dict, extras: dict[str, np.ndarray]) -> None:
    """The training mesh and handle regions stored beside the weights must be a mesh and index into it."""
    V, F = extras.get("source_vertices"), extras.get("source_faces")
    if (V is None) != (F is None):
        raise ModelFileError(f"{path}: holds only one of extra.source_vertices and extra.source_faces")
    if V is not None:
        if not (V.ndim == 2 and V.shape[1:] == (3,) and V.dtype.kind == "f" and np.isfinite(V).all()
                and F.ndim == 2 and F.shape[1:] == (3,) and F.dtype.kind in "iu" and len(F)
                and F.min() >= 0 and F.max() < len(V)):
            raise ModelFileError(f"{path}: broken training mesh (extra.source_vertices must be finite (n, 3) "
                                 f"numbers and extra.source_faces (m, 3) indices into them)")
    z = desc.get("z") or {}
    names = {h["name"] for h in z.get("handles", ())} if z.get("kind") == "handles" else set()
    for key, region in extras.items():
        if not key.startswith("region."):
            continue
        name = key[len("region."):]
        in_range = region.size and region.min() >= 0 and (V is None or region.max() < len(V))
        if name not in names or region.ndim != 1 or region.dtype.kind not in "iu" or not in_range:
            raise ModelFileError(f"{path}: broken handle region extra.{key} (a non-empty list of vertex indices "
                                 f"of the training mesh, for one of the handles {', '.join(sorted(names)) or '(none)'})")


def _first_line(e: BaseException) -> str:
    """The first line of an exception's message, or its type's name."""
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__


def training_mesh(path, extras: dict[str, np.ndarray], remedy: str) -> tuple[np.ndarray, np.ndarray]:
    """The training mesh a model file stores (``extra.source_vertices``, ``extra.source_faces``).

    Parameters
    ----------
    path : path-like
        The model file, for the message.
    extras : dict
        Its extra arrays (:func:`load_model`).
    remedy : str
        What the user can do instead, ending the message.

    Returns
    -------
    V : (n, 3) float64 ndarray
    F : (m, 3) int64 ndarray

    Raises
    ------
    ModelFileError
        ``"<path>: the model file holds no training mesh; <remedy>"`` (UV models hold none), or one that
        cannot be solved on (zero-area or duplicate faces, non-finite or unreferenced vertices).
    """
    if "source_vertices" not in extras or "source_faces" not in extras:
        raise ModelFileError(f"{path}: the model file holds no training mesh; {remedy}")
    V, F = extras["source_vertices"].astype(np.float64), extras["source_faces"].astype(np.int64)
    problems = solve_blockers(V, F)  # said as the file's: they read "mesh: 1 zero-area face; ..."
    if problems:
        raise ModelFileError(f"{path}: its training mesh (extra.source_vertices, extra.source_faces) has "
                             f"{', '.join(problems)}; {remedy}")
    return V, F


def load_model(path, z_dim: int | None = None, device: str = "cpu") -> tuple[NJF, dict, dict[str, np.ndarray]]:
    """Load a model file.

    Parameters
    ----------
    path : path-like
    z_dim : int, optional
        Required code length; a model for another size is refused.
    device : str

    Returns
    -------
    model : NJF (eval mode)
    description : dict
    extras : dict of str to ndarray

    Raises
    ------
    ModelFileError
        Missing, wrong kind, truncated, edited inconsistently, or for another ``z`` size.
    """
    path = Path(path)
    with open_safetensors(path, ModelFileError, "model file") as f:
        desc, names = _describe(path, f)
        if z_dim is not None and desc.get("z_dim") != z_dim:
            raise ModelFileError(f"{path}: the model expects a code of length {desc.get('z_dim')}, this needs "
                                 f"{z_dim}")
        try:
            slices = {n: f.get_slice(n) for n in names if n.startswith("model.")}
            _check_dtypes(path, {n: dtype for n, s in slices.items() if (dtype := s.get_dtype()) != WEIGHT_DTYPE})
            _check_shapes(path, desc, {n: tuple(s.get_shape()) for n, s in slices.items()})
            state = {n[len("model."):]: torch.from_numpy(f.get_tensor(n)) for n in names if n.startswith("model.")}
            extras = {n[len("extra."):]: f.get_tensor(n) for n in names if n.startswith("extra.")}
        except (KeyError, TypeError, ValueError, RuntimeError, SafetensorError) as e:
            raise ModelFileError(f"{path}: weights do not match the description ({_first_line(e)})") from None
    try:
        model = build_model(desc)
        model.load_state_dict(state, strict=True)
    except (KeyError, SafetensorError, *_BUILD_ERRORS) as e:
        raise ModelFileError(f"{path}: weights do not match the description ({_first_line(e)})") from None
    _check_finite(path, state)
    _check_extras(path, desc, extras)
    return model.to(device).eval(), desc, extras
