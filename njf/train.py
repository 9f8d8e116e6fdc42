"""``train``: fit an NJF (or the global-MLP baseline of §4.4) to a dataset (§3.3, §3.5).

The loop
--------
The source mesh is prepared once (:func:`njf.prepare`: features and one
factorization, which the Poisson layer's backward pass reuses). Ground-truth
jacobians ``solver.jacobians(X)`` are computed once per sample. Each step takes
a batch of targets of that mesh and minimizes eq. (9), ``10 l_vertex + l_jacobian``
(:func:`njf.losses.total_loss`), with Adam at 1e-3. When the validation loss
plateaus (no relative improvement of 1e-4 for ``patience`` epochs) the rate
drops tenfold, to at least 1e-4; a plateau at the minimum rate ends training,
as §3.5 describes. ``schedule="cosine"`` instead anneals the rate from ``lr`` to
``min_lr`` over the ``epochs`` (half a cosine, set before each epoch): a deliberate
option beside the paper's rule, for runs whose length a time budget fixes (on this
project's data the plateau rule at 1e-3 rarely fired within two hours, and both
shipped ARAP runs gained most from their one drop). ``precision="bfloat16"`` runs
the MLP's hidden products in bf16 (:attr:`njf.model.JacobianMLP.autocast_dtype`;
validation and every recorded number stay float32); ``compile=True`` runs the
MLP's forward and backward in training steps through ``torch.compile`` (fused
normalization and activations, 1.2-1.3x a step on the critter here). The model with the lowest
validation loss (training loss when there is no validation split) is written
after every improvement; at the end it is evaluated
(:func:`njf.evaluate.evaluate_model`) and written again with those metrics.

The code ``z``
--------------
``z`` is the sample's code as stored: handle target positions (3 numbers per
handle) or pose parameter values. It is standardized per entry with the mean and
standard deviation over the training split (entries that never vary are only
centered); the standardization is folded into the first layer when the model is
written, so a model file takes the raw code (``description["z_standardization"]``
records the mean and std with ``"folded": true``; nothing needs reapplying).

UV data sets
------------
In a ``uv`` set every sample is its own mesh, a disk patch (:mod:`njf.dataset`).
Each patch is prepared once (features and factorization, cached on disk); the
model gets a PointNet encoder (:class:`njf.model.PointNetEncoder`, code of
:data:`CODE_DIM`) trained with the rest, whose input is the sample's stored
points; a batch is one PointNet pass over its patches and one solve per patch,
and its loss is the mean of eq. (9) over them, on the first two coordinates of the map and of its
jacobians only: the target is the patch's SLIM map ``(u, v)``, the output's third coordinate is ignored
as in §4.1 (see :mod:`njf.uvmodel`). There is no standardization of the code, and no global-MLP
baseline (it needs one mesh).

Files
-----
``MODEL``: :func:`njf.checkpoint.save_model` with ``z`` (the dataset's z spec,
handle regions moved to ``extra.region.<name>`` vertex indices),
``mesh_hash``, ``features``, ``training`` (options, dataset identity, world size,
history: epoch, seconds, lr, train loss, validation loss, L2-V and L2-J; ``init``:
the model file a ``--init`` run started from, its SHA-256 and its own training
record) and
``metrics`` (the final evaluation, with the numbers of :data:`CHECK_SAMPLES`
held-out samples under ``check`` so that they can be regenerated and verified), plus ``extra.source_vertices`` and ``extra.source_faces`` (to move
handle regions to other triangulations). ``MODEL.train-state``: written
atomically after every epoch, a safetensors file holding the current weights,
Adam's state (``optim.<param>.<key>``) and the torch RNG state, with JSON
metadata for the epoch, history, plateau state, best epoch, options, the
standardization and the hash of the mesh trained on when ``--mesh`` named another
one. Nothing is ever unpickled. ``--resume`` continues from it; the
shuffling order is a function of ``(seed, epoch)``, so an interrupted and
resumed run ends with the same weights as an uninterrupted one (bitwise on CPU).

Several processes
-----------------
Under ``torchrun`` (``WORLD_SIZE`` > 1) every process initializes
``torch.distributed`` (gloo on CPU, NCCL on CUDA, device ``cuda:LOCAL_RANK``), wraps
the model in ``DistributedDataParallel`` and takes every ``WORLD_SIZE``-th sample
of each epoch's order (padded like ``DistributedSampler``); ``--batch`` is the
global batch, split evenly. Validation sums are all-reduced, so every process
takes the same decisions; only rank 0 writes files and shows progress.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import gc
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .atomic import check_destination
from .checkpoint import build_model, describe, load_model, read_description, save_model, write_safetensors
from .cli import say
from .errors import ModelFileError, NJFError, OptionsError
from .evaluate import (carried_regions, dataset_identity, evaluate_model, live_predictor, map_metrics, other_mesh,
                       prepare_for, same_dataset)
from .features import FeatureOptions
from .files import parse_json
from .locks import held
from .losses import total_loss
from .model import GROUPS, NJF, JacobianMLP
from .options import is_finite_number, is_integer, is_number_list, options_from_dict, shown
from .preprocess import PreparedMesh, prepare
from .runtime import native_bf16

ARCHS = ("njf", "global-mlp")
DEVICES = ("cpu", "cuda", "auto")
SCHEDULES = ("plateau", "cosine")
PRECISIONS = ("float32", "bfloat16")
STATE_FORMAT = "njf-train-state"
STATE_VERSION = 1
#: Options a resumed run may change; the others must stay those of the interrupted run.
RESUMABLE = ("epochs", "time_limit", "device", "precision", "compile")
#: Held-out samples whose own numbers a model file records (``metrics["check"]``).
CHECK_SAMPLES = 3
#: Largest networks ``train`` builds: at 16 bytes a parameter in training (weights, gradients, Adam's
#: two moments) 500M parameters take 7.5 GiB; the 70K-triangle global MLP of §4.4 has 81M.
MAX_HIDDEN = 4096
MAX_LAYERS = 64
MAX_PARAMETERS = 500_000_000
#: Largest learning rate (Adam's step is about the rate: above 1 no weight stays meaningful; 1e300 ended in
#: torch's "value cannot be converted to type float without overflow" traceback).
MAX_LR = 1.0

#: Length of the PointNet code of ``uv`` models.
CODE_DIM = 256


@dataclass(frozen=True)
class TrainOptions:
    """Training settings (recorded in the model file).

    Attributes
    ----------
    epochs : int
        Most epochs in all (a resumed run counts the earlier ones).
    batch : int
        Targets per optimizer step, over all processes.
    lr, min_lr : float
        Initial and smallest learning rate.
    patience : int
        Epochs without improvement that make a plateau (``schedule="plateau"``).
    schedule : {"plateau", "cosine"}
        The paper's tenfold drop on a plateau, or half a cosine from ``lr`` to ``min_lr`` over ``epochs``.
    precision : {"float32", "bfloat16"}
        Type of the per-triangle MLP's hidden products in training steps (bf16 needs a device with native
        bf16; validation, the model file and every number stay float32).
    compile : bool
        Run the per-triangle MLP's forward and backward in training steps through ``torch.compile`` (fused
        normalization and activations; one graph per batch size; validation stays eager).
    val : float
        Fraction of the samples held out for validation.
    seed : int
        Seeds the initial weights, the split and every epoch's order.
    device : {"cpu", "cuda", "auto"}
    arch : {"njf", "global-mlp"}
    hidden, layers : int
        Width of the hidden layers and number of linear layers of the network.
    wks_dim, n_eigen : int
        Centroid-feature settings (:class:`njf.features.FeatureOptions`).
    time_limit : float
        Minutes this run may take (0: no limit); it stops before an epoch that would end past it.
    """

    epochs: int = 100
    batch: int = 32
    lr: float = 1e-3
    min_lr: float = 1e-4
    patience: int = 10
    val: float = 0.1
    seed: int = 0
    device: str = "cpu"
    arch: str = "njf"
    hidden: int = 128
    layers: int = 5
    wks_dim: int = 50
    n_eigen: int = 64
    time_limit: float = 0.0
    schedule: str = "plateau"
    precision: str = "float32"
    compile: bool = False

    def __post_init__(self):
        for name, ok, want in (("arch", self.arch in ARCHS, f"one of {', '.join(ARCHS)}"),
                               ("device", self.device in DEVICES, f"one of {', '.join(DEVICES)}"),
                               ("schedule", self.schedule in SCHEDULES, f"one of {', '.join(SCHEDULES)}"),
                               ("precision", self.precision in PRECISIONS and
                                (self.precision == "float32" or self.arch == "njf"),
                                f"one of {', '.join(PRECISIONS)} (bfloat16 only for the njf arch)"),
                               ("compile", isinstance(self.compile, bool) and (not self.compile or self.arch == "njf"),
                                "a bool, and false unless arch is 'njf' (only the njf network is compiled)"),
                               ("epochs", self.epochs >= 1, "at least 1"), ("batch", self.batch >= 1, "at least 1"),
                               ("lr", 0 < self.lr <= MAX_LR, f"in (0, {MAX_LR:g}]"),
                               ("min_lr", 0 < self.min_lr <= self.lr, f"in (0, lr], lr being {self.lr:g}" + (
                                   ": a --lr below the --min-lr needs a --min-lr at most as small"
                                   if 0 < self.lr < self.min_lr else "")),
                               ("patience", self.patience >= 0, "at least 0"), ("val", 0 <= self.val < 1, "in [0, 1)"),
                               ("hidden", GROUPS <= self.hidden <= MAX_HIDDEN and self.hidden % GROUPS == 0,
                                f"a multiple of {GROUPS} from {GROUPS} to {MAX_HIDDEN:,}"),
                               ("layers", 2 <= self.layers <= MAX_LAYERS, f"from 2 to {MAX_LAYERS}"),
                               ("time_limit", self.time_limit >= 0, "at least 0"),
                               ("seed", 0 <= self.seed < 2**64, "an integer from 0 to 2**64 - 1 (torch's seed range)")):
            if not ok:
                raise OptionsError(f"train: option {name!r} must be {want}, got {getattr(self, name)!r}")

    @property
    def features(self) -> FeatureOptions:
        return FeatureOptions(wks_dim=self.wks_dim, n_eigen=self.n_eigen)

    def cosine_rate(self, epoch: int) -> float:
        """The rate of epoch ``epoch`` (0-based) under ``schedule="cosine"``: ``lr`` at 0, ``min_lr`` at ``epochs``."""
        return self.min_lr + 0.5 * (self.lr - self.min_lr) * (1.0 + math.cos(math.pi * min(epoch / self.epochs, 1.0)))


@dataclass
class TrainResult:
    """What :func:`train` returns.

    Attributes
    ----------
    model : NJF
        The best model, taking raw codes (as written to ``path``).
    description : dict
        Its description (with ``training`` and ``metrics``).
    path : Path
    stopped : str
        Why training ended: ``"epochs"``, ``"plateau"`` or ``"time limit"``.
    """

    model: NJF
    description: dict
    path: Path
    stopped: str

    @property
    def history(self) -> list[dict]:
        return self.description["training"]["history"]


# ---------------------------------------------------------------------------
# Pieces of the loop


@dataclass(frozen=True)
class Standardization:
    """Per-entry affine map of the code, ``(z - mean) / std``.

    Attributes
    ----------
    mean, std : (z_dim,) float64
    """

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, Z: np.ndarray) -> "Standardization":
        """From training codes ``Z (N, z_dim)``; an entry that never varies gets ``std = 1``."""
        mean, std = Z.mean(axis=0), Z.std(axis=0)
        return cls(mean, np.where(std > 1e-9 * (1.0 + np.abs(mean)), std, 1.0))

    def __call__(self, Z: np.ndarray) -> np.ndarray:
        return (Z - self.mean) / self.std

    def to_json(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_json(cls, d) -> "Standardization":
        """From :meth:`to_json`'s record.

        Raises
        ------
        ValueError
            ``d`` does not hold lists ``mean`` and ``std`` of as many numbers, ``std`` above 0 (a hand-edited
            training state: a mean ``"x"`` was a traceback).
        """
        mean, std = (d.get("mean"), d.get("std")) if isinstance(d, dict) else (None, None)
        n = len(mean) if isinstance(mean, list) else 0
        if not (n and is_number_list(mean, n) and is_number_list(std, n) and all(v > 0 for v in std)):
            raise ValueError("entry 'z_standardization' must hold lists 'mean' and 'std' of as many numbers, 'std' "
                             f"above 0, got {shown(d)}")
        return cls(np.asarray(mean, dtype=np.float64), np.asarray(std, dtype=np.float64))

    def fold(self, model: NJF) -> NJF:
        """A copy of ``model`` taking raw codes: the first layer's ``W_z / std`` and ``b - W_z mean / std``."""
        return self._rescaled(model, 1.0 / self.std, -self.mean)

    def unfold(self, model: NJF) -> NJF:
        """The inverse of :meth:`fold`: a copy of a raw-code ``model`` taking standardized codes."""
        return self._rescaled(model, self.std, self.mean / self.std)

    def _rescaled(self, model: NJF, scale: np.ndarray, shift: np.ndarray) -> NJF:
        """A copy of ``model`` whose first layer reads ``z * scale + shift``: ``W_z scale`` and ``b + W_z scale shift``."""
        out = copy.deepcopy(model)
        first = out.net.first if isinstance(out.net, JacobianMLP) else out.net.body[0]
        z_dim = len(self.mean)
        scale, shift = (torch.as_tensor(a, device=first.weight.device) for a in (scale, shift))
        with torch.no_grad():
            Wz = first.weight[:, :z_dim].double() * scale
            bias = first.bias.double() + Wz @ shift
            first.weight[:, :z_dim] = Wz.to(first.weight.dtype)
            first.bias.copy_(bias.to(first.bias.dtype))
        return out


