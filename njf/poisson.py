"""The cached, differentiable Poisson solve of eq. (4): jacobians -> vertex positions.

``PoissonSolver`` factorizes the mesh's own cotangent Laplacian once and then
turns any number of jacobian fields into maps. It generalizes the paper's
single pinned vertex (``Φ_0 = 0``) to one pinned vertex per connected
component, so meshes with several components solve correctly (the official
code pins only vertex 0 and fails there). Deliberate deviation: the returned
map is *centered* per component (lumped-mass-weighted mean zero), so the result
does not depend on which vertex was pinned; the paper's losses center anyway.
"""
from __future__ import annotations

import functools

import numpy as np
import scipy.sparse as sp

from .errors import NJFError
from .factorization import factorize
from .operators import MeshOperators, jacobians


class PoissonSolver:
    """Factorize once, solve many times (like potpourri3d's solvers).

    Parameters
    ----------
    V : (n, 3) float array
    F : (m, 3) int array
        A validated mesh (no zero-area faces, no unreferenced vertices).
    backend : {"auto", "superlu", "cholespy", "cholmod"}
        Factorization backend; ``"auto"`` prefers cholespy.
    operators : MeshOperators, optional
        Precomputed (e.g. cached) operators of ``(V, F)``.

    Examples
    --------
    >>> solver = PoissonSolver(V, F)
    >>> J = solver.jacobians(X)          # (m, 3, 2), in the triangle frames
    >>> X2 = solver.solve(J)             # == X up to a translation per component
    """

    def __init__(self, V: np.ndarray, F: np.ndarray, backend: str = "auto",
                 operators: MeshOperators | None = None):
        ops = operators if operators is not None else MeshOperators.build(V, F)
        self.ops = ops
        n, m = ops.n_vertices, ops.n_faces
        keep = np.ones(n, dtype=bool)
        keep[ops.pinned] = False
        # One component pinned at its last vertex: the free vertices are a prefix (a view, no gather).
        self._free = slice(0, n - 1) if ops.n_components == 1 else np.flatnonzero(keep)
        self._n_free = n - ops.n_components
        L = ops.laplacian
        Lff = L[self._free][:, self._free]
        self._factor = factorize(Lff, backend)
        self.backend = self._factor.name
        # Right-hand-side operators ∇^T A for frame (k=2) and extrinsic (k=3) input.
        self._rhs = {k: (g.T @ sp.diags(np.repeat(ops.areas, k))).tocsr() for k, g in ((2, ops.grad2), (3, ops.grad3))}
        self._rhs_t = {k: K.T.tocsr() for k, K in self._rhs.items()}
        self._torch_rhs_cache: dict = {}
        self._devices: dict = {}  # torch device -> DeviceSolve, or the line that says why it cannot run there
        # Per-component centering: means = W @ X, X -= means[labels].
        comp_mass = np.bincount(ops.components, weights=ops.masses, minlength=ops.n_components)
        self._W = sp.csr_matrix((ops.masses / comp_mass[ops.components], (ops.components, np.arange(n))),
                                shape=(ops.n_components, n))
        self._weights = ops.masses / ops.masses.sum()
        self._S = sp.csr_matrix((np.ones(n), (ops.components, np.arange(n))), shape=(ops.n_components, n))
        self.n_vertices, self.n_faces = n, m

    # ------------------------------------------------------------------ numpy core
    def _solve_rhs(self, b: np.ndarray) -> np.ndarray:
        """Solve ``L x = b`` with one pinned vertex per component, then center. ``b``: (n, r)."""
        x = np.zeros_like(b)
        x[self._free] = self._factor.solve(b[self._free]).reshape(self._n_free, -1)
        if self.ops.n_components == 1:
            # One component: a dense mass-weighted mean. The live path's 3 columns are subtracted one by
            # one: numpy's broadcast over rows of 3 takes 0.27 ms at 50K vertices, 3 strided columns 0.08;
            # for a training batch's 48 columns the broadcast is the faster (0.04 against 0.09 ms at 1.5K).
            mean = self._weights @ x
            if x.shape[1] > 4:
                x -= mean
            else:
                for j, value in enumerate(mean):
                    x[:, j] -= value
            return x
        return x - (self._W @ x)[self.ops.components]

    def _forward(self, J: np.ndarray) -> np.ndarray:
        """(B, m, d, k) jacobians -> (B, n, d) centered positions."""
        B, m, d, k = J.shape
        M = np.ascontiguousarray(J.transpose(1, 3, 0, 2)).reshape(m * k, B * d)
        X = self._solve_rhs(self._rhs[k] @ M)
        return X.reshape(self.n_vertices, B, d).transpose(1, 0, 2)

    def _adjoint(self, g: np.ndarray, k: int) -> np.ndarray:
        """Transpose of :meth:`_forward`: (B, n, d) -> (B, m, d, k)."""
        B, n, d = g.shape
        G = np.ascontiguousarray(g.transpose(1, 0, 2)).reshape(n, B * d)
        # Centering is C = I - S^T W (each vertex minus its component's mean); C^T = I - W^T S.
        G = G - self._W.T @ (self._S @ G)
        Y = np.zeros_like(G)
        Y[self._free] = self._factor.solve(G[self._free]).reshape(self._n_free, -1)
        M = self._rhs_t[k] @ Y  # (m*k, B*d)
        return M.reshape(self.n_faces, k, B, d).transpose(2, 0, 3, 1)

    # ------------------------------------------------------------------ public API
    def solve(self, J):
        """Vertex positions whose jacobians best match ``J`` (eq. 3-4).

        Parameters
        ----------
        J : array or torch.Tensor, shape (m, d, k) or (B, m, d, k)
            ``k = 2``: matrices in the triangle frames (the paper's ``R_i``);
            ``k = 3``: extrinsic ``d x 3`` matrices (restricted implicitly, since
            ``∇^T A`` only sees their action on the tangent plane).

        Returns
        -------
        X : same type, shape (n, d) or (B, n, d)
            Centered per component. A torch input is differentiable: the
            backward pass reuses the factorization (``L`` is symmetric).
        """
        tensor = _is_torch(J)
        J = J if tensor else np.asarray(J)
        batched = J.ndim == 4
        if J.ndim not in (3, 4) or J.shape[-1] not in (2, 3) or J.shape[-3] != self.n_faces:
            raise NJFError(f"solve: jacobians must have shape (m, d, 2|3) or (B, m, d, 2|3) with m={self.n_faces}, "
                           f"got {tuple(J.shape)}")
        if J.is_complex() if tensor else np.iscomplexobj(J):  # numpy would drop the imaginary part
            raise NJFError(f"solve: jacobians must be real numbers, got {str(J.dtype).removeprefix('torch.')}")
        if tensor and J.device.type == "meta":  # torch's own "Cannot copy out of meta tensor" otherwise
            raise NJFError("solve: a tensor on the meta device holds no values to solve")
        J = J if batched else J[None]
        if tensor:
            out = _poisson_function().apply(J, self._on(J.device))
        else:
            out = self._forward(np.asarray(J, dtype=np.float64))
        return out if batched else out[0]

    def solve_stacked(self, M: np.ndarray, k: int) -> np.ndarray:
        """Solve from jacobians already stacked as the right-hand side wants them.

        Parameters
        ----------
        M : (m*k, d) float array or CPU tensor
            Row ``i*k + j`` is column ``j`` of ``J_i`` (``k = 3``: extrinsic, ``k = 2``: in the frame), computed in
            float64 (float64 input, as the live predictor's, is not copied). The live predictor produces this
            layout directly, without copies. For a tensor the
            right-hand side product runs in torch's (multithreaded) sparse kernel: 1.1 ms instead of
            scipy's 2.6 ms at 100K triangles.
        k : {2, 3}

        Returns
        -------
        X : (n, d) float64, centered per component
        """
        b = (self._torch_rhs(k) @ M.double()).numpy() if _is_torch(M) else self._rhs[k] @ M
        return self._solve_rhs(b)

    def _torch_rhs(self, k: int):
        """``∇^T A`` for ``k`` as a torch CSR tensor (built on first use, kept on the solver)."""
        if k not in self._torch_rhs_cache:
            self._torch_rhs_cache[k] = _csr_tensor(self._rhs[k], "cpu")
        return self._torch_rhs_cache[k]

    def _on(self, device):
        """What solves tensors on ``device``: the numpy path on the CPU; elsewhere the device-resident solve,
        or, where cholespy cannot run there, the numpy path with copies (see :attr:`device_errors`)."""
        if device.type == "cpu":
            return self
        try:
            return self.device_solve(device)
        except NJFError:
            return self

    @property
    def device_errors(self) -> dict:
        """``device -> line`` for the devices where :meth:`device_solve` failed (solves there go through the CPU)."""
        return {d: v for d, v in self._devices.items() if isinstance(v, str)}

    def device_solve(self, device) -> "DeviceSolve":
        """The solve resident on a torch ``device`` (built on first use and kept).

        Raises
        ------
        NJFError
            cholespy cannot factorize on that device (e.g. a CUDA build without a driver).
        """
        import torch

        device = torch.device(device)
        if device not in self._devices:
            try:
                if device.type not in ("cpu", "cuda"):
                    raise ValueError(f"cholespy factorizes on the CPU and on CUDA devices only, not on {device.type}")
                if device.type == "cuda" and not torch.cuda.is_available():  # torch asserts on a CPU-only build
                    raise RuntimeError("this torch sees no CUDA device (torch.cuda.is_available() is false)")
                self._devices[device] = DeviceSolve(self, device)
            except (RuntimeError, ValueError, ImportError) as e:
                self._devices[device] = f"no Poisson solve on {device}: {(str(e).splitlines() or [type(e).__name__])[0]}"
        found = self._devices[device]
        if isinstance(found, str):
            raise NJFError(found)
        return found

    def jacobians(self, X, frame: bool = True):
        """Per-triangle jacobians of a map ``X``.

        Parameters
        ----------
        X : (n, d) or (B, n, d) array, d = 3 (deformation) or 2 (UV map)
        frame : bool
            ``True``: in the triangle frames, ``(m, d, 2)``; ``False``: extrinsic ``(m, d, 3)``.

        Returns
        -------
        J : (m, d, 2|3) or (B, m, d, 2|3) float64 array
        """
        if np.ndim(X) not in (2, 3) or np.shape(X)[-2] != self.n_vertices:
            raise NJFError(f"jacobians: the map must have shape (n, d) or (B, n, d) with n={self.n_vertices}, "
                           f"got {tuple(np.shape(X))}")
        return jacobians(self.ops.grad2 if frame else self.ops.grad3, X, 2 if frame else 3)


