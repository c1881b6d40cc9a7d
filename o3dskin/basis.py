"""Spectral (Laplace-Beltrami) bases, computed once and reused — plus HKS / WKS descriptors and
automatic extremities.

* :func:`compute_basis` solves ``L phi = lambda M phi`` (robust-laplacian's intrinsic-Delaunay Laplacian for
  meshes, its point-cloud Laplacian for points; SciPy ``eigsh`` in shift-invert mode) and returns a
  :class:`SpectralBasis` with M-orthonormal eigenvectors.
* **Area normalisation** (default): ``M`` is divided by the total area, so the shape has area 1, eigenvalues are
  multiplied by the area and eigenvectors by ``sqrt(area)`` — bases of differently sized shapes are comparable.
* **Sign convention** (deterministic, intrinsic): each eigenvector is signed so that its M-weighted third moment
  ``sum_i M_i phi_i^3`` is positive; when that is negligible (symmetric eigenfunctions) the entry of largest
  ``|phi|`` is made positive. Signs are pose invariant for isometric shapes except for those near-symmetric
  eigenfunctions, which a functional-map estimator must resolve anyway (eigenvectors of repeated eigenvalues are
  only defined up to a rotation of their eigenspace).
* **Large inputs** (``n > 1.5 * 12000`` by default): meshes are simplified with Open3D quadric decimation to
  ~12000 vertices (point clouds: farthest-point subsample), the basis is solved there and extended to every
  point by inverse-distance interpolation from its 3 nearest subsample points, then re-M-orthonormalised on
  the full shape (Cholesky). The subsample basis is kept as ``basis.sub`` with the (n, n_sub) sparse
  ``basis.interp`` — functional maps can be computed on the subsample and extended with ``interp``.
* **Coordinate residual functions** (CMH, Melzi et al. 2019, "Matrix-based discrete representations"):
  :meth:`SpectralBasis.with_coordinates` appends the M-orthonormalised residual of x, y, z after projection on
  the eigenfunctions, so that ``reconstruct(project(X)) == X`` exactly.
* :func:`cached_basis` caches bases on disk (``$O3DSKIN_CACHE`` or ``~/.cache/o3dskin``), keyed by a content hash.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from .geometry import (GeometryError, _voxel_representatives, as_shape, farthest_point_sample,
                       mesh_components, vertex_areas)

__all__ = ["SpectralBasis", "BasisError", "compute_basis", "cached_basis", "default_cache_dir", "hks", "wks",
           "geodesic_extremities", "surface_samples", "BASIS_VERSION", "DEFAULT_SUBSAMPLE"]

BASIS_VERSION = "o3dskin-basis-1"
#: target size of the subsample used for large inputs (``subsample=None``)
DEFAULT_SUBSAMPLE = 12000
_ROW_CHUNK = 65536


class BasisError(GeometryError):
    """The eigenproblem could not be set up or solved."""


# ----------------------------------------------------------------------------------------------
# SpectralBasis
# ----------------------------------------------------------------------------------------------
@dataclass(eq=False)
class SpectralBasis:
    """Laplace-Beltrami eigenpairs of a shape: ``evecs`` (n, k) M-orthonormal, ``evals`` (k,) ascending.

    ``mass`` (n,) is the lumped (diagonal) mass; ``M`` gives it as a sparse diagonal matrix. Columns after
    ``n_eigen`` (if any) are coordinate residual functions (see :meth:`with_coordinates`), whose ``evals``
    are their Rayleigh quotients. ``stiffness`` is the Laplacian ``L`` (only when solved at full
    resolution). ``sub``/``interp``: the subsample basis and the (n, n_sub) interpolation matrix used to
    extend it, when the input was subsampled. ``info``: method, sizes, timings.
    """

    evals: np.ndarray
    evecs: np.ndarray
    mass: np.ndarray
    n_eigen: int | None = None
    stiffness: sp.csr_matrix | None = None
    points: np.ndarray | None = None
    sub: "SpectralBasis | None" = None
    interp: sp.csr_matrix | None = None
    sub_to_full: np.ndarray | None = None
    info: dict = field(default_factory=dict)
    chol: np.ndarray | None = None  # upper Cholesky factor used to re-orthonormalise the extension

    def __post_init__(self) -> None:
        self.evals = np.asarray(self.evals, dtype=np.float64)
        self.mass = np.asarray(self.mass, dtype=np.float64).ravel()
        if self.evecs.ndim != 2 or self.evecs.shape != (self.mass.shape[0], self.evals.shape[0]):
            raise ValueError(f"SpectralBasis: evecs {self.evecs.shape}, mass {self.mass.shape} and "
                             f"evals {self.evals.shape} do not match")
        if self.n_eigen is None:
            self.n_eigen = int(self.evals.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.evecs.shape[0])

    @property
    def k(self) -> int:
        """Number of basis functions (eigenfunctions + coordinate functions)."""
        return int(self.evecs.shape[1])

    @property
    def M(self) -> sp.dia_matrix:
        """Lumped mass as a sparse diagonal matrix."""
        return sp.diags(self.mass)

    @property
    def n_coordinate_functions(self) -> int:
        return self.k - int(self.n_eigen)

    def project(self, f: np.ndarray) -> np.ndarray:
        """Spectral coefficients ``Phi^T M f`` of per-point values ``f`` (n,) or (n, d)."""
        f = np.asarray(f, dtype=np.float64)
        if f.shape[0] != self.n_points:
            raise ValueError(f"project: expected {self.n_points} rows, got {f.shape[0]}")
        mf = self.mass * f if f.ndim == 1 else self.mass[:, None] * f
        return self.evecs.T @ mf

    def reconstruct(self, coeffs: np.ndarray) -> np.ndarray:
        """Per-point values ``Phi c`` from coefficients (k,) or (k, d) (leading rows if fewer than k)."""
        c = np.asarray(coeffs, dtype=np.float64)
        if c.shape[0] > self.k:
            raise ValueError(f"reconstruct: {c.shape[0]} coefficients for a {self.k}-function basis")
        return self.evecs[:, :c.shape[0]] @ c

    def truncated(self, k: int) -> "SpectralBasis":
        """The first ``k`` eigenfunctions only (drops coordinate functions)."""
        k = int(min(k, self.n_eigen))
        sub = self.sub.truncated(k) if self.sub is not None else None
        return SpectralBasis(self.evals[:k].copy(), np.ascontiguousarray(self.evecs[:, :k]), self.mass,
                             k, self.stiffness, self.points, sub, self.interp, self.sub_to_full,
                             dict(self.info, k=k), None if self.chol is None else self.chol[:k, :k].copy())

    def with_coordinates(self, X: np.ndarray | None = None) -> "SpectralBasis":
        """Basis augmented with the coordinate residual functions (CMH, Melzi et al. 2019).

        ``R = X - Phi Phi^T M X`` (the part of the xyz coordinates the eigenfunctions miss) is
        M-orthonormalised and appended as (up to) 3 extra columns, so ``reconstruct(project(X)) == X``.
        ``X`` defaults to the shape's points. Their ``evals`` are Rayleigh quotients ``q^T L q`` (with the
        subsample Laplacian when the basis was subsampled); columns are appended after the eigenfunctions,
        not interleaved. Already augmented bases are re-augmented from their eigenfunctions.
        """
        if X is None:
            if self.points is None:
                raise ValueError("with_coordinates: the basis has no points; pass X")
            X = self.points
        X = np.asarray(X, dtype=np.float64)
        if X.ndim == 1:
            X = X[:, None]
        if X.shape[0] != self.n_points:
            raise ValueError(f"with_coordinates: X has {X.shape[0]} rows, the basis {self.n_points}")
        ne = int(self.n_eigen)
        Phi = self.evecs[:, :ne]
        m = self.mass
        R = X - Phi @ (Phi.T @ (m[:, None] * X))
        R -= Phi @ (Phi.T @ (m[:, None] * R))  # second Gram-Schmidt pass for orthogonality to Phi
        G = R.T @ (m[:, None] * R)
        s, U = np.linalg.eigh(G)
        scale = float(np.sum(X * (m[:, None] * X)))
        ok = s > 1e-24 * max(scale, 1e-300)
        Q = R @ (U[:, ok] / np.sqrt(s[ok]))
        Q -= Phi @ (Phi.T @ (m[:, None] * Q))
        # final M-orthonormalisation of Q (Cholesky) against round-off
        if Q.shape[1]:
            C = np.linalg.cholesky(Q.T @ (m[:, None] * Q))
            Q = sla.solve_triangular(C, Q.T, lower=True).T
        lam = self._rayleigh(Q)
        ev = np.concatenate([self.evals[:ne], lam])
        return SpectralBasis(ev, np.hstack([Phi, Q]), m, ne, self.stiffness, self.points, self.sub,
                             self.interp, self.sub_to_full, dict(self.info, coordinate_functions=int(ok.sum())))

    def _rayleigh(self, Q: np.ndarray) -> np.ndarray:
        if Q.shape[1] == 0:
            return np.zeros(0)
        if self.stiffness is not None:
            return np.einsum("ij,ij->j", Q, self.stiffness @ Q)
        if self.sub is not None and self.sub.stiffness is not None and self.sub_to_full is not None:
            q = Q[self.sub_to_full]
            den = np.einsum("ij,i,ij->j", q, self.sub.mass, q)
            return np.einsum("ij,ij->j", q, self.sub.stiffness @ q) / np.maximum(den, 1e-300)
        return np.full(Q.shape[1], float(self.evals[int(self.n_eigen) - 1]))

    def orthonormality_error(self) -> float:
        """max |Phi^T M Phi - I| (computed in row chunks)."""
        G = _gram(self.evecs, self.mass)
        return float(np.abs(G - np.eye(self.k)).max())

    def __repr__(self) -> str:
        extra = f" + {self.n_coordinate_functions} coordinate functions" if self.n_coordinate_functions else ""
        subs = f", solved on {self.sub.n_points} subsample points" if self.sub is not None else ""
        return f"SpectralBasis({self.n_points} points, {self.n_eigen} eigenpairs{extra}{subs})"

    # -- serialisation ------------------------------------------------------------------------------
    def _to_arrays(self, prefix: str = "") -> dict:
        a: dict = {prefix + "evals": self.evals, prefix + "mass": self.mass,
                   prefix + "n_eigen": np.int64(self.n_eigen),
                   prefix + "info": np.array(json.dumps(_jsonable(self.info)))}
        if self.points is not None:
            a[prefix + "points"] = self.points
        if self.stiffness is not None:
            L = self.stiffness.tocsr()
            a.update({prefix + "L_data": L.data, prefix + "L_indices": L.indices, prefix + "L_indptr": L.indptr,
                      prefix + "L_shape": np.array(L.shape)})
        if self.sub is None:
            a[prefix + "evecs"] = self.evecs
        else:
            a.update(self.sub._to_arrays(prefix + "sub_"))
            W = self.interp.tocsr()
            a.update({prefix + "W_data": W.data, prefix + "W_indices": W.indices, prefix + "W_indptr": W.indptr,
                      prefix + "W_shape": np.array(W.shape), prefix + "chol": self.chol,
                      prefix + "sub_to_full": self.sub_to_full})
        return a

    @classmethod
    def _from_arrays(cls, a, prefix: str = "") -> "SpectralBasis":
        g = lambda k: a[prefix + k]  # noqa: E731
        has = lambda k: (prefix + k) in a  # noqa: E731
        info = json.loads(str(g("info")))
        L = None
        if has("L_data"):
            L = sp.csr_matrix((g("L_data"), g("L_indices"), g("L_indptr")), shape=tuple(g("L_shape")))
        pts = g("points") if has("points") else None
        if has("evecs"):
            return cls(g("evals"), g("evecs"), g("mass"), int(g("n_eigen")), L, pts, info=info)
        sub = cls._from_arrays(a, prefix + "sub_")
        W = sp.csr_matrix((g("W_data"), g("W_indices"), g("W_indptr")), shape=tuple(g("W_shape")))
        chol = g("chol")
        evecs = _extend(W, sub.evecs, chol)
        return cls(g("evals"), evecs, g("mass"), int(g("n_eigen")), L, pts, sub, W, g("sub_to_full"),
                   info=info, chol=chol)


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, (np.integer,)):
            v = int(v)
        elif isinstance(v, (np.floating,)):
            v = float(v)
        elif isinstance(v, dict):
            v = _jsonable(v)
        elif isinstance(v, np.ndarray):
            continue
        out[k] = v
    return out


def _gram(Phi: np.ndarray, m: np.ndarray) -> np.ndarray:
    k = Phi.shape[1]
    G = np.zeros((k, k))
    for s in range(0, Phi.shape[0], _ROW_CHUNK):
        P = Phi[s:s + _ROW_CHUNK]
        G += P.T @ (m[s:s + _ROW_CHUNK, None] * P)
    return G


def _extend(W: sp.csr_matrix, sub_evecs: np.ndarray, chol: np.ndarray) -> np.ndarray:
    """``W @ Phi_sub @ inv(chol)`` (chol upper triangular), applying inv(chol) at the subsample level."""
    Rinv = sla.solve_triangular(chol, np.eye(chol.shape[0]), lower=False)
    return np.asarray(W @ (sub_evecs @ Rinv))


# ----------------------------------------------------------------------------------------------
# eigen-solver
# ----------------------------------------------------------------------------------------------
def _sign_fix(evecs: np.ndarray, mass: np.ndarray) -> np.ndarray:
    third = (mass[:, None] * evecs ** 3).sum(0)
    absm = (mass[:, None] * np.abs(evecs) ** 3).sum(0)
    big = evecs[np.argmax(np.abs(evecs), axis=0), np.arange(evecs.shape[1])]
    sign = np.where(np.abs(third) > 1e-6 * absm, np.sign(third), np.sign(big))
    sign[sign == 0] = 1.0
    return evecs * sign


def _blas_single_thread():
    """ARPACK's BLAS-2 work is memory bound: multi-threaded OpenBLAS only spins (5x slower wall time on a
    busy 2-core machine). Limit it with threadpoolctl when available."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def _solve(L: sp.spmatrix, mass: np.ndarray, k: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """k smallest eigenpairs of L phi = lambda diag(mass) phi, M-orthonormal, ascending, signed."""
    with _blas_single_thread():
        return _solve_impl(L, mass, k, seed)


def _solve_impl(L: sp.spmatrix, mass: np.ndarray, k: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    n = L.shape[0]
    if k >= n - 1:
        raise BasisError(f"basis: k={k} eigenpairs requested for only {n} points (need k < n - 1)")
    M = sp.diags(mass).tocsc()
    L = sp.csc_matrix(L)
    sigma = -1e-2 / float(mass.sum())  # -0.01 in area-normalised units; L - sigma M is SPD
    v0 = np.random.default_rng(seed).standard_normal(n)
    ncv = min(n, max(2 * k + 1, 20))
    try:
        evals, evecs = spla.eigsh(L, k=k, M=M, sigma=sigma, which="LM", v0=v0, ncv=ncv)
    except spla.ArpackNoConvergence:
        try:
            evals, evecs = spla.eigsh(L, k=k, M=M, sigma=sigma, which="LM", v0=v0,
                                      ncv=min(n, 3 * k + 1), maxiter=20 * n)
        except spla.ArpackNoConvergence as e:
            raise BasisError(f"basis: the eigen-solver did not converge for k={k} on {n} points") from e
    except RuntimeError as e:
        raise BasisError(f"basis: the eigen-solver failed on {n} points ({e}); degenerate geometry?") from e
    order = np.argsort(evals)
    evals, evecs = evals[order], evecs[:, order]
    evals[np.abs(evals) < 1e-9 * max(abs(evals[-1]), 1e-300)] = 0.0
    # ARPACK returns M-orthonormal vectors; one Cholesky pass removes round-off
    G = evecs.T @ (mass[:, None] * evecs)
    if np.abs(G - np.eye(k)).max() > 1e-10:
        C = np.linalg.cholesky(G)
        evecs = sla.solve_triangular(C, evecs.T, lower=True).T
    return evals, _sign_fix(evecs, mass)


def _laplacian(points: np.ndarray, faces: np.ndarray | None, n_neighbors: int, mollify: float):
    import robust_laplacian as rl
    if faces is not None and len(faces):
        L, M = rl.mesh_laplacian(np.ascontiguousarray(points), np.ascontiguousarray(faces, dtype=np.int64),
                                 mollify_factor=mollify)
    else:
        L, M = rl.point_cloud_laplacian(np.ascontiguousarray(points), mollify_factor=mollify,
                                        n_neighbors=int(min(n_neighbors, len(points) - 1)))
    return sp.csr_matrix(L), np.asarray(M.diagonal(), dtype=np.float64)


def _compact_mesh(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    used = np.zeros(len(V), bool)
    used[F.ravel()] = True
    new = np.cumsum(used) - 1
    return V[used], new[F]


def surface_samples(points: np.ndarray, faces: np.ndarray, m: int, seed: int = 0, with_faces: bool = False):
    """(m, 3) evenly spread points on a triangle mesh: 4 m area-weighted random samples (numpy RNG, seeded),
    reduced to m by farthest-point sampling (blue-noise-like spacing). ``with_faces``: also the (m,) triangle
    each point lies on."""
    v = points[faces]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    if not np.isfinite(area.sum()) or area.sum() <= 0:
        raise BasisError("basis: the mesh has zero area")
    rng = np.random.default_rng(seed)
    dense = 4 * int(m)
    tri = rng.choice(len(faces), size=dense, p=area / area.sum())
    r1, r2 = rng.random((2, dense))
    s1 = np.sqrt(r1)
    bary = np.stack([1 - s1, s1 * (1 - r2), s1 * r2], 1)
    samples = np.einsum("nk,nkj->nj", bary, v[tri])
    keep = farthest_point_sample(samples, int(m), seed=seed)
    return (samples[keep], tri[keep]) if with_faces else samples[keep]


def _idw(sub_points: np.ndarray, points: np.ndarray, k: int = 3) -> tuple[sp.csr_matrix, np.ndarray]:
    """(n, n_sub) inverse-distance interpolation from the k nearest subsample points; and nearest index."""
    k = min(k, len(sub_points))
    d, idx = cKDTree(sub_points).query(points, k=k, workers=-1)
    d = d.reshape(len(points), k)
    idx = idx.reshape(len(points), k)
    eps = 1e-9 * float(np.linalg.norm(points.max(0) - points.min(0)))
    w = 1.0 / np.maximum(d, eps) ** 2
    w /= w.sum(1, keepdims=True)
    W = sp.csr_matrix((w.ravel(), idx.ravel(), np.arange(0, k * len(points) + 1, k)),
                      shape=(len(points), len(sub_points)))
    return W, idx[:, 0]


def _input_arrays(shape_or_points: Any, faces: Any) -> tuple[np.ndarray, np.ndarray | None]:
    s = as_shape(shape_or_points, faces)
    P = s.points
    if len(P) == 0:
        raise BasisError(f"basis: {s.name} has no points")
    if not np.all(np.isfinite(P)):
        raise BasisError(f"basis: {s.name} has NaN or infinite coordinates; run geometry.clean first")
    return P, (s.faces if s.is_mesh else None)


def compute_basis(shape_or_points: Any, faces: Any = None, k: int = 120, *, subsample: int | None = None,
                  normalize_area: bool = True, n_neighbors: int = 30, mollify_factor: float = 1e-5,
                  seed: int = 0) -> SpectralBasis:
    """Laplace-Beltrami basis of a (cleaned) mesh or point cloud.

    Parameters
    ----------
    shape_or_points : a :class:`~o3dskin.geometry.Shape` (ideally from ``clean``), an (n, 3) array (+ ``faces``)
        or anything :func:`~o3dskin.geometry.as_shape` accepts.
    k : number of eigenpairs (the constant one included).
    subsample : ``None`` = automatic: inputs with more than ``1.5 * DEFAULT_SUBSAMPLE`` points are solved on
        ``DEFAULT_SUBSAMPLE`` (12000) points; an int ``s`` subsamples whenever ``n > s``; ``0`` never.
    normalize_area : scale the mass so the total area is 1 (eigenvalues scale by the area).
    n_neighbors : neighbourhood size of the point-cloud Laplacian.
    """
    t0 = time.perf_counter()
    P, F = _input_arrays(shape_or_points, faces)
    n = len(P)
    k = int(k)
    if k < 1:
        raise ValueError(f"compute_basis: k must be >= 1, got {k}")
    if subsample is None:
        target = DEFAULT_SUBSAMPLE if n > 1.5 * DEFAULT_SUBSAMPLE else 0
    else:
        target = int(subsample) if (subsample and n > int(subsample)) else 0
    info: dict = {"version": BASIS_VERSION, "n_points": n, "k": k, "normalize_area": bool(normalize_area)}

    if F is not None:
        unref = int(np.sum(np.bincount(F.ravel(), minlength=n) == 0))
        if unref:
            raise BasisError(f"basis: {unref} of {n} mesh vertices are not used by any triangle; "
                             "run geometry.clean first")
    ncomp = mesh_components(F, n)[0] if F is not None else 1
    if not target and ncomp == 1:
        info["laplacian"] = "mesh" if F is not None else "point_cloud"
        L, m = _laplacian(P, F, n_neighbors, mollify_factor)
        bad = ~np.isfinite(m) | (m <= 0)
        if np.any(bad) or not np.all(np.isfinite(L.data)):
            raise BasisError(f"basis: {int(bad.sum())} of {n} points have zero or invalid area (unreferenced or "
                             "duplicate vertices?); run geometry.clean first")
        area = float(m.sum())
        if not np.isfinite(area) or area <= 0:
            raise BasisError("basis: zero or invalid total area (degenerate geometry)")
        if normalize_area:
            m = m / area
        info["area"] = area
        t1 = time.perf_counter()
        evals, evecs = _solve(L, m, k, seed)
        info["time_laplacian"] = t1 - t0
        info["time_eigs"] = time.perf_counter() - t1
        info["time_total"] = time.perf_counter() - t0
        return SpectralBasis(evals, evecs, m, k, L, P, info=info)

    # ---- subsampled path -------------------------------------------------------------------------
    # (a mesh made of several touching parts — modular characters, clothes — is resampled evenly and solved
    #  with the point-cloud Laplacian, whose kNN graph bridges the parts)
    sub_P = sub_F = sub_to_full = None
    if ncomp > 1:
        m_s = target if target else int(np.clip(n, 4000, DEFAULT_SUBSAMPLE))
        sub_P = surface_samples(P, F, m_s, seed=seed)
        info["note"] = (f"mesh has {ncomp} connected components: point-cloud Laplacian on {m_s} evenly spread "
                        "surface samples")
        info["subsample"] = f"{m_s} surface samples"
    elif F is not None:
        from ._lazy import open3d
        o3d = open3d()
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(P), o3d.utility.Vector3iVector(F.astype(np.int32)))
        dec = mesh.simplify_quadric_decimation(int(2 * target))
        V2, F2 = _compact_mesh(np.asarray(dec.vertices), np.asarray(dec.triangles).astype(np.int64))
        if len(F2) and len(V2) > k + 2 and mesh_components(F2, len(V2))[0] == 1:
            sub_P, sub_F = V2, F2
            info["subsample"] = f"quadric decimation to {len(V2)} vertices"
    if sub_P is None:
        idx = farthest_point_sample(P, target, seed=seed)
        sub_P, sub_to_full = P[idx], idx
        info["subsample"] = f"farthest-point sample of {len(idx)} points"
    t1 = time.perf_counter()
    sub = compute_basis(sub_P, sub_F, k, subsample=0, normalize_area=normalize_area,
                        n_neighbors=n_neighbors, mollify_factor=mollify_factor, seed=seed)
    t2 = time.perf_counter()
    W, nearest = _idw(sub_P, P, 3)
    # full-resolution lumped mass
    if F is not None:
        m = vertex_areas(P, F)
    else:
        cnt = np.bincount(nearest, minlength=len(sub_P)).astype(np.float64)
        sub_area = sub.mass * (sub.info["area"] if normalize_area else 1.0)
        m = sub_area[nearest] / cnt[nearest]
    area = float(m.sum())
    if normalize_area:
        m = m / area
    info["area"] = area
    # Gram matrix of the extended functions, (W Phi)^T M (W Phi), via the small n_sub x n_sub W^T M W
    S = (W.T @ sp.diags(m) @ W).tocsr()
    G = sub.evecs.T @ (S @ sub.evecs)
    chol = np.linalg.cholesky(0.5 * (G + G.T)).T  # upper: G = R^T R
    evecs = _extend(W, sub.evecs, chol)
    if sub_to_full is None:
        sub_to_full = cKDTree(P).query(sub_P, k=1, workers=-1)[1]
    info["laplacian"] = sub.info["laplacian"]
    info["n_sub"] = len(sub_P)
    info["time_subsample"] = t1 - t0
    info["time_sub_basis"] = t2 - t1
    info["time_extend"] = time.perf_counter() - t2
    info["time_total"] = time.perf_counter() - t0
    return SpectralBasis(sub.evals.copy(), evecs, m, k, None, P, sub, W, sub_to_full, info=info, chol=chol)


# ----------------------------------------------------------------------------------------------
# disk cache
# ----------------------------------------------------------------------------------------------
def default_cache_dir() -> Path:
    """``$O3DSKIN_CACHE`` or ``~/.cache/o3dskin``."""
    env = os.environ.get("O3DSKIN_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "o3dskin"


def _cache_key(P: np.ndarray, F: np.ndarray | None, k: int, options: dict) -> str:
    h = hashlib.sha1()
    h.update(BASIS_VERSION.encode())
    h.update(np.ascontiguousarray(P, dtype=np.float64).tobytes())
    h.update(b"faces")
    if F is not None:
        h.update(np.ascontiguousarray(F, dtype=np.int64).tobytes())
    h.update(json.dumps({"k": int(k), **options}, sort_keys=True, default=str).encode())
    return h.hexdigest()


def template_basis(template: Any, k: int) -> SpectralBasis:
    """A template's basis with ``k`` eigenfunctions: on disk (:func:`cached_basis`) and kept on
    ``template._cache``, so the correspondence, weight and skeleton stages share one solve."""
    key = ("basis", int(k))
    if key not in template._cache:
        F = template.faces if len(template.faces) else None
        template._cache[key] = cached_basis(template.vertices, int(k), faces=F)
    return template._cache[key]


def cached_basis(shape: Any, k: int = 120, cache_dir: str | os.PathLike | None = None,
                 faces: Any = None, **options) -> SpectralBasis:
    """:func:`compute_basis` with an on-disk cache.

    Key: sha1 of a version string, the points and faces bytes, ``k`` and the ``options`` (passed on to
    ``compute_basis``). Files ``<cache_dir>/basis-<key>.npz`` are written atomically (temp file + rename);
    an unreadable cache file is recomputed. ``info['cache']`` says ``'hit'`` or ``'miss'``.
    """
    P, F = _input_arrays(shape, faces)
    d = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    opts = {"subsample": options.get("subsample"), "normalize_area": options.get("normalize_area", True),
            "n_neighbors": options.get("n_neighbors", 30), "mollify_factor": options.get("mollify_factor", 1e-5),
            "seed": options.get("seed", 0)}
    unknown = set(options) - set(opts)
    if unknown:
        raise TypeError(f"cached_basis: unknown options {sorted(unknown)}")
    key = _cache_key(P, F, k, opts)
    path = d / f"basis-{key}.npz"
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                b = SpectralBasis._from_arrays({name: z[name] for name in z.files})
            if b.n_points == len(P) and b.n_eigen == int(k):
                b.info.update(cache="hit", cache_path=str(path))
                return b
        except Exception:  # noqa: BLE001 - corrupt / old cache file: recompute and overwrite
            pass
    b = compute_basis(P, F, k, **opts)
    d.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".basis-", suffix=".npz.tmp", dir=d)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **b._to_arrays())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    b.info.update(cache="miss", cache_path=str(path))
    return b


# ----------------------------------------------------------------------------------------------
# descriptors
# ----------------------------------------------------------------------------------------------
def _eigen_part(basis: SpectralBasis, drop_zero: bool) -> tuple[np.ndarray, np.ndarray]:
    ne = int(basis.n_eigen)
    ev = np.abs(basis.evals[:ne])
    keep = ev > 1e-8 * ev.max() if drop_zero else np.ones(ne, bool)
    return ev[keep], keep


def _squared_weighted(evecs: np.ndarray, cols: np.ndarray, coefs: np.ndarray) -> np.ndarray:
    """(phi[:, cols]**2) @ coefs.T, by row chunks."""
    out = np.empty((evecs.shape[0], coefs.shape[0]))
    for s in range(0, evecs.shape[0], _ROW_CHUNK):
        out[s:s + _ROW_CHUNK] = (evecs[s:s + _ROW_CHUNK][:, cols] ** 2) @ coefs.T
    return out


def hks(basis: SpectralBasis, n_times: int = 16, times: np.ndarray | None = None,
        scaled: bool = True) -> np.ndarray:
    """Heat kernel signature (n, n_times): ``sum_i exp(-lambda_i t) phi_i(x)^2``.

    Default times (pyFM's): log-spaced from ``4 ln10 / lambda_max`` to ``4 ln10 / lambda_1``. ``scaled``
    divides each column by the heat trace ``sum_i exp(-lambda_i t)``.
    """
    ev, keep = _eigen_part(basis, drop_zero=False)
    pos = ev[ev > 1e-8 * ev.max()]
    if len(pos) < 2:
        raise BasisError("hks: need at least 2 non-zero eigenvalues")
    t = (np.geomspace(4 * np.log(10) / pos.max(), 4 * np.log(10) / pos.min(), int(n_times))
         if times is None else np.asarray(times, dtype=np.float64).ravel())
    coefs = np.exp(-np.outer(t, ev))  # (T, K)
    out = _squared_weighted(basis.evecs, np.flatnonzero(keep), coefs)
    if scaled:
        out /= coefs.sum(1)[None, :]
    return out


def wks(basis: SpectralBasis, n_energies: int = 64, variance: float = 6.0, scaled: bool = True) -> np.ndarray:
    """Wave kernel signature (n, n_energies), pyFM-style.

    Energies ``e`` linspace over ``[log lambda_1 + 2 sigma, log lambda_max - 2 sigma]``,
    ``sigma = variance * (log lambda_max - log lambda_1) / n_energies``; weight
    ``exp(-(e - log lambda_i)^2 / (2 sigma^2))``; the zero eigenvalue is skipped; ``scaled`` normalises
    each energy by its total weight.
    """
    ev, keep = _eigen_part(basis, drop_zero=True)
    if len(ev) < 2:
        raise BasisError("wks: need at least 2 non-zero eigenvalues")
    loge = np.log(ev)
    e_min, e_max = loge.min(), loge.max()
    sigma = float(variance) * (e_max - e_min) / int(n_energies)
    e = np.linspace(e_min + 2 * sigma, e_max - 2 * sigma, int(n_energies))
    coefs = np.exp(-np.square(e[:, None] - loge[None, :]) / (2 * sigma ** 2))  # (E, K)
    out = _squared_weighted(basis.evecs, np.flatnonzero(keep), coefs)
    if scaled:
        out /= coefs.sum(1)[None, :]
    return out


# ----------------------------------------------------------------------------------------------
# extremities
# ----------------------------------------------------------------------------------------------
def geodesic_extremities(shape: Any, k: int = 5, *, max_points: int = 20000, radius: float = 0.1,
                         max_candidates: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Automatic extremities (head, hands, feet of a body; tips of a star): ``(indices (k,), scores (k,))``.

    Heat-method geodesic distance ``d`` from the surface point nearest the centroid (potpourri3d
    ``MeshHeatMethodDistanceSolver`` / ``PointCloudHeatSolver``; inputs above ``max_points`` are first
    decimated / farthest-point subsampled). Candidates are points where ``d`` is maximal within a Euclidean
    ball of ``radius * max(d)``; each candidate's score is ``min(d(c), g(c)) / max(d)`` where ``g(c)`` is the
    geodesic distance to the nearest candidate with a larger ``d`` (infinite for the farthest one) — a
    persistence-like prominence in [0, 1]. Returns the ``k`` best, sorted by decreasing score; indices refer
    to the input points.
    """
    import potpourri3d as pp3d
    s = as_shape(shape)
    P, F = s.points, (s.faces if s.is_mesh else None)
    n = len(P)
    if n < 10:
        raise GeometryError(f"{s.name}: too few points ({n}) to find extremities")
    if not np.all(np.isfinite(P)):
        raise GeometryError(f"{s.name}: NaN or infinite coordinates; run geometry.clean first")
    work_P, work_F, to_full = P, F, None
    if F is not None and mesh_components(F, n)[0] > 1:
        # several touching parts: heat distances on evenly spread surface samples bridge them
        work_P, work_F = surface_samples(P, F, min(max_points, 8000)), None
        to_full = cKDTree(P).query(work_P, k=1, workers=-1)[1]
    elif n > max_points:
        if work_F is not None:
            from ._lazy import open3d
            o3d = open3d()
            mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(P),
                                             o3d.utility.Vector3iVector(F.astype(np.int32)))
            dec = mesh.simplify_quadric_decimation(int(2 * max_points))
            V2, F2 = _compact_mesh(np.asarray(dec.vertices), np.asarray(dec.triangles).astype(np.int64))
            if len(F2) and mesh_components(F2, len(V2))[0] == 1:
                work_P, work_F = V2, F2
            else:
                work_F = None
        if work_F is None or work_P is P:
            idx = _voxel_representatives(P, max_points) if n > 4 * max_points else \
                farthest_point_sample(P, max_points)
            work_P, work_F = P[idx], None
        to_full = cKDTree(P).query(work_P, k=1, workers=-1)[1]
    if work_F is not None:
        solver = pp3d.MeshHeatMethodDistanceSolver(work_P, work_F)
        wts = vertex_areas(work_P, work_F)
    else:
        solver = pp3d.PointCloudHeatSolver(work_P)
        wts = np.ones(len(work_P))
    centroid = (wts[:, None] * work_P).sum(0) / wts.sum()
    center = int(np.argmin(np.linalg.norm(work_P - centroid, axis=1)))
    d = np.asarray(solver.compute_distance(center), dtype=np.float64)
    d[~np.isfinite(d)] = 0.0
    dmax = float(d.max())
    if dmax <= 0:
        raise GeometryError(f"{s.name}: geodesic distances are degenerate")
    # candidates: local maxima of d on a neighbourhood graph (mesh edges or 8-NN), above half the maximum,
    # then kept only if d is maximal within a Euclidean ball of radius * max(d)
    tree = cKDTree(work_P)
    if work_F is not None:
        ei = work_F[:, [0, 1, 2, 1, 2, 0]].ravel()
        ej = work_F[:, [1, 2, 0, 0, 1, 2]].ravel()
    else:
        _, nb = tree.query(work_P, k=min(9, len(work_P)), workers=-1)
        ei = np.repeat(np.arange(len(work_P)), nb.shape[1] - 1)
        ej = nb[:, 1:].ravel()
    nbmax = np.full(len(work_P), -np.inf)
    np.maximum.at(nbmax, ei, d[ej])
    loc = np.flatnonzero((d >= nbmax) & (d >= 0.5 * dmax))
    loc = loc[np.argsort(-d[loc], kind="stable")]
    balls = tree.query_ball_point(work_P[loc], radius * dmax, workers=-1)
    ok = np.array([d[b].max() <= d[i] for i, b in zip(loc, balls)], bool)  # few local maxima only
    cand = loc[ok][:max_candidates]
    cand_arr = np.asarray(cand, dtype=np.int64)
    C = len(cand_arr)
    D = np.empty((C, C))
    for j, c in enumerate(cand_arr):  # one prefactored heat solve per candidate (<= max_candidates)
        D[j] = np.asarray(solver.compute_distance(int(c)))[cand_arr]
    D = 0.5 * (D + D.T)
    dc = d[cand_arr]
    g = np.full(C, np.inf)
    for j in range(1, C):  # candidates are sorted by decreasing d
        g[j] = D[j, :j].min()
    score = np.minimum(dc, g) / dmax
    best = np.argsort(-score, kind="stable")[:k]
    idx = cand_arr[best]
    if to_full is not None:
        idx = to_full[idx]
    return idx.astype(np.int64), score[best]