@dataclass
class Plateau:
    """``ReduceLROnPlateau`` (mode min, relative threshold) that also ends training at the minimum rate.

    Attributes
    ----------
    lr, min_lr : float
    patience : int
    factor, threshold : float
    best : float or None
        Best value seen (``None`` before the first).
    bad_epochs : int
    done : bool
        A plateau was reached at ``min_lr``.
    """

    lr: float
    min_lr: float
    patience: int
    factor: float = 0.1
    threshold: float = 1e-4
    best: float | None = None
    bad_epochs: int = 0
    done: bool = False

    def step(self, value: float) -> None:
        """Record one epoch's validation value."""
        if self.best is None or value < self.best * (1.0 - self.threshold):
            self.best, self.bad_epochs = value, 0
            return
        self.bad_epochs += 1
        if self.bad_epochs <= self.patience:
            return
        if math.isclose(self.lr, self.min_lr) or self.lr < self.min_lr:
            self.done = True
        else:
            self.lr, self.bad_epochs = max(self.lr * self.factor, self.min_lr), 0


@dataclass(frozen=True)
class Processes:
    """This process's place among the training processes.

    Attributes
    ----------
    rank, world : int
    device : torch.device
    """

    rank: int
    world: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0

    def sum(self, values: list[float]) -> list[float]:
        """Element-wise sums over all processes."""
        if self.world == 1:
            return list(values)
        t = torch.tensor(values, dtype=torch.float64, device=self.device)
        torch.distributed.all_reduce(t)
        return t.tolist()


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``"cpu"``, ``"cuda"`` (refused without CUDA) or ``"auto"`` (CUDA when available)."""
    cuda = torch.cuda.is_available()
    if name == "cuda" and not cuda:
        raise NJFError("--device cuda: no CUDA device is available (use --device cpu or auto)")
    if name == "cpu" or not cuda:
        return torch.device("cpu")
    return torch.device("cuda", local_rank)


@contextlib.contextmanager
def processes(device: str):
    """Yield :class:`Processes`; under ``torchrun`` (``WORLD_SIZE`` > 1) set up and tear down ``torch.distributed``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    dev = resolve_device(device, int(os.environ.get("LOCAL_RANK", "0")))
    if world == 1:
        yield Processes(0, 1, dev)
        return
    import torch.distributed as dist

    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    try:
        yield Processes(dist.get_rank(), dist.get_world_size(), dev)
        # A gloo worker of the two-process test aborted at exit twice ("terminate called without an active
        # exception": once in CI, once in 9 local runs; not reproduced in 62 runs since, cause unconfirmed).
        # Defensive: free what still holds the group (a DistributedDataParallel wrapper caught in a reference
        # cycle) while it is alive, and let no process tear down while another may still talk to it.
        gc.collect()
        dist.barrier()
    finally:
        dist.destroy_process_group()


def epoch_order(count: int, seed: int, epoch: int) -> np.ndarray:
    """The shuffled order ``(count,)`` of the training samples in ``epoch`` (a function of seed and epoch only)."""
    return np.random.default_rng([seed, epoch]).permutation(count)


def shard(order: np.ndarray, rank: int, world: int) -> np.ndarray:
    """Entries ``rank, rank + world, ...`` of ``order``, padded from its start to equal lengths (DistributedSampler)."""
    pad = -len(order) % world
    return np.concatenate([order, order[:pad]])[rank::world]


