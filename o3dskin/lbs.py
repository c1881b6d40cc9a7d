"""Linear blend skinning: posing and un-posing points with sparse weights.

``v' = sum_q w_q A_q [v; 1]`` with ``A`` the (B, 3, 4) skinning transforms of
:func:`o3dskin.skeleton.forward_kinematics`.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .skeleton import Skeleton, forward_kinematics


def as_weights(weights, n_points: int | None = None, n_bones: int | None = None, name: str = "weights") -> sp.csr_matrix:
    """Validate skinning weights and return them as CSR float64 (n, B)."""
    if sp.issparse(weights):
        W = sp.csr_matrix(weights, dtype=np.float64)
        data = W.data
    else:
        a = np.asarray(weights, dtype=np.float64)
        if a.ndim != 2:
            raise ValueError(f"{name}: expected an (n, B) array, got shape {a.shape}")
        W = sp.csr_matrix(a)
        data = a
    if not np.all(np.isfinite(data)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    if n_points is not None and W.shape[0] != n_points:
        raise ValueError(f"{name}: has {W.shape[0]} rows but there are {n_points} points")
    if n_bones is not None and W.shape[1] != n_bones:
        raise ValueError(f"{name}: has {W.shape[1]} columns but the skeleton has {n_bones} bones")
    if W.nnz and W.data.min() < -1e-9:
        raise ValueError(f"{name}: has negative entries (min {W.data.min():.3g})")
    W.eliminate_zeros()
    return W


def normalize_weights(W: sp.csr_matrix) -> sp.csr_matrix:
    """Clip negatives and make rows sum to 1 (empty rows raise)."""
    W = sp.csr_matrix(W, dtype=np.float64, copy=True)
    W.data = np.maximum(W.data, 0.0)
    W.eliminate_zeros()
    s = np.asarray(W.sum(axis=1)).ravel()
    if np.any(s <= 0):
        raise ValueError(f"weights: {int(np.sum(s <= 0))} points have no weight at all")
    return sp.csr_matrix(sp.diags(1.0 / s) @ W)


def prune_weights(W, k: int = 4) -> sp.csr_matrix:
    """Keep the k largest influences per point and renormalise (k=4 for glTF)."""
    W = sp.csr_matrix(W)
    n, B = W.shape
    if k >= B:
        return normalize_weights(W)
    dense = W.toarray()
    idx = np.argpartition(-dense, k - 1, axis=1)[:, :k]
    vals = np.take_along_axis(dense, idx, axis=1)
    out = sp.csr_matrix((vals.ravel(), (np.repeat(np.arange(n), k), idx.ravel())), shape=(n, B))
    return normalize_weights(out)


def dominant_bones(W) -> np.ndarray:
    """(n,) the bone weighing most on each point (the lowest bone index among equal largest weights; 0 for a point
    without weights): ``W.argmax(axis=1)`` of a sparse matrix, vectorised (SciPy's takes ~0.15 s for 13k
    points)."""
    W = sp.csr_matrix(W)
    if not W.has_canonical_format:  # (a copy: sorting in place would reorder the caller's arrays)
        W = W.copy()
        W.sum_duplicates()  # (also sorts the indices)
    n = W.shape[0]
    counts = np.diff(W.indptr)
    rows = np.repeat(np.arange(n), counts)
    top = np.zeros(n)
    has = counts > 0
    top[has] = np.maximum.reduceat(W.data, W.indptr[:-1][has])
    out = np.zeros(n, np.int64)
    at = np.flatnonzero(W.data == top[rows])  # the largest entries, in row order and by column within a row
    first = np.unique(rows[at], return_index=True)
    out[first[0]] = W.indices[at[first[1]]]
    neg = has & (top < 0) | (has & (counts < W.shape[1]) & (top <= 0))  # an implicit zero beats them
    if np.any(neg):
        out[neg] = np.asarray(W[neg].toarray().argmax(1)).ravel()
    return out


def blend_transforms(W: sp.csr_matrix, A: np.ndarray) -> np.ndarray:
    """Per-point blended transforms (..., n, 3, 4) from weights (n, B) and A (..., B, 3, 4)."""
    A = np.asarray(A)
    B = A.shape[-3]
    batch = A.shape[:-3]
    flat = np.moveaxis(A.reshape(batch + (B, 12)), -2, 0).reshape(B, -1)  # (B, batch*12)
    M = W @ flat  # (n, batch*12)
    M = M.reshape((W.shape[0],) + batch + (3, 4))
    return np.moveaxis(M, 0, -3)


_IDENTITY_34 = np.hstack([np.eye(3), np.zeros((3, 1))])


def apply_blended(M: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply blended transforms given as offsets from identity: ``p + (M - [I|0]) p`` (exact at rest)."""
    return points + np.einsum("...nij,nj->...ni", M[..., :3], points) + M[..., 3]


