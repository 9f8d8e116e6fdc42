"""The live inference path: ``z -> MLP -> solve -> vertices`` with everything else precomputed.

What does not change per frame is done once in :class:`Predictor`'s constructor:

* the centroid-feature half of the first layer, ``C W_c^T`` (the paper's MLP
  sees ``[z, c_i]``; only ``W_z z + b`` depends on the frame);
* the identity of ``P_i = f + I``, folded into the last layer's bias, and the
  last layer's rows permuted so its output already is the right-hand side's
  ``(3m, 3)`` layout;
* the restriction ``P_i B_i`` is skipped: ``∇^T A`` only sees the in-plane
  action of ``P_i``, so the right-hand side is the same (checked in the tests);
* GroupNorm's mean subtraction is folded into the preceding layers' weights;
* rows are processed in fixed-size chunks that stay in cache, into
  preallocated buffers (the last chunk is padded so every call has one shape).

``dtype="bfloat16"`` runs the hidden layers on the CPU's bf16 units (AMX where
present) and ``compile=True`` fuses GroupNorm+ReLU with torch.compile; both
change predictions by a measured amount (see the tests and the benchmark).
"""
from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from .errors import NJFError, OptionsError
from .model import JacobianMLP
from .options import is_integer
from .runtime import native_bf16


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
        Most triangles per chunk (evened out over the chunks a mesh needs).
    background : bool
        With ``compile``: compile in a background thread and run eager until it is done, so
        that a viewer shows the mesh at once (compiling takes 3-12 s in a fresh process, most
        of it torch.compile's own start-up). :meth:`Predictor.wait_compiled` waits for it, and
        so does the interpreter at exit.
    """

    dtype: str = "float32"
    compile: bool = False
    chunk: int = 4096
    background: bool = False

    def __post_init__(self):
        if self.dtype not in ("float32", "bfloat16"):
            raise OptionsError(f"inference dtype must be float32 or bfloat16, got {self.dtype!r}")
        for name in ("compile", "background"):
            if not isinstance(getattr(self, name), bool):
                raise OptionsError(f"inference option {name!r} must be true or false, got {getattr(self, name)!r}")
        if not is_integer(self.chunk) or not 1 <= self.chunk <= MAX_CHUNK:
            raise OptionsError(f"inference chunk must be an integer from 1 to {MAX_CHUNK:,}, got {self.chunk!r}")


#: Most triangles per chunk: 2^24 rows of 128 float32 activations are 8 GB, a buffer per layer.
MAX_CHUNK = 1 << 24


# Output index 3*j + d of the permuted last layer holds P[d, j] (row-major index 3*d + j).
_TRANSPOSE9 = np.array([3 * d + j for j in range(3) for d in range(3)])


def group_centering(channels: int, groups: int) -> torch.Tensor:
    """The projector ``I - Ḡ`` ``(channels, channels)`` that subtracts each group's mean."""
    size = channels // groups
    return torch.eye(channels, dtype=torch.float64) - torch.block_diag(
        *[torch.full((size, size), 1.0 / size, dtype=torch.float64)] * groups)


class _ChunkNet(nn.Module):
    """Layers 2..5 of a :class:`JacobianMLP` for one chunk, rewritten for speed, same function.

    GroupNorm's mean subtraction is linear, so it is folded into the layer before
    it: ``W' = (I - Ḡ) W``, ``b' = (I - Ḡ) b`` (the caller centers the first
    layer's halves the same way). What is left of each norm is a scale by the
    group's RMS, computed in fp32, then the affine map and ReLU. Torch's CPU
    GroupNorm kernel is slow for this shape; this form is 1.9x faster compiled.
    The last layer is permuted to the right-hand side's layout with the identity
    in its bias.
    """

    def __init__(self, net: JacobianMLP, dtype: torch.dtype):
        super().__init__()
        C = group_centering(net.hidden, net.groups)
        self.groups, self.eps = net.groups, float(net.norms[0].eps)
        layers = [*net.hidden_layers, net.last]
        perm = torch.as_tensor(_TRANSPOSE9)
        self.linears = nn.ModuleList()
        for i, layer in enumerate(layers):
            W, b = layer.weight.detach().double(), layer.bias.detach().double()
            if i < len(layers) - 1:
                W, b = C @ W, C @ b
            else:
                W, b = W[perm], b[perm] + torch.eye(3, dtype=torch.float64).flatten()
            lin = nn.Linear(W.shape[1], W.shape[0])
            lin.weight.data, lin.bias.data = W.to(dtype), b.to(dtype)
            self.linears.append(lin)
        self.gammas = [n.weight.detach().to(dtype) for n in net.norms]
        self.betas = [n.bias.detach().to(dtype) for n in net.norms]
        self.requires_grad_(False)

    def forward(self, h0: torch.Tensor, zb: torch.Tensor) -> torch.Tensor:
        """Group-centered layer-1 halves ``(c, hidden)`` and ``(hidden,)`` -> ``(c, 9)``."""
        h = h0 + zb
        c, width = h.shape
        for gamma, beta, lin in zip(self.gammas, self.betas, self.linears):
            hf = h.float().view(c, self.groups, width // self.groups)
            hf = hf * torch.rsqrt((hf * hf).mean(-1, keepdim=True) + self.eps)
            # F.linear, not lin(...): the eager frames run beside a background compilation, and torch.fx's
            # tracer (Inductor uses it) patches nn.Module.__call__ process-wide while it traces.
            h = F.linear(torch.relu(hf.view(c, width).to(h.dtype) * gamma + beta), lin.weight, lin.bias)
        return h


def finite_prediction(X: np.ndarray) -> np.ndarray:
    """``X`` itself if every entry is finite, else a one-line :class:`NJFError` (a code so far outside the
    training range that the network overflowed). Two reductions, no temporary: NaN propagates through both."""
    if not (np.isfinite(X.max()) and np.isfinite(X.min())):
        raise NJFError("the prediction is not finite: the code is far outside what the model was trained on")
    return X


class _CompileGate:
    """Keeps module calls and torch.compile apart across threads.

    While torch.fx traces (Inductor does, inside every compilation), it patches
    ``nn.Module.__call__`` for the whole process and sets a process-wide flag that
    makes any compiled function refuse to run: a module or compiled call in another
    thread then fails ("module is not installed as a submodule"; seen in the viewer's
    test of a triangulation swap while the new live path compiled). So a compilation
    waits for the module calls in flight and holds the gate until it ends; meanwhile
    the live frames take their eager forward (no ``Module.__call__``), and other
    model calls (:func:`outside_compilation`) wait.
    """

    def __init__(self):
        self._cond = threading.Condition()
        self._compiling = 0
        self._calls = 0

    @contextlib.contextmanager
    def compiling(self):
        """Held around a compilation."""
        with self._cond:
            self._cond.wait_for(lambda: self._calls == 0)
            self._compiling += 1
        try:
            yield
        finally:
            with self._cond:
                self._compiling -= 1
                self._cond.notify_all()

    @contextlib.contextmanager
    def calls(self, wait: bool = True):
        """Held around module calls; yields ``False`` (and holds nothing) if a compilation runs and not ``wait``."""
        with self._cond:
            if wait:
                self._cond.wait_for(lambda: self._compiling == 0)
            free = self._compiling == 0
            self._calls += free
        try:
            yield free
        finally:
            if free:
                with self._cond:
                    self._calls -= 1
                    self._cond.notify_all()


_GATE = _CompileGate()


#: The name of a :class:`Predictor`'s background compilation thread.
COMPILE_THREAD = "njf-compile"


def compilations_running() -> int:
    """Background compilations still running in this process; the interpreter waits for them at exit
    (torch.compile cannot be stopped, and leaving one behind aborts the process)."""
    return sum(t.name == COMPILE_THREAD and t.is_alive() for t in threading.enumerate())


def outside_compilation():
    """Context manager for calls of torch modules from a thread beside the live path: waits while a
    :class:`Predictor` compiles (see :class:`_CompileGate`), and keeps a compilation from starting meanwhile."""
    return _GATE.calls()


def _freezing(dtype: torch.dtype):
    """Inductor's weight freezing for the compilation that the first call triggers, in bf16 (oneDNN prepacks the
    frozen weights); nothing in float32.

    In float32 freezing made each weight MKL's packed linear: for the 128 -> 9 last layer 0.63 ms a 4,032-row chunk
    on 2 threads (1.15 ms on one) against 0.24 (0.43) for the plain product of an unfrozen weight, the 128 x 128
    ones about 3% slower. Whole frames were 13-17% longer at 20K and 100K triangles (AVX2 EPYC, predictors on one
    mesh, medians of 20 interleaved rounds), and freezing kept Inductor from its on-disk graph cache
    (``fxgraph_cache_bypass``): a fresh process compiled for 5.7-6.3 s against 4.7-5.0 s without. bf16 is not
    measured here (no CPU with native bf16).

    Only the compiling call needs it: the frozen graph is kept, and later calls do not
    recompile without it (checked in the tests). Entering the patch on every frame
    leaked a few hundred bytes per frame (torch's config patches keep per-call state).
    """
    if dtype == torch.float32:
        return contextlib.nullcontext()
    try:
        import torch._inductor.config as inductor_config
    except ImportError:  # pragma: no cover - torch without Inductor
        return contextlib.nullcontext()
    return inductor_config.patch(freezing=True)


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
        if mesh.features.shape[1] != net.feature_dim:  # (the products would fail with "mat1 and mat2 shapes")
            raise NJFError(f"the model expects {net.feature_dim} features per triangle, the mesh was prepared with "
                           f"{mesh.features.shape[1]}")
        self.options, self.mesh, self.net = opts, mesh, net
        dt = getattr(torch, opts.dtype)
        m = mesh.ops.n_faces
        # As many chunks as `opts.chunk` asks for, evened out (to a multiple of 64 rows) so that
        # padding the last one wastes little: 100,152 triangles pad to 100,800, not 102,400.
        n_chunks = -(-m // opts.chunk)
        per_chunk = -(-m // n_chunks)
        chunk = min(-(-per_chunk // 64) * 64, m)
        self._m, self._chunk = m, chunk
        self._m_pad = -(-m // chunk) * chunk
        with torch.no_grad():
            Wz, Wc, b = (t.detach().float() for t in net.split_first())
            feats = torch.as_tensor(mesh.features, dtype=torch.float32)
            H0 = torch.zeros(self._m_pad, net.hidden, dtype=dt)
            self._center = group_centering(net.hidden, net.groups).float()
            H0[:m] = (feats @ Wc.T @ self._center).to(dt)  # the centering projector is symmetric
            self._H0, self._Wz, self._b = H0, Wz, b
        chunk_net = _ChunkNet(net, dt)
        # The frames call forward itself, not the module: a call through nn.Module.__call__ fails with
        # "module is not installed as a submodule" while torch.fx traces in another thread (tested).
        self._eager = chunk_net.forward
        if opts.compile:
            # Dynamo guards on the module instance: every Predictor (a new mesh, a new model) is a new
            # graph, and past the default limit of 8 it would silently fall back to eager.
            import torch._dynamo as dynamo

            dynamo.config.recompile_limit = max(dynamo.config.recompile_limit, 256)
        self._run = self._eager  # what the frames call: the eager forward until a compiled one replaces it
        self._out = torch.empty(self._m_pad, 9, dtype=torch.float64)  # what the sparse right-hand side product takes
        self._dt = dt
        self.timings: dict[str, float] = {}
        self.compile_error: str | None = None
        self._compiler: threading.Thread | None = None
        if opts.compile:
            # In bf16, freezing lets Inductor constant-fold and prepack the weights (oneDNN) for this one shape.
            compiled = torch.compile(chunk_net, dynamic=False)
            if opts.background:
                # Not a daemon: a daemon thread still compiling when the interpreter exits runs on while torch's
                # operators are torn down, and the process aborts ("terminate called without an active
                # exception", exit status 134: 1 of 4 runs of a script that returned right after creating a
                # predictor, 5 of 6 of one that swapped the viewer's triangulation). The interpreter waits for
                # it instead, at most the compilation's 10 s or so (see :func:`compilations_running`).
                self._compiler = threading.Thread(target=self._warm_up, args=(compiled,), name=COMPILE_THREAD)
                self._compiler.start()
            else:
                self._warm_up(compiled)

    def _warm_up(self, compiled) -> None:
        """Compile now (not on the first live frame), then let the frames use it; stay eager if compilation fails.

        torch.compile needs a working C++ compiler at run time; without one the
        predictor still works, at eager speed, and says why in ``compile_error``.
        Run in a background thread, this compiles a module the frames do not call
        (Dynamo's frame hook is per thread) and swaps it in with one assignment.
        """
        try:
            with _GATE.compiling(), torch.no_grad(), _freezing(self._dt):
                compiled(self._H0[: self._chunk], self._b.to(self._dt))
        except Exception as e:  # noqa: BLE001 - any backend failure means "no compilation"
            self.compile_error = " ".join(str(e).split())[:300] or type(e).__name__
            return
        self._run = compiled

    @property
    def compiled(self) -> bool:
        """Whether the frames run the compiled module (False while compiling, without ``compile``, or after a failure)."""
        return self._run is not self._eager

    @property
    def compiling(self) -> bool:
        """Whether a background compilation is still running."""
        return self._compiler is not None and self._compiler.is_alive()

    def wait_compiled(self, timeout: float | None = None) -> bool:
        """Wait for a background compilation (at most ``timeout`` seconds); returns :attr:`compiled`."""
        if self._compiler is not None:
            self._compiler.join(timeout)
        return self.compiled

    @classmethod
    def fastest_options(cls) -> InferenceOptions:
        """bf16 + compilation where this CPU has native bf16 (AVX512-BF16/AMX), else fp32 + compilation."""
        return InferenceOptions(dtype="bfloat16" if native_bf16("cpu") else "float32", compile=True)

    @property
    def z_dim(self) -> int:
        return self.net.z_dim

    def matrices(self, z) -> np.ndarray:
        """The predicted ``P_i`` as the right-hand side's layout ``(m, 3, 3)`` with ``[i, j, d] = P_i[d, j]``."""
        with np.errstate(over="ignore"):  # an overflowing code is refused just below
            z = np.asarray(z, dtype=np.float32).reshape(-1)
        if z.shape[0] != self.net.z_dim:
            raise NJFError(f"the model expects a code of length {self.net.z_dim}, got {z.shape[0]}")
        if not np.isfinite(z).all():  # in numpy: 4 us on 18 numbers, torch's reduction 24 us
            raise NJFError("the code is not finite in float32 (NaN, infinite, or beyond +-3.4e38)")
        z = torch.from_numpy(z)
        with torch.no_grad(), _GATE.calls(wait=False) as free:
            zb = (self._center @ (self._Wz @ z + self._b)).to(self._dt)
            # One function for the whole frame, even if a compilation lands now; eager while any compiles.
            c, run = self._chunk, self._run if free else self._eager
            for s in range(0, self._m_pad, c):
                self._out[s:s + c] = run(self._H0[s:s + c], zb)
        return self.last_matrices

    @property
    def last_matrices(self) -> np.ndarray:
        """The ``P_i`` of the last :meth:`predict` or :meth:`matrices` call (layout of :meth:`matrices`);
        a view, overwritten by the next call."""
        return self._out[: self._m].numpy().reshape(self._m, 3, 3)

    def predict(self, z) -> np.ndarray:
        """Vertex positions ``(n, 3)`` for the code ``z`` ``(z_dim,)``; stage times in :attr:`timings`.

        Raises
        ------
        NJFError
            A code of the wrong length or not finite in float32, or a prediction that is not finite
            (a code so far outside the training range that the network overflows).
        """
        t0 = time.perf_counter()
        self.matrices(z)
        t1 = time.perf_counter()
        X = finite_prediction(self.mesh.solver.solve_stacked(self._out[: self._m].view(-1, 3), 3))
        t2 = time.perf_counter()
        self.timings = {"mlp": t1 - t0, "solve": t2 - t1, "total": t2 - t0}
        return X