class _Loss:
    """Eq. (9) on one prepared mesh (its masses, areas and components as tensors on the device)."""

    def __init__(self, mesh: PreparedMesh, device: torch.device):
        ops = mesh.ops
        self.masses = torch.as_tensor(ops.masses, dtype=torch.float32, device=device)
        self.areas = torch.as_tensor(ops.areas, dtype=torch.float32, device=device)
        self.components = torch.as_tensor(ops.components, device=device) if ops.n_components > 1 else None
        self.n_components = ops.n_components

    def __call__(self, X, R, X_gt, J_gt) -> tuple[torch.Tensor, dict[str, float]]:
        """``(loss, parts)`` of predictions ``X (B, n, 3)``, ``R (B, m, 3, 2)``; ``parts``: the float terms."""
        return total_loss(X, X_gt, R, J_gt, self.masses, self.areas, self.components, self.n_components)


@dataclass
class Samples:
    """The samples of one source mesh: standardized codes, targets and target jacobians on the training device.

    Attributes
    ----------
    mesh : PreparedMesh
    loss_fn : _Loss
        Of ``mesh``.
    z : (N, z_dim) tensor
    X : (N, n, 3) tensor
    J : (N, m, 3, 2) tensor
        Ground-truth jacobians in the triangle frames.
    """

    mesh: PreparedMesh
    loss_fn: _Loss
    z: torch.Tensor
    X: torch.Tensor
    J: torch.Tensor

    def __len__(self) -> int:
        return len(self.z)

    def loss(self, net, b: np.ndarray) -> tuple[torch.Tensor, dict[str, float], torch.Tensor]:
        """``(loss, parts, X)`` of the samples ``b`` (one batched forward pass and solve)."""
        b = torch.as_tensor(b, device=self.z.device)
        X, R = net(self.mesh, self.z[b])
        return (*self.loss_fn(X, R, self.X[b], self.J[b]), X)

    def maps(self, X: torch.Tensor, b: np.ndarray):
        """``(mesh, X, X_gt, J_gt)`` per sample of ``b`` as float64 arrays, for :func:`map_metrics`."""
        for i, k in enumerate(b):
            yield self.mesh, X[i].double().cpu().numpy(), self.X[k].double().cpu().numpy(), \
                self.J[k].double().cpu().numpy()


@dataclass
class PatchSamples:
    """The samples of a ``uv`` dataset: every sample is its own mesh (a disk patch), coded by PointNet.

    Attributes
    ----------
    meshes : list of PreparedMesh
    losses : list of _Loss
    points : (N, P, 6 + wks_dim) tensor
        PointNet input of each patch.
    X : list of (1, n_k, 2) tensors
        The SLIM maps.
    J : list of (1, m_k, 2, 2) tensors
        Their jacobians in the triangle frames.

    As in the paper (§4.1), a prediction is treated as two-dimensional: its third
    coordinate is ignored by the loss and the numbers (:func:`njf.uvmodel.uv_of`).
    """

    meshes: list
    losses: list
    points: torch.Tensor
    X: list
    J: list

    def __len__(self) -> int:
        return len(self.meshes)

    def loss(self, net, b: np.ndarray) -> tuple[torch.Tensor, dict[str, float], list]:
        """``(loss, parts, X)``: eq. (9) averaged over the patches ``b`` (one PointNet pass, one solve each)."""
        Xs, Rs = net([self.meshes[k] for k in b], self.points[torch.as_tensor(b, device=self.points.device)])
        Xs = [X[..., :2] for X in Xs]
        terms = [self.losses[k](X, R[..., :2, :], self.X[k], self.J[k]) for k, X, R in zip(b, Xs, Rs)]
        loss = torch.stack([t[0] for t in terms]).mean()
        parts = {key: float(np.mean([t[1][key] for t in terms])) for key in terms[0][1]}
        return loss, parts, Xs

    def maps(self, X: list, b: np.ndarray):
        """``(mesh, X, X_gt, J_gt)`` per patch of ``b`` as float64 arrays, for :func:`map_metrics`."""
        for x, k in zip(X, b):
            yield self.meshes[k], x[0].double().cpu().numpy(), self.X[k][0].double().cpu().numpy(), \
                self.J[k][0].double().cpu().numpy()


def read_patches(dataset, indices, features: FeatureOptions, device: torch.device, progress: bool = False
                 ) -> PatchSamples:
    """Prepare every patch of a ``uv`` dataset's samples (:func:`njf.prepare`, cached on disk) and its target,
    each scaled to unit size (:func:`njf.uvmodel.unit_scale`)."""
    from tqdm import tqdm

    from .uvmodel import scale_points, unit_scale

    f32 = dict(dtype=torch.float32, device=device)
    meshes, losses, points, X, J = [], [], [], [], []
    for k in tqdm(indices, desc="preparing patches", disable=not progress, leave=False):
        sample = dataset.sample(k)
        scale = unit_scale(sample["V"])  # every patch at unit size (see njf.uvmodel)
        with dataset.patch_of(k):
            mesh = prepare(scale * sample["V"], sample["F"], features)
        target = scale * sample["UV"]
        meshes.append(mesh)
        losses.append(_Loss(mesh, device))
        points.append(scale_points(sample["points"], scale))
        X.append(torch.as_tensor(target[None], **f32))
        J.append(torch.as_tensor(mesh.solver.jacobians(target)[None], **f32))
    return PatchSamples(meshes, losses, torch.as_tensor(np.stack(points), **f32), X, J)


