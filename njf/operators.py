"""Differential operators of a triangle mesh (the paper's Algorithm 2).

Conventions
-----------
* ``V`` is ``(n, 3)`` float64, ``F`` is ``(m, 3)`` int64; a map ``X`` is ``(n, d)``.
* A jacobian in the triangle frames is ``(m, d, 2)``: ``J[i] = X^T ∇_i^T``
  (eq. 2 of the paper), where ``∇_i`` is the ``2 x n`` intrinsic gradient of
  triangle ``i`` expressed in its frame ``B_i`` (``(3, 2)``, orthonormal
  columns, ``B_i[:, 0] x B_i[:, 1]`` is the outward face normal).
* Stacked operators interleave the rows of a triangle: row ``i*k + j`` of the
  ``(m*k, n)`` gradient is component ``j`` of triangle ``i`` (``k = 2`` in the
  frame, ``k = 3`` extrinsic), so ``(G @ X).reshape(m, k, d)`` is per-triangle.
* ``L = ∇^T A ∇`` is the *positive semi-definite* cotangent Laplacian, i.e.
  ``-igl.cotmatrix(V, F)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .mesh import check_solvable


def face_frames(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Oriented orthonormal tangent frames of the triangles.

    Parameters
    ----------
    V : (n, 3) float array
    F : (m, 3) int array

    Returns
    -------
    B : (m, 3, 2) float64
        ``B[i, :, 0]`` is the unit edge ``v1 - v0``; ``B[i, :, 1] = n_i x B[i, :, 0]``,
        so the pair is right-handed around the face normal ``n_i``.
    """
    v0, v1, v2 = (V[F[:, j]] for j in range(3))
    e1 = v1 - v0
    n = np.cross(e1, v2 - v0)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    e2 = np.cross(n, e1)
    return np.stack([e1, e2], axis=2)


def bbox_diagonal(V: np.ndarray) -> float:
    """Length of the bounding-box diagonal of points ``(n, 3)``."""
    return float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))


def scaled_face_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Face normals ``(m, 3)`` of length twice the area (right-hand rule on ``F``'s vertex order; zero for a
    collapsed triangle)."""
    return np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])


def face_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Unit face normals ``(m, 3)`` (right-hand rule on ``F``'s vertex order)."""
    n = scaled_face_normals(V, F)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def face_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Triangle areas ``(m,)`` (``igl.doublearea / 2``)."""
    return 0.5 * igl.doublearea(V, F)


def vertex_masses(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Lumped (barycentric) vertex masses ``(n,)``: a third of the incident area."""
    M = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_BARYCENTRIC)
    return np.asarray(M.diagonal()).copy()


def extrinsic_gradient(V: np.ndarray, F: np.ndarray) -> sp.csr_matrix:
    """libigl's per-face gradient ``igl.grad`` with rows interleaved per triangle.

    Returns
    -------
    G3 : (3m, n) sparse CSR
        Row ``3*i + c`` is coordinate ``c`` of the (in-plane) gradient on face ``i``.
    """
    m = F.shape[0]
    G = igl.grad(V, F).tocsr()  # rows blocked as [x of all faces; y ...; z ...]
    order = (np.arange(3)[None, :] * m + np.arange(m)[:, None]).ravel()
    return G[order]


def intrinsic_gradient(G3: sp.csr_matrix, B: np.ndarray) -> sp.csr_matrix:
    """Express an interleaved extrinsic gradient in the triangle frames.

    Parameters
    ----------
    G3 : (3m, n) sparse
        Output of :func:`extrinsic_gradient`.
    B : (m, 3, 2) float
        Triangle frames.

    Returns
    -------
    G2 : (2m, n) sparse CSR
        ``∇_i = B_i^T ∇^{ext}_i``, rows interleaved as ``2*i + j``.
    """
    return (_block_diag_t(B) @ G3).tocsr()


def _block_diag_t(B: np.ndarray) -> sp.csr_matrix:
    """Sparse ``(2m, 3m)`` block diagonal of the ``B_i^T`` blocks, built vectorized."""
    m = B.shape[0]
    rows = np.repeat(np.arange(2 * m), 3)
    cols = (3 * np.arange(m)[:, None, None] + np.arange(3)[None, None, :]).repeat(2, axis=1).ravel()
    vals = np.transpose(B, (0, 2, 1)).ravel()
    return sp.csr_matrix((vals, (rows, cols)), shape=(2 * m, 3 * m))


def vertex_components(F: np.ndarray, n: int) -> tuple[int, np.ndarray]:
    """Connected components of the vertex graph.

    Returns
    -------
    count : int
    labels : (n,) int64
        Component of each vertex, numbered by first appearance (vertex 0 is in 0).
    """
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    count, labels = connected_components(A, directed=False)
    # Renumber so that labels follow the first vertex of each component.
    _, first = np.unique(labels, return_index=True)
    rank = np.empty(count, dtype=np.int64)
    rank[np.argsort(first)] = np.arange(count)
    return count, rank[labels]