def lbs(points: np.ndarray, weights, A: np.ndarray) -> np.ndarray:
    """Pose rest ``points`` (n, 3) with ``weights`` (n, B) and skinning transforms ``A`` ((F,) B, 3, 4)."""
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points: expected (n, 3), got {P.shape}")
    W = as_weights(weights, len(P), np.asarray(A).shape[-3])
    return apply_blended(blend_transforms(W, np.asarray(A, dtype=np.float64) - _IDENTITY_34), P)


def inverse_lbs(posed: np.ndarray, weights, A: np.ndarray, min_det: float = 0.2) -> np.ndarray:
    """Un-pose ``posed`` (n, 3): solve ``M_i x_i = p_i`` per point with its blended transform.

    Where weights blend very different rotations the blended matrix is near-singular (|det| < ``min_det``) and
    the exact solve would throw the point far away; those points are un-posed with the blend of the bones'
    inverse transforms instead (stable, exact for rigidly attached points, approximate elsewhere).
    """
    P = np.asarray(posed, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points: expected (n, 3), got {P.shape}")
    A = np.asarray(A, dtype=np.float64)
    W = as_weights(weights, len(P), A.shape[-3])
    M = blend_transforms(W, A)
    det = np.linalg.det(M[:, :, :3])
    bad = np.abs(det) < min_det
    out = np.empty_like(P)
    ok = ~bad
    out[ok] = np.linalg.solve(M[ok, :, :3], (P[ok] - M[ok, :, 3])[..., None])[..., 0]
    if np.any(bad):
        Rt = np.swapaxes(A[:, :, :3], 1, 2)
        Ainv = np.concatenate([Rt, -np.einsum("bij,bj->bi", Rt, A[:, :, 3])[..., None]], axis=2)
        Mi = blend_transforms(W[bad], Ainv)
        out[bad] = np.einsum("nij,nj->ni", Mi[:, :, :3], P[bad]) + Mi[:, :, 3]
    return out


class Poser:
    """Precomputed LBS for one set of rest points: ``Poser(...).pose(poses, trans)`` is fast and repeatable.

    Uses float32 sparse products: posing 60k points costs a few milliseconds.
    """

    def __init__(self, rest_points: np.ndarray, weights, skeleton: Skeleton, dtype=np.float32):
        P = np.asarray(rest_points, dtype=np.float64)
        if P.ndim != 2 or P.shape[1] != 3:
            raise ValueError(f"rest points: expected (n, 3), got {P.shape}")
        self.skeleton = skeleton
        self.weights = as_weights(weights, len(P), skeleton.n_bones)
        self._W = self.weights.astype(dtype)
        self._P = P.astype(dtype)
        self.dtype = dtype

    @property
    def n_points(self) -> int:
        return len(self._P)

    def transforms(self, poses, trans=None) -> tuple[np.ndarray, np.ndarray]:
        return forward_kinematics(self.skeleton.parents, self.skeleton.heads, poses, trans)

    def pose(self, poses, trans=None) -> np.ndarray:
        """Posed points (n, 3) for one pose, or (F, n, 3) for a batch of poses."""
        _, A = self.transforms(poses, trans)
        single = A.ndim == 3
        A = A[None] if single else A
        out = np.empty((A.shape[0], self.n_points, 3), dtype=self.dtype)
        x, y, z = self._P[:, 0], self._P[:, 1], self._P[:, 2]
        for f in range(A.shape[0]):
            # blend offsets from the identity so that the rest pose is reproduced exactly
            M = self._W @ (A[f] - _IDENTITY_34).reshape(-1, 12).astype(self.dtype)  # (n, 12)
            for r in range(3):
                c = 4 * r
                np.multiply(M[:, c], x, out=out[f, :, r])
                out[f, :, r] += self._P[:, r]
                out[f, :, r] += M[:, c + 1] * y
                out[f, :, r] += M[:, c + 2] * z
                out[f, :, r] += M[:, c + 3]
        return out[0] if single else out

    def joints(self, poses, trans=None) -> np.ndarray:
        """Posed joint heads ((F,) B, 3)."""
        G, _ = self.transforms(poses, trans)
        return G[..., :3, 3]