def read_samples(dataset, indices, mesh: PreparedMesh, transfer=None, progress: bool = False
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Codes ``(N, z_dim)`` float64, targets ``(N, n, 3)`` and their jacobians ``(N, m, 3, 2)`` (float32, what
    training keeps) of some samples, on ``mesh``: the dataset's source, or another triangulation of it whose
    targets ``transfer`` (:class:`njf.evaluate.SurfaceTransfer`) interpolates from the source's.

    The dataset reader checks each sample's shapes against its z spec and source mesh. Jacobians are
    computed in float64 a few samples at a time (at 70K triangles all of them at once would need 10 GB).
    """
    from tqdm import tqdm

    Z, X = [], []
    for k in tqdm(indices, desc="reading samples", disable=not progress, leave=False):
        sample = dataset.sample(k)
        Z.append(sample["z"])
        X.append((sample["X"] if transfer is None else transfer.values(sample["X"])).astype(np.float32))
    X = np.stack(X)
    J = np.empty((len(X), mesh.ops.n_faces, 3, 2), dtype=np.float32)
    for s in range(0, len(X), 64):
        J[s:s + 64] = mesh.solver.jacobians(X[s:s + 64].astype(np.float64))
    return np.stack(Z), X, J


def chosen_architecture(arch: str, hidden: int, layers: int, encoder: dict | None = None) -> dict:
    """The description entries (:func:`njf.checkpoint.describe`) that a run's options decide, before any data."""
    return {"arch": "njf-mlp" if arch == "njf" else "global-mlp", "hidden": hidden, "n_layers": layers,
            "groups": GROUPS, "encoder": encoder}


def untrained_model(arch: str, feature_dim: int, z_dim: int, n_faces: int, hidden: int, layers: int,
                    encoder: dict | None = None) -> NJF:
    """An untrained :class:`NJF` around a :class:`JacobianMLP` (``"njf"``) or :class:`GlobalMLP`,
    built from the same description a model file stores (:func:`njf.checkpoint.build_model`);
    ``encoder`` (``{"in_dim", "code_dim"}``) adds a PointNet whose code is ``z``."""
    desc = {**chosen_architecture(arch, hidden, layers, encoder), "feature_dim": feature_dim, "z_dim": z_dim,
            "n_faces": n_faces}
    with torch.device("meta"):  # sized before a byte is allocated
        size = sum(p.numel() for p in build_model(desc).parameters())
    if size > MAX_PARAMETERS:
        raise OptionsError(f"train: the {desc['arch']} network (hidden {hidden}, {layers} layers"
                           f"{f', {n_faces:,} faces' if arch == 'global-mlp' else ''}) has {size:,} parameters "
                           f"({16 * size / 2**30:.0f} GiB with its gradients and Adam's moments); at most "
                           f"{MAX_PARAMETERS:,}")
    return build_model(desc)


def validate(model: NJF, data, procs: Processes, batch: int) -> dict:
    """Validation loss, L2-V and L2-J averaged over ``data`` (:class:`Samples` or :class:`PatchSamples`;
    every process takes its share; sums are reduced)."""
    mine = np.arange(procs.rank, len(data), procs.world)
    sums = [0.0, 0.0, 0.0, 0.0]  # loss, L2-V, L2-J, count
    with torch.no_grad():
        for s in range(0, len(mine), batch):
            b = mine[s:s + batch]
            loss, _, X = data.loss(model, b)
            sums[0] += loss.item() * len(b)
            for mesh, x, x_gt, j_gt in data.maps(X, b):
                m = map_metrics(mesh, x, x_gt, j_gt, full=False)
                sums[1] += m["L2-V"]
                sums[2] += m["L2-J"]
            sums[3] += len(b)
    loss, l2v, l2j, count = procs.sum(sums)
    return {"loss": loss / count, "L2-V": l2v / count, "L2-J": l2j / count}


# ---------------------------------------------------------------------------
# The training state file


def state_path(model_path) -> Path:
    """The training-state file next to a model file: ``MODEL.train-state``."""
    return Path(str(model_path) + ".train-state")


def save_state(path, model: NJF, optimizer: torch.optim.Optimizer, info: dict) -> None:
    """Write the training state atomically (safetensors: weights, Adam state, RNG; JSON metadata: ``info``)."""
    opt = optimizer.state_dict()
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    for pid, entry in opt["state"].items():
        tensors |= {f"optim.{pid}.{k}": torch.as_tensor(v).detach().cpu().contiguous() for k, v in entry.items()}
    tensors["rng.torch"] = torch.get_rng_state()
    meta = {"format": STATE_FORMAT, "format_version": str(STATE_VERSION),
            "state": json.dumps({**info, "param_groups": opt["param_groups"]})}
    write_safetensors(path, tensors, meta)


def read_state(path) -> tuple[dict, dict[str, torch.Tensor]]:
    """``(info, tensors)`` of a training-state file.

    Raises
    ------
    NJFError
        Missing, not a training state, or unreadable.
    """
    from safetensors import SafetensorError

    from .checkpoint import open_safetensors

    path = Path(path)
    if not path.is_file():
        raise NJFError(f"{path}: no training state to resume from (train without --resume first)")
    try:
        with open_safetensors(path, NJFError, "training state") as f:
            meta = f.metadata() or {}
            tensors = {k: torch.from_numpy(f.get_tensor(k)) for k in f.keys()}
        if meta.get("format") != STATE_FORMAT or meta.get("format_version") != str(STATE_VERSION):
            raise ValueError(f"format {meta.get('format')!r} version {meta.get('format_version')!r}")
        info = parse_json(meta["state"])
        _check_state(info)
        return info, tensors
    except (SafetensorError, OSError, ValueError, KeyError, TypeError) as e:
        raise NJFError(f"{path}: not a readable training state ({(str(e).splitlines() or [type(e).__name__])[0]})"
                       ) from None


#: The JSON entries of a training state and their types (``None`` allowed where listed twice).
_STATE_ENTRIES = {"epoch": (int,), "options": (dict,), "dataset": (dict,), "samples": (dict,), "history": (list,),
                  "best": (dict,), "plateau": (dict,), "z_standardization": (dict, type(None)),
                  "param_groups": (list,)}


def _number(low: float = -math.inf, high: float = math.inf, above: bool = False):
    """A test of a JSON value: a finite number from ``low`` (exclusive with ``above``) to ``high``."""
    return lambda v: is_finite_number(v) and (v > low if above else v >= low) and v <= high


def _count(v) -> bool:
    """A JSON integer at least 0."""
    return is_integer(v) and v >= 0


def _flag(v) -> bool:
    """A JSON ``true`` or ``false``."""
    return isinstance(v, bool)


_NUMBER, _RATE = (_number(), "a number"), (_number(0.0, MAX_LR, above=True), f"a rate in (0, {MAX_LR:g}]")
_OPTIONAL = (lambda v: v is None or is_finite_number(v), "a number or null")
#: The entries of each epoch's record in a training state's ``history``, and their tests.
_HISTORY_ENTRY = {"seconds": (_number(0.0), "at least 0"), "lr": _RATE, "train_loss": _NUMBER,
                  "train_vertex": _NUMBER, "train_jacobian": _NUMBER, "val_loss": _OPTIONAL, "val_L2-V": _OPTIONAL,
                  "val_L2-J": _OPTIONAL}
#: The fields of a :class:`Plateau` record, and their tests.
_PLATEAU = {"lr": _RATE, "min_lr": _RATE, "patience": (_count, "an integer at least 0"),
            "factor": (_number(0.0, 1.0, above=True), "in (0, 1]"), "threshold": (_number(0.0), "at least 0"),
            "best": _OPTIONAL, "bad_epochs": (_count, "an integer at least 0"), "done": (_flag, "true or false")}
#: The entries of an Adam parameter group, and their tests (Adam's flags may be missing: torch versions differ).
_ADAM_GROUP = {"lr": _RATE, "betas": (lambda v: is_number_list(v, 2) and all(0 <= b < 1 for b in v),
                                      "two numbers in [0, 1)"),
               "eps": (_number(0.0), "at least 0"), "weight_decay": (_number(0.0), "at least 0"),
               "params": (lambda v: isinstance(v, list) and all(map(_count, v)), "a list of parameter ids"),
               **{k: (lambda v: v is None or _flag(v), "true or false") for k in
                  ("amsgrad", "maximize", "capturable", "differentiable", "decoupled_weight_decay")},
               **{k: (lambda v: v is None or _flag(v), "true, false or null") for k in ("foreach", "fused")}}


def _check_entries(record, checks: dict, what: str) -> None:
    """Raise ``ValueError`` naming the first entry of the JSON object ``record`` that fails its test in ``checks``
    (``{key: (test, what it must be)}``)."""
    if not isinstance(record, dict):
        raise ValueError(f"{what} must be a JSON object, got {shown(record)}")
    for key, (test, wanted) in checks.items():
        if not test(record.get(key)):
            got = f"got {shown(record[key])}" if key in record else "it is missing"
            raise ValueError(f"{what}: {key!r} must be {wanted}, {got}")


def _check_state(info) -> None:
    """Raise ``ValueError`` naming what is wrong in a training state's JSON (hand edits, other versions).

    Every entry a resumed run uses is checked here, before any data is read: an edited ``best``, ``epoch``,
    ``history``, rate or standardization used to end in a traceback, some of them after an epoch of training.
    """
    if not isinstance(info, dict):
        raise ValueError("its description is not a JSON object")
    for key, types in _STATE_ENTRIES.items():
        if not isinstance(info.get(key), types) or isinstance(info.get(key), bool):
            raise ValueError(f"entry {key!r} is missing or not a {' or '.join(t.__name__ for t in types)}")
    counts = info["samples"]
    if not all(_count(counts.get(k)) for k in ("train", "val")):
        raise ValueError("entry 'samples' needs integer 'train' and 'val' counts")
    epoch = info["epoch"]
    if epoch < 1:  # the state is written after an epoch
        raise ValueError(f"entry 'epoch' must be at least 1, got {epoch}")
    _check_entries(info["best"], {"epoch": (lambda v: is_integer(v) and 1 <= v <= epoch, f"1 to {epoch}"),
                                  "value": _NUMBER}, "entry 'best'")
    history = info["history"]
    for i, record in enumerate(history):
        _check_entries(record, {"epoch": (lambda v, n=i + 1: is_integer(v) and v == n, str(i + 1)), **_HISTORY_ENTRY},
                       f"entry 'history' item {i}")
    if len(history) != epoch:
        raise ValueError(f"entry 'history' records {len(history)} epochs, entry 'epoch' is {epoch}")
    try:
        plateau = dataclasses.asdict(Plateau(**info["plateau"]))
    except TypeError:
        raise ValueError(f"entry 'plateau' must hold {', '.join(_PLATEAU)} (lr, min_lr and patience at least), "
                         f"got {shown(info['plateau'])}") from None
    _check_entries(plateau, _PLATEAU, "entry 'plateau'")
    if info["z_standardization"] is not None:
        Standardization.from_json(info["z_standardization"])
    for i, group in enumerate(info["param_groups"]):
        _check_entries(group, _ADAM_GROUP, f"entry 'param_groups' item {i}")
    options_from_dict(TrainOptions, info["options"], "entry 'options'")


def stored_standardization(info: dict, z_dim: int | None) -> Standardization | None:
    """The code standardization of a training state (:func:`read_state`, which checked it), for a data set whose
    code has ``z_dim`` entries (``None``: a ``uv`` set's PointNet code, which has none).

    Raises
    ------
    ValueError
        The state has none where the code has entries, or one of another length (a hand edit: a shorter one was
        broadcast over the code and trained on).
    """
    record = info["z_standardization"]
    if record is None and z_dim is not None:
        raise ValueError(f"it has no code standardization, which the data set's code of {z_dim} entries needs")
    if record is not None and z_dim is None:
        raise ValueError("it has a code standardization, which a uv data set's PointNet code has not")
    if record is not None and len(record["mean"]) != z_dim:
        raise ValueError(f"its code standardization is of length {len(record['mean'])}, the data set's code of "
                         f"length {z_dim}")
    return None if record is None else Standardization.from_json(record)


def restore_state(info: dict, tensors: dict, model: NJF, optimizer: torch.optim.Optimizer) -> None:
    """Load weights, Adam state and the torch RNG state from :func:`read_state`'s output.

    Raises
    ------
    RuntimeError, KeyError, ValueError, TypeError
        The tensors do not fit ``model`` and ``optimizer`` (see :func:`_adam_state`).
    """
    model.load_state_dict({k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")})
    optimizer.load_state_dict({"state": _adam_state(info, tensors, optimizer), "param_groups": info["param_groups"]})
    torch.set_rng_state(tensors["rng.torch"])


def _adam_state(info: dict, tensors: dict, optimizer: torch.optim.Optimizer) -> dict[int, dict]:
    """The ``optim.<id>.<key>`` tensors of a training state as an Adam ``state`` of ``optimizer``'s parameters.

    Adam reads its state only at its next step: a missing or misshapen tensor ended the first step of a resumed
    run in a ``KeyError`` or ``RuntimeError`` traceback, so every parameter's state is checked here.

    Raises
    ------
    ValueError
        A parameter without its complete state, a tensor of another shape or type, non-finite values, or a state
        for a parameter the stored groups do not list.
    """
    state: dict[int, dict] = {}
    for name, v in tensors.items():
        if name.startswith("optim."):
            _, pid, key = (*name.split(".", 2), "")[:3]
            if not (pid.isdigit() and key):
                raise ValueError(f"{name} names no parameter's state (optim.<parameter number>.<entry>)")
            state.setdefault(int(pid), {})[key] = v
    groups = info["param_groups"]
    ids = [(pid, g) for g in groups for pid in g["params"]]
    params = [p for g in optimizer.param_groups for p in g["params"]]
    if len(ids) != len(params) or len(groups) != len(optimizer.param_groups):
        raise ValueError(f"its optimizer has {len(ids)} parameters in {len(groups)} groups, the model "
                         f"{len(params)} in {len(optimizer.param_groups)}")
    unknown = sorted(set(state) - {pid for pid, _ in ids})
    if unknown:
        raise ValueError(f"optimizer state of parameter {unknown[0]}, which its parameter groups do not list")
    for (pid, group), param in zip(ids, params):
        keys = {"step", "exp_avg", "exp_avg_sq"} | ({"max_exp_avg_sq"} if group.get("amsgrad") else set())
        entry = state.get(pid, {})
        if set(entry) != keys:
            raise ValueError(f"optimizer state of parameter {pid} holds {', '.join(sorted(entry)) or 'nothing'}, "
                             f"expected {', '.join(sorted(keys))}")
        for key, v in entry.items():
            shape = torch.Size([]) if key == "step" else param.shape
            if v.shape != shape or not v.dtype.is_floating_point:
                raise ValueError(f"optim.{pid}.{key} holds {str(v.dtype).removeprefix('torch.')} of shape "
                                 f"{tuple(v.shape)}, expected floats of shape {tuple(shape)}")
            if not torch.isfinite(v).all():
                raise ValueError(f"optim.{pid}.{key} holds values that are not finite")
    return state


def resumed_options(stored: dict, given) -> TrainOptions:
    """The interrupted run's options with the changes :data:`RESUMABLE` allows.

    Parameters
    ----------
    stored : dict
        Options recorded in the training state.
    given : TrainOptions, mapping or None
        Options asked for now (a mapping names only the ones the user set).

    Raises
    ------
    OptionsError
        Asking to change an option that must stay the same.
    """
    given = dataclasses.asdict(given) if isinstance(given, TrainOptions) else dict(given or {})
    fixed = {k: v for k, v in given.items() if k not in RESUMABLE and k in stored and stored[k] != v}
    if fixed:
        raise OptionsError("--resume: " + ", ".join(f"{k} is {stored[k]!r} in the interrupted run, not {v!r}"
                                                    for k, v in fixed.items()))
    return options_from_dict(TrainOptions, {**stored, **given}, "train")


# ---------------------------------------------------------------------------
# Starting from a model file (--init)

#: Description entries a model file given to ``--init`` must share with the run it starts.
INIT_MUST_MATCH = ("arch", "feature_dim", "z_dim", "n_faces", "hidden", "n_layers", "groups", "encoder",
                   "features", "z", "mesh_hash")


def _shown(value, width: int = 60) -> str:
    text = json.dumps(value)
    return text if len(text) <= width else text[:width - 3] + "..."


def check_fits(path, desc: dict, description: dict, keys) -> None:
    """Refuse the ``--init`` file ``path`` (description ``desc``) if it differs from the run's ``description`` in
    any of ``keys``; every differing entry is named."""
    mine = json.loads(json.dumps(description))
    differ = [k for k in keys if desc.get(k) != mine.get(k)]
    if differ:
        raise NJFError(f"--init {path}: the model does not fit this run: "
                       + "; ".join(f"{k} is {_shown(desc.get(k))} there, {_shown(mine.get(k))} here" for k in differ))


def initial_weights(path, description: dict, norm: Standardization | None) -> tuple[NJF, dict]:
    """The model in the file ``path``, to train on from there (``--init``: fine-tuning, or more epochs after a
    run whose training state is gone).

    Parameters
    ----------
    path : path-like
        A model file of the same architecture, features, code and training mesh as ``description``.
    description : dict
        The run's description of its untrained model (:func:`njf.checkpoint.describe`).
    norm : Standardization or None
        The run's code standardization: model files take raw codes, so the first layer is unfolded into it.

    Returns
    -------
    model : NJF
        Built from the file's description, which equals the run's in every entry of :data:`INIT_MUST_MATCH`.
    record : dict
        What the new model file records about its start: ``path``, the file's SHA-256, its training record
        (without the per-epoch history) and how many epochs that had.

    Raises
    ------
    ModelFileError
        The file is missing or not a model file.
    NJFError
        It does not fit the run; every differing entry is named.
    """
    loaded, desc, _ = load_model(path)
    check_fits(path, desc, description, INIT_MUST_MATCH)
    training = desc.get("training") or {}
    record = {"model": str(path), "sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest(),
              "epochs": len(training.get("history") or []),
              "training": {k: v for k, v in training.items() if k != "history"}}
    return (norm.unfold(loaded) if norm else loaded), record


# ---------------------------------------------------------------------------
# train()


def _handle_regions(z_spec: dict, transfer, mesh_name: str) -> dict[str, np.ndarray] | None:
    """A handle code's regions on the mesh trained on, ``name -> (k,) int64`` vertex indices (carried from the data
    set's source by ``transfer`` where it is another mesh); ``None`` for other codes.

    Raises
    ------
    NJFError
        A handle gets no vertex of that mesh (:func:`njf.evaluate.carried_regions`).
    """
    if z_spec.get("kind") != "handles":
        return None
    regions = {h["name"]: np.asarray(h["region"], dtype=np.int64) for h in z_spec["handles"]}
    return regions if transfer is None else carried_regions(transfer, regions, mesh_name)


def _model_files(mesh: PreparedMesh, z_spec: dict, regions: dict[str, np.ndarray] | None
                 ) -> tuple[dict, dict[str, np.ndarray]]:
    """The z spec as written to model files (handle ``regions``, those of :func:`_handle_regions`, moved out of it)
    and the extra arrays."""
    extras = {"source_vertices": mesh.V, "source_faces": mesh.F}
    if regions is not None:
        extras |= {f"region.{name}": region for name, region in regions.items()}
        z_spec = {**z_spec, "handles": [{k: v for k, v in h.items() if k != "region"} for h in z_spec["handles"]]}
    return z_spec, extras


def _does_not_fit(out: Path, err: Exception) -> NJFError:
    """The one-line error of a training state next to ``out`` that does not fit the run resuming it."""
    detail = (str(err).splitlines() or [type(err).__name__])[0][:200]
    return NJFError(f"{state_path(out)}: the training state does not fit this run ({detail})")


class _Run:
    """One training run in one process: data and model set up (or restored), then :meth:`epochs` and :meth:`finish`.

    ``info`` and ``tensors`` are a training state (:func:`read_state`) to continue from, or empty.
    """

    def __init__(self, data, out: Path, opts: TrainOptions, procs: Processes, info: dict, tensors: dict,
                 progress: bool, mesh=None, set_lr: float | None = None, init=None):
        from .dataset import Dataset

        self.out, self.opts, self.procs, self.say = out, opts, procs, progress and procs.main
        if opts.precision == "bfloat16" and not native_bf16(procs.device.type):
            raise NJFError(f"--precision bfloat16: this {procs.device.type.upper()} has no native bf16 (emulated, it is "
                           f"slower than float32); use --precision float32")
        self.t_start = time.perf_counter()
        self.dataset = Dataset(data)
        self._note(self.dataset.unfinished_note())
        identity = dataset_identity(self.dataset)
        if info and not same_dataset(info["dataset"], self.dataset):
            raise NJFError(f"--resume: {data} is not the dataset the interrupted run trained on")
        if opts.batch % procs.world:
            raise NJFError(f"--batch {opts.batch} must be a multiple of the {procs.world} training processes")
        self.patches = self.dataset.kind == "uv"
        if self.patches and opts.compile:
            raise NJFError(f"--compile: {data} is a uv data set, a mesh per sample and a compiled graph per mesh "
                           f"size; train it without --compile")
        if self.patches and opts.arch != "njf":
            raise NJFError(f"{data}: a uv data set has a mesh per sample; the global-MLP baseline needs one mesh")
        if self.patches and mesh is not None:
            raise NJFError(f"--mesh {mesh}: a uv data set has a mesh per sample; there is no source surface")
        encoder = {"in_dim": self.dataset.point_shape[1], "code_dim": CODE_DIM} if self.patches else None
        if init is not None:  # what the options and the data set's kind decide, before any mesh is prepared
            known = {**chosen_architecture(opts.arch, opts.hidden, opts.layers, encoder),
                     "features": dataclasses.asdict(opts.features)}
            check_fits(init, read_description(init), known, tuple(known))
        V, F, self.transfer = (None, None, None) if self.patches else other_mesh(self.dataset, mesh)
        # Before any sample is read: a handle with no vertex of --mesh was found when the first model was saved.
        regions = None if self.patches else _handle_regions(self.dataset.z_spec, self.transfer, f"--mesh {mesh}")
        self.mesh = None if self.patches else prepare(V, F, opts.features)
        self._note(None if self.mesh is None else self.mesh.cache_note)
        self.other_mesh_hash = None if self.transfer is None else self.mesh.hash  # None: the source (older states)
        if info and info.get("other_mesh_hash") != self.other_mesh_hash:
            raise NJFError(f"--resume: the interrupted run trained on another mesh than {mesh or 'the source'}")
        self.train_idx, self.val_idx = self.dataset.split(opts.val, opts.seed)
        if len(self.train_idx) == 0:
            dropped = self.dataset.dropped()
            why = f"; the generator dropped {dropped:,} of its draws: see its samples/*.dropped.json" if dropped else ""
            if len(self.val_idx):  # blamed the generator's drops alone, which may have left samples enough
                raise NJFError(f"{data}: no training samples: --val {opts.val:g} puts all {len(self.val_idx):,} "
                               f"finished samples in the validation split; give a smaller --val{why}")
            raise NJFError(f"{data}: no training samples (the dataset holds {len(self.dataset.indices())}{why})")
        counts = {"train": len(self.train_idx), "val": len(self.val_idx)}
        if info and info["samples"] != counts:
            raise NJFError(f"--resume: {data} now holds {counts['train']} + {counts['val']} finished samples, the "
                           f"interrupted run had {info['samples']['train']} + {info['samples']['val']}")
        try:  # before any sample is read
            stored_norm = stored_standardization(info, self.dataset.z_dim) if info else None
        except ValueError as e:
            raise _does_not_fit(out, e) from None
        splits = [(name, idx) for name, idx in (("train", self.train_idx), ("val", self.val_idx)) if len(idx)]
        torch.manual_seed(opts.seed)
        if self.patches:
            self.norm = None  # the code comes from the PointNet encoder, trained with the rest
            self.sets = {name: read_patches(self.dataset, idx, opts.features, procs.device, self.say)
                         for name, idx in splits}
            first = self.sets["train"].meshes[0]
            self.model = untrained_model(opts.arch, first.features.shape[1], CODE_DIM, first.ops.n_faces,
                                         opts.hidden, opts.layers, encoder)
            self.z_spec, self.extras = self.dataset.z_spec, {}
        else:
            raw = {name: read_samples(self.dataset, idx, self.mesh, self.transfer, self.say) for name, idx in splits}
            self.norm = stored_norm if info else Standardization.fit(raw["train"][0])
            f32 = dict(dtype=torch.float32, device=procs.device)
            loss_fn = _Loss(self.mesh, procs.device)
            self.sets = {name: Samples(self.mesh, loss_fn, torch.as_tensor(self.norm(Z), **f32),
                                       torch.as_tensor(X, **f32), torch.as_tensor(J, **f32))
                         for name, (Z, X, J) in raw.items()}
            self.model = untrained_model(opts.arch, self.mesh.features.shape[1], self.sets["train"].z.shape[1],
                                         self.mesh.ops.n_faces, opts.hidden, opts.layers)
            self.z_spec, self.extras = _model_files(self.mesh, self.dataset.z_spec, regions)
        started = info.get("init")  # a resumed run keeps the record of the file it started from
        if init is not None:
            self.model, started = initial_weights(init, self._describe(self.model, {}), self.norm)
        self.model = self.model.to(procs.device)
        # Compiled on the first training step (one graph per batch size), used only inside _steps().
        self._compiled = torch.compile(self.model.net.forward, dynamic=False) if opts.compile else None
        self._compile_proven = False  # set by the first compiled step that ran
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=opts.lr)
        self.plateau = Plateau(opts.lr, opts.min_lr, opts.patience)
        self.history, self.best, self.start = [], None, 0
        self.training = {"data": str(data), "dataset": identity, "options": dataclasses.asdict(opts),
                         "world_size": procs.world, "device": str(procs.device),
                         "samples": counts, "mesh": None if mesh is None else str(mesh), "init": started}
        if info:
            try:
                restore_state(info, tensors, self.model, self.optimizer)
                self.plateau = Plateau(**info["plateau"])
            except (RuntimeError, KeyError, ValueError, TypeError) as e:  # tensors or entries edited or truncated
                raise _does_not_fit(out, e) from None
            self.history, self.best, self.start = info["history"], info["best"], info["epoch"]
            if set_lr is not None:  # a manual drop: the plateau rule goes on from this rate
                self._set_rate(set_lr)
                self.plateau.bad_epochs = 0

    def _note(self, line: str | None) -> None:
        """A ``note:`` line on stderr, from the main process only (nothing for ``None``)."""
        if line and self.procs.main:
            say(f"note: {line}", file=sys.stderr)

    def _describe(self, model: NJF, extra: dict) -> dict:
        return describe(model, self.opts.features, self.z_spec, mesh_hash=self.mesh and self.mesh.hash, **extra)

    def description(self, model: NJF, metrics: dict) -> dict:
        """The model file's description of ``model`` (the best so far) with ``metrics``."""
        return self._describe(model, {
            "z_standardization": self.norm and {**self.norm.to_json(), "folded": True},
            "training": {**self.training, "history": self.history, "best_epoch": self.best["epoch"]},
            "metrics": metrics})

    def _set_rate(self, lr: float) -> None:
        """Run the next epochs at ``lr``: the rate the plateau rule goes on from (and the history records) and Adam's."""
        self.plateau.lr = lr
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    @contextlib.contextmanager
    def _steps(self):
        """Training steps in ``opts.precision``, compiled with ``opts.compile`` (outside: float32, eager)."""
        net = self.model.net
        if self.opts.precision == "bfloat16":
            net.autocast_dtype = torch.bfloat16
        if self._compiled is not None:
            net.forward = self._compiled  # an instance attribute: nn.Module.__call__ takes it over the method
        try:
            yield
        finally:
            net.autocast_dtype = None
            net.__dict__.pop("forward", None)

    def _step(self, data, net, b: np.ndarray) -> tuple[torch.Tensor, dict]:
        """One optimizer step on the targets ``b``; the first compiled one says clearly if compilation fails."""
        try:
            loss, parts, _ = data.loss(net, b)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
        except Exception as e:  # noqa: BLE001 - a compiler failure can be any exception type
            if self._compiled is None or self._compile_proven:
                raise
            detail = " ".join(str(e).split())[:200] or type(e).__name__
            raise NJFError(f"--compile: torch.compile failed here ({detail}); train without --compile") from None
        self.optimizer.step()
        self._compile_proven = self._compiled is not None
        return loss, parts

    def _train_epoch(self, net, epoch: int) -> dict:
        """One pass over the training samples; the mean loss and its two terms over all processes."""
        from tqdm import tqdm

        data, procs = self.sets["train"], self.procs
        mine = shard(epoch_order(len(data), self.opts.seed, epoch), procs.rank, procs.world)
        step = self.opts.batch // procs.world
        sums = np.zeros(4)  # loss, vertex, jacobian, count
        self.model.train()
        with self._steps(), tqdm(total=len(mine) * procs.world, desc=f"epoch {epoch + 1}/{self.opts.epochs}",
                                 disable=not self.say, leave=False) as bar:
            for s in range(0, len(mine), step):
                b = mine[s:s + step]
                loss, parts = self._step(data, net, b)
                value = loss.item()
                if not math.isfinite(value):  # at once: a diverged run would otherwise finish its epoch on NaNs
                    raise NJFError(f"training diverged (loss {value} after {s + len(b)} of this process's "
                                   f"{len(mine)} samples of epoch {epoch + 1}); try a lower --lr")
                sums += len(b) * np.array([value, parts["vertex"], parts["jacobian"], 1.0])
                bar.update(len(b) * procs.world)
                bar.set_postfix(loss=f"{value:.4g}", vertex=f"{parts['vertex']:.3g}",
                                jacobian=f"{parts['jacobian']:.3g}")
        loss, vertex, jacobian, count = procs.sum(sums.tolist())
        return {"loss": loss / count, "vertex": vertex / count, "jacobian": jacobian / count}

    def _stop_reason(self, next_seconds: float) -> str | None:
        """``"plateau"``, ``"time limit"`` (an epoch of ``next_seconds`` would end past it) or None."""
        if self.plateau.done:
            return "plateau"
        elapsed = time.perf_counter() - self.t_start
        if self.opts.time_limit and elapsed + next_seconds > 60.0 * self.opts.time_limit:
            return "time limit"
        return None

    def epochs(self) -> str:
        """Train until the epoch count, a plateau at the minimum rate or the time limit; returns which."""
        from tqdm import tqdm

        procs = self.procs
        net = self.model
        if procs.world > 1:
            net = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[procs.device] if procs.device.type == "cuda" else None)
        last_seconds = 0.0
        for epoch in range(self.start, self.opts.epochs):
            stop = self._stop_reason(last_seconds)
            if stop and self.best is None:
                raise NJFError(f"--time-limit {self.opts.time_limit:g} min: no time left for one epoch after "
                               f"{time.perf_counter() - self.t_start:.0f} s of set-up")
            if stop:
                return stop
            if self.opts.schedule == "cosine":
                self._set_rate(self.opts.cosine_rate(epoch))
            t0 = time.perf_counter()
            tr = self._train_epoch(net, epoch)
            self.model.eval()
            va = (validate(self.model, self.sets["val"], procs, self.opts.batch)
                  if "val" in self.sets else None)
            value = (va or tr)["loss"]
            if not math.isfinite(value):
                raise NJFError(f"training diverged (loss {value} in epoch {epoch + 1}); try a lower --lr")
            lr = self.plateau.lr
            if self.opts.schedule == "plateau":
                self.plateau.step(value)
                self._set_rate(self.plateau.lr)
            last_seconds = time.perf_counter() - t0
            self.history.append({"epoch": epoch + 1, "seconds": last_seconds, "lr": lr,
                                 "train_loss": tr["loss"], "train_vertex": tr["vertex"],
                                 "train_jacobian": tr["jacobian"],
                                 **{f"val_{k}": (va or {}).get(k) for k in ("loss", "L2-V", "L2-J")}})
            improved = self.best is None or value < self.best["value"]
            if improved:
                self.best = {"epoch": epoch + 1, "value": value}
            if procs.main:
                self._write(improved, va)
            if self.say:
                v = f"val loss {va['loss']:.4g}, L2-V {va['L2-V']:.3f}, L2-J {va['L2-J']:.3f}" if va else "no val"
                tqdm.write(f"epoch {epoch + 1}: {last_seconds:.1f} s, lr {lr:.0e}, "
                           f"train loss {tr['loss']:.4g}, {v}{' (best)' if improved else ''}")
        return self._stop_reason(0.0) or "epochs"

    def _write(self, improved: bool, va: dict | None) -> None:
        """Write the best model (when it improved) and then the training state, each atomically."""
        if improved:
            best = (self.norm.fold(self.model) if self.norm else copy.deepcopy(self.model)).cpu()
            save_model(self.out, best, self.description(best, {"epoch": self.best["epoch"], **(va or {})}),
                       self.extras)
        save_state(state_path(self.out), self.model, self.optimizer,
                   {"epoch": self.history[-1]["epoch"], "options": self.training["options"],
                    "dataset": self.training["dataset"], "samples": self.training["samples"],
                    "other_mesh_hash": self.other_mesh_hash, "init": self.training["init"],
                    "history": self.history, "best": self.best,
                    "plateau": dataclasses.asdict(self.plateau),
                    "z_standardization": self.norm and self.norm.to_json()})

    def finish(self, applied: tuple | None = None) -> tuple[NJF, dict]:
        """Evaluate the best model in full (and on ``applied``, the ``(path, V, F, transfer)`` of another
        triangulation, :func:`njf.evaluate.other_mesh`); write it again with those metrics."""
        model, _, _ = load_model(self.out)
        description = self.description(model, {})
        split, indices = ("val", self.val_idx) if len(self.val_idx) else ("train", self.train_idx)
        if self.patches:
            from .uvmodel import evaluate_uv

            result = evaluate_uv(model, description, self.dataset, indices)
        else:
            result = evaluate_model(self.mesh, live_predictor(model, description, self.mesh, "source"),
                                    self.dataset, indices, self.transfer)
        # A few per-sample numbers, so a test can regenerate those samples and check the file's claims.
        metrics = {"split": split, "epoch": self.best["epoch"], **_without_samples(result),
                   "check": result["per_sample"][:CHECK_SAMPLES]}
        if applied is not None:
            apply_mesh, V, F, transfer = applied
            mesh = prepare_for(description, V, F)
            predictor = live_predictor(model, description, mesh, str(apply_mesh))
            metrics["apply_mesh"] = {"mesh": str(apply_mesh), **_without_samples(
                evaluate_model(mesh, predictor, self.dataset, indices, transfer))}
        description = self.description(model, metrics)
        save_model(self.out, model, description, self.extras)
        return model, description


def train(data, out, options: TrainOptions | dict | None = None, resume: bool = False, apply_mesh=None,
          progress: bool = True, mesh=None, set_lr: float | None = None, init=None) -> TrainResult | None:
    """Train a model on a dataset and write the best one to ``out``.

    Parameters
    ----------
    data : path-like
        Dataset folder (:class:`njf.dataset.Dataset`).
    out : path-like
        Model file to write; the training state goes to :func:`state_path` ``(out)``.
    options : TrainOptions or dict, optional
        With ``resume``, a dict names only the options to change (see :data:`RESUMABLE`).
    resume : bool
        Continue the run whose state is next to ``out``.
    apply_mesh : path-like, optional
        Another triangulation of the source surface: the final model is also evaluated
        on it (as ``eval --mesh``) into ``metrics["apply_mesh"]``. Refused up front for
        the global-MLP baseline.
    progress : bool
        Show progress bars and one line per epoch (rank 0 only).
    mesh : path-like, optional
        Train on this other triangulation of the source surface instead, with the ground truth (and handle
        regions) transferred by closest point, as ``eval --mesh`` does: how the global-MLP baseline is trained
        at a resolution where solving ARAP for every sample costs too much (70K triangles: 71 s a sample here).
    set_lr : float, optional
        With ``resume``: continue at this learning rate (a manual drop, e.g. when a time limit ended the run
        before its plateau); the plateau rule then goes on from it (history records each epoch's rate).
    init : path-like, optional
        Start from this model file's weights instead of random ones (:func:`initial_weights`): fine-tuning on
        more data, or more epochs after a run whose training state is gone. Adam starts afresh at ``lr`` and the
        schedule runs from its first epoch; not with ``resume``.

    Returns
    -------
    TrainResult, or None in processes other than rank 0
    """
    out = Path(out)
    if init is not None and resume:
        raise OptionsError(f"--init {init}: --resume continues from the training state's weights; give one of them")
    # Rank 0 holds the model's lock for the whole run, from before a resumed run reads its state (a run ending
    # meanwhile would leave it an older one). The rank is torchrun's, known before the process group exists.
    with _writing(out, int(os.environ.get("RANK", "0")) == 0):
        return _train(data, out, options, resume, apply_mesh, progress, mesh, set_lr, init)


def _train(data, out: Path, options, resume: bool, apply_mesh, progress: bool, mesh, set_lr, init) -> TrainResult | None:
    """:func:`train` with rank 0's lock held."""
    info, tensors = read_state(state_path(out)) if resume else ({}, {})
    opts = (resumed_options(info["options"], options) if resume else
            options if isinstance(options, TrainOptions) else options_from_dict(TrainOptions, options, "train"))
    if set_lr is not None and not (resume and 0 < set_lr <= MAX_LR):
        raise OptionsError(f"--set-lr {set_lr}: needs --resume and a rate in (0, {MAX_LR:g}]")
    if set_lr is not None and opts.schedule != "plateau":
        raise OptionsError(f"--set-lr {set_lr}: the {opts.schedule} schedule sets every epoch's rate itself")
    if opts.arch == "global-mlp" and apply_mesh is not None:
        raise NJFError("--apply-mesh: the global-MLP baseline cannot be applied to another triangulation")
    _check_out(out, resume)
    with processes(opts.device) as procs:
        run = _Run(data, out, opts, procs, info, tensors, progress, mesh, set_lr, init)
        if procs.main and not resume and state_path(out).is_file():  # a job script's rerun lost its run silently
            say(f"note: {state_path(out)}: replacing an earlier run's training state (--resume continues that run)",
                file=sys.stderr)
        if run.patches and apply_mesh is not None:
            raise NJFError("--apply-mesh: a uv model is applied to each patch itself; there is no source surface")
        # Read and matched before the first epoch: a typo in it used to end the run after all its training.
        applied = None if apply_mesh is None else (apply_mesh, *other_mesh(run.dataset, apply_mesh))
        stopped = run.epochs()
        if not procs.main:
            return None
        model, description = run.finish(applied)
        return TrainResult(model, description, out, stopped)


def _missing(path: Path) -> bool:
    """Whether ``path`` does not exist; ``False`` where that cannot be told (a name too long, a folder the user may
    not search: the destination's own check says so, and such a folder is not this run's to remove)."""
    try:
        path.stat()
    except FileNotFoundError:
        return True
    except OSError:
        return False
    return False


@contextlib.contextmanager
def _writing(out: Path, main: bool):
    """Rank 0's lock on ``out`` for the whole run (:func:`njf.locks.held`): a second training into the same model
    file is refused at once. Two used to run side by side, and a later ``--resume`` wrote one run's weights
    under the other's description and history.

    The model's folder is created for the lock; a run that fails leaves none of the folders it created behind
    while they are empty (a refused ``--data`` left ``new/sub/`` where nothing had been written)."""
    if not main:
        yield
        return
    target = Path(os.path.realpath(out))  # a link and its target are one model file, so one lock
    created = [p for p in (target.parent, *target.parent.parents) if _missing(p)]  # innermost first
    with contextlib.suppress(OSError):  # a new folder: created now, not by the first save, so the lock holds from the start
        target.parent.mkdir(parents=True, exist_ok=True)
    try:
        with held(target.parent / f".{target.name[:100]}.lock", str(out)):
            yield
    except BaseException:
        for folder in created:
            with contextlib.suppress(OSError):  # not empty: something of this run, or of another, is in it
                folder.rmdir()
        raise


def _check_out(out: Path, resume: bool) -> None:
    """Refuse, before any work, an ``--out`` that training could not write, or would replace though it is not
    a model file (``--out DATA/dataset.json`` replaced the data set's own description with a model)."""
    check_destination(out)
    check_destination(state_path(out))
    if out.is_file() and not resume:
        try:
            read_description(out)
        except ModelFileError:
            raise NJFError(f"{out}: exists and is not an NJF model file (training would replace it); "
                           f"choose another --out") from None


def _without_samples(result: dict) -> dict:
    return {k: v for k, v in result.items() if k != "per_sample"}


# ---------------------------------------------------------------------------
# Command line

_OPTION_NAMES = {f.name for f in dataclasses.fields(TrainOptions)}


def _cmd_train(args) -> int:
    from .runtime import set_threads

    set_threads(args.threads)
    given = {k: v for k, v in vars(args).items() if k in _OPTION_NAMES}
    result = train(args.data, args.out, given, resume=args.resume, apply_mesh=args.apply_mesh, mesh=args.mesh,
                   set_lr=args.set_lr, init=args.init)
    if result is None:  # not rank 0
        return 0
    h, m = result.history, result.description["metrics"]
    per_epoch = np.mean([e["seconds"] for e in h]) if h else 0.0
    say(f"wrote {result.path}: best epoch {m['epoch']} of {len(h)} (stopped: {result.stopped}; "
        f"{per_epoch:.2f} s per epoch); {m['split']} L2-V {m['L2-V']:.3f}, L2-J {m['L2-J']:.3f}, "
        + (f"L2-N {m['L2-N']:.2f}, " if "L2-N" in m else "")
        + f"flips {m['flips_avg']:.1f}, live {m['hz']:.0f} Hz")
    return 0


#: Help of each option's flag (``--name-with-dashes``; its type and default come from :class:`TrainOptions`).
_FLAG_HELP = {
    "epochs": "most epochs, a resumed run's earlier ones included",
    "batch": "targets per optimizer step, over all processes",
    "lr": "initial Adam learning rate",
    "min_lr": "rate after the first plateau; a plateau at this rate ends training (cosine: the last rate)",
    "patience": "epochs without improvement that make a plateau",
    "schedule": "plateau (the paper's tenfold drop) or cosine (lr to min-lr over --epochs)",
    "precision": "float32, or bfloat16 for the MLP's hidden products in training steps (native bf16 only)",
    "compile": "run the MLP of training steps through torch.compile (njf arch, one mesh; first step compiles)",
    "val": "fraction of the samples held out for validation",
    "seed": "seed of the initial weights, the split and every epoch's order",
    "device": f"{', '.join(DEVICES)} (auto: CUDA when available)",
    "arch": "njf (the per-triangle MLP) or global-mlp (the fixed-triangulation baseline of section 4.4)",
    "hidden": "width of the hidden layers",
    "layers": "number of linear layers",
    "wks_dim": "wave-kernel signature size of the centroid features",
    "n_eigen": "Laplacian eigenpairs for the wave-kernel signature",
    "time_limit": "minutes this run may take, 0 for no limit; it stops before an epoch that would end past it",
}


def add_parser(subparsers) -> None:
    """Register the ``train`` command on an ``argparse`` subparsers object."""
    p = subparsers.add_parser("train", help="train a model on a dataset (resumable; torchrun for several GPUs)")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--out", required=True, help="model file to write (the best model)")
    defaults = TrainOptions()
    for name, text in _FLAG_HELP.items():
        default = getattr(defaults, name)
        # SUPPRESS: an option not given stays out of the namespace, so --resume can tell what was asked for.
        if isinstance(default, bool):
            p.add_argument("--" + name.replace("_", "-"), action=argparse.BooleanOptionalAction,
                           default=argparse.SUPPRESS, help=f"{text} (default: {'on' if default else 'off'})")
            continue
        p.add_argument("--" + name.replace("_", "-"), type=type(default), default=argparse.SUPPRESS,
                       help=f"{text} (default {default:g})" if isinstance(default, float) else
                       f"{text} (default {default})")
    p.add_argument("--resume", action="store_true",
                   help="continue the run whose state is in MODEL.train-state, with its options; only "
                   f"{', '.join('--' + k.replace('_', '-') for k in RESUMABLE)} may be given anew, and "
                   "--threads, which is not part of the run (a resumed run keeps the interrupted one's time limit "
                   "unless --time-limit is given)")
    p.add_argument("--apply-mesh", metavar="FILE",
                   help="also evaluate the final model on this other triangulation of the source surface")
    p.add_argument("--mesh", metavar="FILE",
                   help="train on this other triangulation of the source surface, ground truth transferred by "
                        "closest point (the global-MLP baseline at a resolution ARAP is too slow to solve at)")
    p.add_argument("--set-lr", type=float, metavar="LR",
                   help="with --resume: continue at this learning rate (a manual drop); the plateau rule goes on")
    p.add_argument("--init", metavar="MODEL",
                   help="start from this model file's weights (same architecture, code and mesh; a fresh optimizer "
                        "and schedule): fine-tuning, or more epochs after a run whose training state is gone")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: torch's choice)")
    p.set_defaults(func=_cmd_train)