def _is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")


class DeviceSolve:
    """:class:`PoissonSolver`'s solve with every step on one torch device (the GPU path).

    The right-hand side product ``∇^T A J`` is a torch sparse CSR product, the
    factorization is cholespy's on that device (CUDA tensors give a GPU
    factorization and triangular solves), and centering is a scatter over
    components; nothing leaves the device. Built by
    :meth:`PoissonSolver.device_solve`; :meth:`PoissonSolver.solve` uses it for
    tensors on any device but the CPU (where the numpy path is faster). On the CPU it
    computes the same as the numpy path (tested), which is how it is tested without a GPU.

    Parameters
    ----------
    solver : PoissonSolver
    device : torch.device
    """

    def __init__(self, solver: PoissonSolver, device):
        import torch

        from .factorization import CholespyFactor

        self.device, self.n_faces, self.n_vertices = device, solver.n_faces, solver.n_vertices
        f64 = dict(dtype=torch.float64, device=device)
        L = solver.ops.laplacian
        self._chol = CholespyFactor(L[solver._free][:, solver._free], device)
        self._rhs = {k: _csr_tensor(K, device) for k, K in solver._rhs.items()}
        self._rhs_t = {k: _csr_tensor(K, device) for k, K in solver._rhs_t.items()}
        ops = solver.ops
        self._free = torch.as_tensor(np.arange(ops.n_vertices)[solver._free], device=device)
        self._components = torch.as_tensor(ops.components, device=device)
        self._n_components = ops.n_components
        comp_mass = np.bincount(ops.components, weights=ops.masses, minlength=ops.n_components)
        self._w = torch.as_tensor(ops.masses / comp_mass[ops.components], **f64)[:, None]  # rows of W, per vertex

    def _sums(self, x):
        """Per-component sums ``(C, r)`` of the rows of ``x (n, r)``."""
        import torch

        return torch.zeros(self._n_components, x.shape[1], dtype=x.dtype, device=x.device).index_add_(
            0, self._components, x)

    def _solve_free(self, b):
        """``x (n, r)`` with ``L_ff x_f = b_f`` and the pinned vertices at 0."""
        import torch

        x = torch.zeros_like(b)
        x[self._free] = self._chol.solve_tensor(b[self._free].contiguous())
        return x

    def forward(self, J):
        """``(B, m, d, k)`` float64 jacobians on the device -> ``(B, n, d)`` centered positions."""
        B, m, d, k = J.shape
        M = J.permute(1, 3, 0, 2).reshape(m * k, B * d)
        x = self._solve_free(self._rhs[k] @ M)
        x = x - self._sums(self._w * x)[self._components]
        return x.reshape(self.n_vertices, B, d).permute(1, 0, 2)

    def adjoint(self, g, k: int):
        """Transpose of :meth:`forward`: ``(B, n, d) -> (B, m, d, k)``."""
        B, n, d = g.shape
        G = g.permute(1, 0, 2).reshape(n, B * d)
        G = G - self._w * self._sums(G)[self._components]  # C^T = I - W^T S
        M = self._rhs_t[k] @ self._solve_free(G)
        return M.reshape(self.n_faces, k, B, d).permute(2, 0, 3, 1)

    def solve(self, J):
        """Differentiable :meth:`PoissonSolver.solve` of ``(B, m, d, k)`` or ``(m, d, k)`` jacobians on this
        device (any dtype; computed in float64)."""
        batched = J.ndim == 4
        out = _poisson_function().apply(J if batched else J[None], self)
        return out if batched else out[0]


