"""The live inference path: ``z -> MLP -> solve -> vertices`` with everything else precomputed.

What does not change per frame is done once in :class:`Predictor`'s constructor:

* the centroid-feature half of the first layer, ``C W_c^T`` (the paper's MLP
  sees ``[z, c_i]``; only ``W_z z + b`` depends on the frame);
* the identity of ``P_i = f + I``, folded into the last layer's bias, and the
  last layer's rows permuted so its output already is the right-hand side's
  ``(3m, 3)`` layout;
* the restriction ``P_i B_i`` is skipped: ``∇^T A`` only sees the in-plane
  action of ``P_i``, so the right-hand side is the same (checked in the tests);
* rows are processed in fixed-size chunks that stay in cache, into
  preallocated buffers (the last chunk is padded so every call has one shape).

``dtype="bfloat16"`` runs the hidden layers on the CPU's bf16 units (AMX where
present) and ``compile=True`` fuses GroupNorm+ReLU with torch.compile; both
change predictions by a measured amount (see the tests and the benchmark).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as Fn

from .errors import NJFError
from .model import JacobianMLP


@dataclass(frozen=True)
class InferenceOptions:
    """Settings of the live path.

    Attributes
    ----------
    dtype : {"float32", "bfloat16"}
        Precision of the hidden layers.
    compile : bool
        Fuse each chunk's layers with ``torch.compile`` (first call compiles).
    chunk : int
        Triangles per chunk.
    """

    dtype: str = "float32"
    compile: bool = False
    chunk: int = 4096


# Output index 3*j + d of the permuted last layer holds P[d, j] (row-major index 3*d + j).
_TRANSPOSE9 = np.array([3 * d + j for j in range(3) for d in range(3)])


def _chunk_layers(h, weights, biases, norms, groups: int):
    """Hidden and last layers of one chunk: (GroupNorm -> ReLU -> Linear) per layer."""
    for (g, b), W, c in zip(norms, weights, biases):
        h = torch.addmm(c, Fn.group_norm(h, groups, g, b).relu(), W)
    return h


class Predictor:
    """Fast repeated inference of one model on one prepared mesh.

    Parameters
    ----------
    net : JacobianMLP
    mesh : PreparedMesh
    options : InferenceOptions, optional

    Examples
    --------
    >>> pred = Predictor(model.net, prepared)
    >>> X = pred.predict(z)            # (n, 3) float64
    >>> pred.timings                   # seconds of the last call per stage
    """

    def __init__(self, net: JacobianMLP, mesh, options: InferenceOptions | None = None):
        if not isinstance(net, JacobianMLP):
            raise NJFError("the live predictor needs a per-triangle JacobianMLP model")
        opts = options or InferenceOptions()
        if opts.dtype not in ("float32", "bfloat16"):
            raise NJFError(f"inference dtype must be float32 or bfloat16, got {opts.dtype!r}")
        self.options, self.mesh, self.net = opts, mesh, net
        dt = getattr(torch, opts.dtype)
        m, chunk = mesh.ops.n_faces, max(1, min(opts.chunk, mesh.ops.n_faces))
        self._m, self._chunk = m, chunk
        self._m_pad = -(-m // chunk) * chunk
        with torch.no_grad():
            Wz, Wc, b = (t.detach().float() for t in net.split_first())
            feats = torch.as_tensor(mesh.features, dtype=torch.float32)
            H0 = torch.zeros(self._m_pad, net.hidden, dtype=dt)
            H0[:m] = (feats @ Wc.T).to(dt)
            self._H0, self._Wz, self._b = H0, Wz, b
            layers = [*net.hidden_layers, net.last]
            self._weights = [l.weight.detach().T.contiguous().to(dt) for l in layers]
            self._biases = [l.bias.detach().to(dt) for l in layers]
            perm = torch.as_tensor(_TRANSPOSE9)
            self._weights[-1] = self._weights[-1][:, perm].contiguous()
            last_bias = net.last.bias.detach().float()[perm] + torch.eye(3).flatten()
            self._biases[-1] = last_bias.to(dt)
            self._norms = [(n.weight.detach().to(dt), n.bias.detach().to(dt)) for n in net.norms]
        self._out = torch.empty(self._m_pad, 9, dtype=torch.float32)
        self._run = torch.compile(_chunk_layers, dynamic=False) if opts.compile else _chunk_layers
        self._dt = dt
        self.timings: dict[str, float] = {}

    @property
    def z_dim(self) -> int:
        return self.net.z_dim

    def matrices(self, z) -> np.ndarray:
        """The predicted ``P_i`` as the right-hand side's layout ``(m, 3, 3)`` with ``[i, j, d] = P_i[d, j]``."""
        z = torch.as_tensor(np.asarray(z, dtype=np.float32).reshape(-1))
        if z.shape[0] != self.net.z_dim:
            raise NJFError(f"the model expects a code of length {self.net.z_dim}, got {z.shape[0]}")
        with torch.no_grad():
            zb = (self._Wz @ z + self._b).to(self._dt)
            c = self._chunk
            for s in range(0, self._m_pad, c):
                self._out[s:s + c] = self._run(self._H0[s:s + c] + zb, self._weights, self._biases, self._norms,
                                               self.net.groups)
        return self._out[: self._m].numpy().reshape(self._m, 3, 3)

    def predict(self, z) -> np.ndarray:
        """Vertex positions ``(n, 3)`` for the code ``z`` ``(z_dim,)``; stage times in :attr:`timings`."""
        t0 = time.perf_counter()
        M = self.matrices(z)
        t1 = time.perf_counter()
        X = self.mesh.solver.solve_stacked(M.reshape(-1, 3), 3)
        t2 = time.perf_counter()
        self.timings = {"mlp": t1 - t0, "solve": t2 - t1, "total": t2 - t0}
        return X