@dataclass(frozen=True)
class MeshOperators:
    """Everything Algorithm 2 precomputes about a mesh, except features.

    Attributes
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    frames : (m, 3, 2) float64
        Triangle frames ``B_i``.
    normals : (m, 3) float64
    areas : (m,) float64
        Triangle areas ``|t_i|``.
    masses : (n,) float64
        Lumped vertex masses ``|V_j|``.
    grad2 : (2m, n) sparse CSR
        Intrinsic gradient ``∇`` in the frames.
    grad3 : (3m, n) sparse CSR
        Extrinsic gradient (libigl's ``grad``), interleaved per triangle.
    laplacian : (n, n) sparse CSR
        ``L = ∇^T A ∇`` (positive semi-definite cotangent Laplacian).
    n_components : int
    components : (n,) int64
        Component label of each vertex.
    pinned : (n_components,) int64
        The vertex pinned in each component (its highest index, so that on a
        one-component mesh the free vertices are a prefix and need no gather).
    """

    V: np.ndarray
    F: np.ndarray
    frames: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    masses: np.ndarray
    grad2: sp.csr_matrix
    grad3: sp.csr_matrix
    laplacian: sp.csr_matrix
    n_components: int
    components: np.ndarray
    pinned: np.ndarray

    @classmethod
    def build(cls, V: np.ndarray, F: np.ndarray) -> "MeshOperators":
        """Compute the operators of a validated mesh.

        Parameters
        ----------
        V : (n, 3) float array
        F : (m, 3) int array
            Must be free of zero-area and duplicate faces and unreferenced
            vertices (see :func:`njf.mesh.load_checked`); checked here
            (:func:`njf.mesh.check_solvable`), raising :class:`njf.MeshError`.
        """
        check_solvable(V, F)
        V = np.ascontiguousarray(V, dtype=np.float64)
        F = np.ascontiguousarray(F, dtype=np.int64)
        frames = face_frames(V, F)
        areas = face_areas(V, F)
        grad3 = extrinsic_gradient(V, F)
        grad2 = intrinsic_gradient(grad3, frames)
        A2 = sp.diags(np.repeat(areas, 2))
        L = (grad2.T @ A2 @ grad2).tocsr()
        L = 0.5 * (L + L.T)  # exact symmetry for the Cholesky backends
        count, labels = vertex_components(F, V.shape[0])
        pinned = np.full(count, -1, dtype=np.int64)
        np.maximum.at(pinned, labels, np.arange(V.shape[0]))
        return cls(V=V, F=F, frames=frames, normals=frames_normal(frames), areas=areas,
                   masses=vertex_masses(V, F), grad2=grad2, grad3=grad3, laplacian=L.tocsr(),
                   n_components=count, components=labels, pinned=pinned)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Flat named arrays for :mod:`njf.cache` (``V`` and ``F`` are the cache key, not stored)."""
        from .cache import pack_sparse

        out = {name: getattr(self, name) for name in ("frames", "normals", "areas", "masses", "components", "pinned")}
        for name in ("grad2", "grad3", "laplacian"):
            out.update(pack_sparse(name, getattr(self, name)))
        return out

    @classmethod
    def from_arrays(cls, V: np.ndarray, F: np.ndarray, arrays: dict[str, np.ndarray]) -> "MeshOperators":
        """Inverse of :meth:`to_arrays`."""
        from .cache import unpack_sparse

        return cls(V=np.ascontiguousarray(V, dtype=np.float64), F=np.ascontiguousarray(F, dtype=np.int64),
                   frames=arrays["frames"], normals=arrays["normals"], areas=arrays["areas"],
                   masses=arrays["masses"], grad2=unpack_sparse("grad2", arrays), grad3=unpack_sparse("grad3", arrays),
                   laplacian=unpack_sparse("laplacian", arrays), n_components=int(len(arrays["pinned"])),
                   components=arrays["components"], pinned=arrays["pinned"])

    @property
    def n_vertices(self) -> int:
        return self.V.shape[0]

    @property
    def n_faces(self) -> int:
        return self.F.shape[0]


def frames_normal(B: np.ndarray) -> np.ndarray:
    """Normals ``B_i[:, 0] x B_i[:, 1]`` of frames ``(m, 3, 2)`` -> ``(m, 3)``."""
    return np.cross(B[:, :, 0], B[:, :, 1])


def jacobians(grad: sp.csr_matrix, X: np.ndarray, k: int) -> np.ndarray:
    """Per-triangle jacobians of a map.

    Parameters
    ----------
    grad : (k*m, n) sparse
        ``grad2`` (``k = 2``, frame coordinates) or ``grad3`` (``k = 3``, extrinsic).
    X : (n, d) or (B, n, d) array
    k : int

    Returns
    -------
    J : (m, d, k) or (B, m, d, k)
    """
    X = np.asarray(X, dtype=np.float64)
    if X.ndim == 3:
        return np.stack([jacobians(grad, x, k) for x in X])
    GX = grad @ X  # (k*m, d)
    return GX.reshape(-1, k, X.shape[1]).transpose(0, 2, 1)