def _csr_tensor(K: sp.csr_matrix, device):
    """A scipy CSR matrix as a float64 torch sparse CSR tensor on ``device``."""
    import warnings

    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
        return torch.sparse_csr_tensor(torch.as_tensor(K.indptr.astype(np.int64), device=device),
                                       torch.as_tensor(K.indices.astype(np.int64), device=device),
                                       torch.as_tensor(K.data, dtype=torch.float64, device=device),
                                       size=K.shape)


def _real_dtype(x):
    """The dtype a solve returns for a tensor ``x``: its own if floating, else float64 (as numpy input gets)."""
    import torch

    return x.dtype if x.is_floating_point() else torch.float64


@functools.cache
def _poisson_function():
    """The torch autograd function, built on first use so that importing njf stays light.

    The solve ``S`` is linear and does not depend on its input, so its backward is ``S^T`` and the backward of
    ``S^T`` is ``S`` again: two functions, each the other's derivative, which makes every order of derivative
    exact (a Hessian-vector product through a solve, ``torch.autograd.gradgradcheck``).
    """
    import torch

    def run(solver, step: str, x, dtype, *args):
        """``solver``'s ``step`` ("forward" or "adjoint") of the tensor ``x``, computed in float64 (on the device
        of a :class:`DeviceSolve`, else in numpy) and returned as ``dtype`` where ``x`` lies."""
        if isinstance(solver, DeviceSolve):
            return getattr(solver, step)(x.detach().to(torch.float64), *args).to(dtype)
        out = getattr(solver, f"_{step}")(x.detach().to("cpu", torch.float64).numpy(), *args)
        return torch.from_numpy(np.ascontiguousarray(out)).to(device=x.device, dtype=dtype)

    class PoissonFunction(torch.autograd.Function):
        """Differentiable ``J (B, m, d, k) -> X (B, n, d)``; backward = one more solve.

        ``solver`` is a :class:`DeviceSolve` (everything on its device) or a :class:`PoissonSolver`
        (numpy on the CPU; tensors elsewhere are copied there and back).
        """

        @staticmethod
        def forward(ctx, J, solver):
            ctx.solver, ctx.k = solver, J.shape[-1]
            return run(solver, "forward", J, _real_dtype(J))

        @staticmethod
        def backward(ctx, g):
            return AdjointFunction.apply(g, ctx.solver, ctx.k), None

    class AdjointFunction(torch.autograd.Function):
        """``S^T``: ``g (B, n, d) -> (B, m, d, k)``, whose backward is :class:`PoissonFunction`."""

        @staticmethod
        def forward(ctx, g, solver, k):
            ctx.solver = solver
            return run(solver, "adjoint", g, g.dtype, k)

        @staticmethod
        def backward(ctx, gg):
            return PoissonFunction.apply(gg, ctx.solver), None, None

    return PoissonFunction
