"""Model files: safetensors weights plus a JSON description; loading never executes code.

A model file is a ``.safetensors`` file whose metadata holds

* ``format`` = ``"njf-model"`` and ``format_version``;
* ``description``: JSON with ``arch`` (``"njf-mlp"`` or ``"global-mlp"``), the
  architecture's sizes, ``features`` (:class:`njf.features.FeatureOptions`),
  ``z`` (what the code means: ``{"kind": "handles", "handles": [...]}``,
  ``{"kind": "pose", "parameters": [...]}``, ``{"kind": "pointnet", ...}`` or
  ``{"kind": "raw"}``), ``mesh_hash`` of the training mesh and ``metrics``.

Tensors are the model's ``state_dict`` under ``model.*`` and optional extra
arrays (e.g. handle vertex regions) under ``extra.*``.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from .atomic import atomic_path
from .errors import ModelFileError
from .features import FeatureOptions
from .model import NJF, GlobalMLP, JacobianMLP, PointNetEncoder

FORMAT = "njf-model"
FORMAT_VERSION = 1
ARCHS = ("njf-mlp", "global-mlp")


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
    """
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    for k, v in (extras or {}).items():
        tensors[f"extra.{k}"] = torch.as_tensor(np.ascontiguousarray(v))
    meta = {"format": FORMAT, "format_version": str(FORMAT_VERSION), "description": json.dumps(description)}
    with atomic_path(path, suffix=".safetensors") as tmp:
        save_file(tensors, str(tmp), metadata=meta)


def read_description(path) -> dict:
    """The JSON description of a model file, without loading weights."""
    return _open(path)[1]


def _open(path):
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: no such model file")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            names = list(f.keys())
    except (SafetensorError, OSError, ValueError) as e:
        raise ModelFileError(f"{path}: not a model file (unreadable safetensors: {str(e).splitlines()[0]})") from None
    if meta.get("format") != FORMAT:
        raise ModelFileError(f"{path}: not an NJF model file (format {meta.get('format')!r})")
    if meta.get("format_version") != str(FORMAT_VERSION):
        raise ModelFileError(f"{path}: model format version {meta.get('format_version')!r} is not supported "
                             f"(this version reads {FORMAT_VERSION})")
    try:
        desc = json.loads(meta["description"])
        if desc.get("arch") not in ARCHS:
            raise ValueError(f"unknown architecture {desc.get('arch')!r}")
    except (KeyError, ValueError, TypeError, AttributeError) as e:
        raise ModelFileError(f"{path}: broken model description ({e})") from None
    return path, desc, names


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
    path, desc, names = _open(path)
    if z_dim is not None and desc.get("z_dim") != z_dim:
        raise ModelFileError(f"{path}: the model expects a code of length {desc.get('z_dim')}, this needs {z_dim}")
    try:
        model = build_model(desc)
        with safe_open(str(path), framework="pt", device=device) as f:
            state = {n[len("model."):]: f.get_tensor(n) for n in names if n.startswith("model.")}
            extras = {n[len("extra."):]: f.get_tensor(n).numpy() for n in names if n.startswith("extra.")}
        model.load_state_dict(state, strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError, SafetensorError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ModelFileError(f"{path}: weights do not match the description ({msg})") from None
    return model.to(device).eval(), desc, extras
