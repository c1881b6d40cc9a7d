"""Skinning-weight transfer from a rigged template to a target mesh or point cloud.

:func:`transfer_weights` gives the target (n, B) weights from a template -> target
:class:`~o3dskin.correspondence.Correspondence`, with one of :data:`METHODS`:

``p2p``
    weights copied through the point-to-point map, ``W_S = W_T[p2p]``.
``functional-raw`` / ``functional``
    weights mapped as functions through the functional map, ``W_S = Phi_S C Phi_T^+ W_T`` with
    ``Phi_T^+ = Phi_T^T M_T`` (M-orthonormal bases); ``-raw`` keeps the raw values (``raw=True`` returns them
    dense, for evaluation — the returned matrix is still clipped and renormalised so it is valid weights),
    ``functional`` clips negatives and renormalises.
``coordinate``
    the seed paper's eqs 7-10: the template's xyz mapped as functions, ``X~ = Phi_S C Phi_T^+ X_T``, then each
    target point takes the weights of the template vertex nearest to ``X~_i`` in 3D (KD-tree).
``refined`` (default)
    1. *embedding*: each target point's point on the template rest **surface** (triangle + barycentric) —
       the correspondence's own ``template_tri`` / ``template_bary`` when it has them, otherwise the closest
       surface point to the coordinate map computed with coordinate-residual functions
       (:meth:`~o3dskin.basis.SpectralBasis.with_coordinates`, so extremities are not shrunk); weights are
       interpolated barycentrically;
    2. *registered template*: the template posed by ``corr.pose`` / ``corr.trans``, then deformed by one affine
       map per bone blended like LBS (:class:`AffineAlignment`, robust least squares on the pairs, bones tied to
       their parents) — a pose-only registration leaves the body-shape difference in the residual (generated
       bodies are 1.37-2.24 m tall, the template 1.67 m), which would make every pair of a tall body look wrong;
    3. *rejection* as in Abdrashitov et al. 2023 ("Robust Skin Weights Transfer via Weight Inpainting"): a pair
       is kept when the target point lies within ``accept_distance`` x the target's bounding-box diagonal of its
       registered template point and their normals agree within ``accept_angle`` degrees (point-cloud normals
       up to sign: their orientation heuristic flips whole patches), and its confidence is not below
       ``min_confidence`` x the median confidence; a *far* pair (distance or confidence) gets a second chance
       with the closest point of the registered template, kept if it passes the same tests (``reembed`` rounds);
    4. *inpainting* of the rejected points on the target: minimise ``tr(W^T Q W)`` with the squared Laplacian
       ``Q = L M^-1 L`` (robust-laplacian for meshes and small point-cloud bands, a heat-kernel k-NN graph
       Laplacian for large point-cloud bands), the accepted points as Dirichlet constraints, all bones at once
       (one sparse LU, multi-RHS). Only a band around the rejected points is assembled, so the cost follows the
       number of rejected points, not the target size;
    5. optional second pass when ``rest_points`` (the target un-posed into the template's rest pose) is given:
       closest point on the (shape-aligned) template rest surface in the shared pose, same thresholds; accepted
       pairs replace the first pass (``rest_mode="replace"``) or only fill its rejections (``"fill"``), and the
       points rejected by both are inpainted.

Every method returns non-negative CSR weights whose rows sum to 1; ``max_influences=K`` keeps the K largest per
point (K = 4 for glTF) and renormalises.

Spectral bases: the correspondence's ``basis_template`` / ``basis_target`` (with its ``C``) when it has them;
otherwise they are computed here with :func:`o3dskin.basis.compute_basis` (the template's cached on the
template object) and ``C`` is rebuilt from the point map, ``C = Phi_S^T M_S Phi_T[p2p]``. Bases can also be
passed as ``basis_template=`` / ``basis_target=`` options (evaluation scripts do, to share them between methods).
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .geometry import _query_self
from .lbs import as_weights, prune_weights

__all__ = ["METHODS", "transfer_weights", "inpaint_weights", "AffineAlignment", "weight_errors",
           "WeightTransferError"]

METHODS = ("p2p", "functional", "functional-raw", "coordinate", "refined")

#: eigenfunctions used when the bases are computed here and the correspondence gives no size
DEFAULT_K = 50
#: raw functional/inpainted values below this are dropped before renormalising (keeps the CSR sparse)
MIN_WEIGHT = 1e-4
#: point-cloud inpainting bands larger than this use the k-NN graph Laplacian instead of robust-laplacian's
#: (which costs ~0.15 ms per point here; the inpainted weights measured the same)
CLOUD_ROBUST_MAX = 4000

_KNOWN_OPTS = {"raw", "k", "basis_template", "basis_target", "return_info", "min_weight",  # all methods
               "align", "reembed", "min_confidence", "oriented_normals", "rest_mode",  # refined
               "inpaint", "inpaint_rings", "laplacian_weight", "cloud_laplacian"}


class WeightTransferError(ValueError):
    """Bad input to the weight transfer (shapes, NaN, unknown method or option)."""


# ----------------------------------------------------------------------------------------------------------------
# input checks
# ----------------------------------------------------------------------------------------------------------------
def _check_template(template) -> tuple[np.ndarray, np.ndarray, sp.csr_matrix]:
    from .template import Template

    if not isinstance(template, Template):
        raise WeightTransferError(f"template: expected an o3dskin.template.Template, got {type(template).__name__}")
    V = np.asarray(template.vertices, dtype=np.float64)
    W = template.weights
    nW = W.shape[0] if hasattr(W, "shape") and len(W.shape) == 2 else None
    if nW != len(V):
        raise WeightTransferError(f"template weights: {nW} rows but the template has {len(V)} vertices")
    try:
        W = as_weights(W, len(V), template.skeleton.n_bones, "template weights")
    except ValueError as e:
        raise WeightTransferError(str(e)) from None
    s = np.asarray(W.sum(axis=1)).ravel()
    if np.any(s <= 0):
        raise WeightTransferError(f"template weights: {int(np.sum(s <= 0))} vertices have no weight at all")
    return V, np.asarray(template.faces, dtype=np.int64).reshape(-1, 3), W


def _check_target(target):
    from .geometry import Shape

    if not isinstance(target, Shape):
        raise WeightTransferError(f"target: expected a cleaned o3dskin.geometry.Shape, got {type(target).__name__}"
                                  " (use o3dskin.geometry.clean(as_shape(...)))")
    P = target.points
    if len(P) == 0:
        raise WeightTransferError(f"target {target.name}: has no points")
    if not np.all(np.isfinite(P)):
        raise WeightTransferError(f"target {target.name}: points contain NaN or infinite values "
                                  "(run o3dskin.geometry.clean first)")
    return P


def _field(corr, name):
    return getattr(corr, name, None)


def _check_corr(corr, n: int, nT: int, nF: int, B: int) -> dict:
    """Validated arrays of the correspondence (missing optional fields come back as None)."""
    if corr is None:
        raise WeightTransferError("corr: a Correspondence is required (o3dskin.correspondence.correspond)")
    out: dict[str, Any] = {}
    p2p = _field(corr, "p2p")
    if p2p is None:
        raise WeightTransferError("corr.p2p: missing (template vertex of each target point)")
    p2p = np.asarray(p2p)
    if p2p.shape != (n,):
        raise WeightTransferError(f"corr.p2p: expected shape ({n},) (one template vertex per target point), "
                                  f"got {p2p.shape}")
    if not np.issubdtype(p2p.dtype, np.integer):
        if not (np.all(np.isfinite(p2p)) and np.all(p2p == np.round(p2p))):
            raise WeightTransferError("corr.p2p: expected integer template vertex indices")
    p2p = p2p.astype(np.int64)
    if n and (p2p.min() < 0 or p2p.max() >= nT):
        raise WeightTransferError(f"corr.p2p: indices must be in [0, {nT}) (template vertices), "
                                  f"got [{p2p.min()}, {p2p.max()}]")
    out["p2p"] = p2p
    tri, bary = _field(corr, "template_tri"), _field(corr, "template_bary")
    if tri is not None and bary is not None and nF:
        tri = np.asarray(tri)
        bary = np.asarray(bary, dtype=np.float64)
        if tri.shape != (n,) or bary.shape != (n, 3):
            raise WeightTransferError(f"corr.template_tri / template_bary: expected ({n},) and ({n}, 3), "
                                      f"got {tri.shape} and {bary.shape}")
        tri = tri.astype(np.int64)
        if tri.min() < 0 or tri.max() >= nF:
            raise WeightTransferError(f"corr.template_tri: indices must be in [0, {nF}) (template triangles)")
        if not np.all(np.isfinite(bary)):
            raise WeightTransferError("corr.template_bary: contains NaN or infinite values")
        b = np.clip(bary, 0.0, None)
        s = b.sum(1, keepdims=True)
        if np.any(s <= 0):
            raise WeightTransferError("corr.template_bary: some rows are all zero")
        out["tri"], out["bary"] = tri, b / s
    else:
        out["tri"] = out["bary"] = None
    conf = _field(corr, "confidence")
    if conf is not None:
        conf = np.asarray(conf, dtype=np.float64)
        if conf.shape != (n,):
            raise WeightTransferError(f"corr.confidence: expected shape ({n},), got {conf.shape}")
        if not np.all(np.isfinite(conf)):
            raise WeightTransferError("corr.confidence: contains NaN or infinite values")
    out["confidence"] = conf
    pose, trans = _field(corr, "pose"), _field(corr, "trans")
    if pose is not None:
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape not in ((B, 3), (B, 3, 3)):
            raise WeightTransferError(f"corr.pose: expected ({B}, 3) axis-angle (the template has {B} bones), "
                                      f"got {pose.shape}")
        if not np.all(np.isfinite(pose)):
            raise WeightTransferError("corr.pose: contains NaN or infinite values")
        trans = np.zeros(3) if trans is None else np.asarray(trans, dtype=np.float64).reshape(-1)
        if trans.shape != (3,) or not np.all(np.isfinite(trans)):
            raise WeightTransferError(f"corr.trans: expected 3 finite numbers, got {np.shape(trans)}")
    out["pose"], out["trans"] = pose, trans
    sc = _field(corr, "scale")
    sc = 1.0 if sc is None else float(np.asarray(sc, dtype=np.float64).reshape(-1)[0])
    if not np.isfinite(sc) or sc <= 0:
        raise WeightTransferError(f"corr.scale: expected a positive number, got {sc}")
    out["scale"] = sc
    Y = _field(corr, "registered_vertices")
    if Y is not None:
        Y = np.asarray(Y, dtype=np.float64)
        if Y.shape != (nT, 3) or not np.all(np.isfinite(Y)):
            raise WeightTransferError(f"corr.registered_vertices: expected finite ({nT}, 3), got {Y.shape}")
    out["registered"] = Y
    C = _field(corr, "C")
    if C is not None:
        C = np.asarray(C, dtype=np.float64)
        if C.ndim != 2 or not np.all(np.isfinite(C)):
            raise WeightTransferError(f"corr.C: expected a finite (kS, kT) matrix, got shape {C.shape}")
    out["C"] = C
    return out


# ----------------------------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------------------------
def _finalize(W, min_weight: float = 0.0, fallback: sp.csr_matrix | None = None) -> sp.csr_matrix:
    """Clip negatives (and values below ``min_weight``), renormalise rows; empty rows take ``fallback``."""
    if sp.issparse(W):
        W = sp.csr_matrix(W, dtype=np.float64, copy=True)
        W.data[W.data < max(min_weight, 0.0)] = 0.0  # negatives too
    else:
        W = np.where(np.asarray(W, dtype=np.float64) > max(min_weight, 0.0), W, 0.0)
        W = sp.csr_matrix(W)
    W.eliminate_zeros()
    s = np.asarray(W.sum(axis=1)).ravel()
    empty = s <= 0
    if np.any(empty):
        if fallback is None:
            raise WeightTransferError(f"weights: {int(empty.sum())} points end up with no weight")
        keep = sp.diags((~empty).astype(np.float64))
        W = sp.csr_matrix(keep @ W + sp.diags(empty.astype(np.float64)) @ fallback)
        s = np.asarray(W.sum(axis=1)).ravel()
    return sp.csr_matrix(sp.diags(1.0 / s) @ W)


def _bary_matrix(F: np.ndarray, tri: np.ndarray, bary: np.ndarray, nT: int) -> sp.csr_matrix:
    n = len(tri)
    return sp.csr_matrix((bary.ravel(), (np.repeat(np.arange(n), 3), F[tri].ravel())), shape=(n, nT))


def _closest_on_mesh(V: np.ndarray, F: np.ndarray, Q: np.ndarray):
    from .synth import closest_on_mesh

    return closest_on_mesh(V, F, Q)


def _template_tree(template) -> cKDTree:
    key = ("weights", "kdtree")
    tree = template._cache.get(key)
    if tree is None:
        tree = template._cache[key] = cKDTree(template.vertices)
    return tree


def _corr_bases(corr, nT: int, n: int):
    """The correspondence's own bases and C when it carries them (they may be computed lazily on access)."""
    try:
        bT = getattr(corr, "basis_template", None)
        bS = getattr(corr, "basis_target", None)
    except (ValueError, TypeError):  # e.g. a hand-made Correspondence without its shapes
        return None
    if bT is None or bS is None or bT.n_points != nT or bS.n_points != n:
        return None
    C = getattr(corr, "C", None)  # read after the bases: computing them may refit C
    if C is None:
        return None
    C = np.asarray(C, dtype=np.float64)
    if C.ndim != 2 or not np.all(np.isfinite(C)):
        raise WeightTransferError(f"corr.C: expected a finite (kS, kT) matrix, got shape {C.shape}")
    if C.shape[0] > bS.k or C.shape[1] > bT.k:
        raise WeightTransferError(f"corr.C: shape {C.shape} does not fit the bases ({bS.k} target, "
                                  f"{bT.k} template functions)")
    return bT, bS, C


def _bases(template, target, corr, c: dict, opts: dict, info: dict):
    """(basis_template, basis_target, C) with C mapping template coefficients to target coefficients."""
    bT = opts.get("basis_template")
    bS = opts.get("basis_target")
    if bT is None and bS is None:
        got = _corr_bases(corr, len(template.vertices), target.n_points)
        if got is not None:
            info["C_source"] = "corr"
            return got
    k = int(opts.get("k") or (max(c["C"].shape) if c["C"] is not None else DEFAULT_K))
    if bT is None:
        from .basis import template_basis

        bT = template_basis(template, k)
        info["basis_template"] = "computed"
    if bS is None:
        from .basis import compute_basis

        t0 = time.perf_counter()
        bS = compute_basis(target, k=k)
        info["basis_target"] = "computed"
        info["t_basis_target"] = time.perf_counter() - t0
    if bT.n_points != len(template.vertices):
        raise WeightTransferError(f"basis_template: {bT.n_points} points, the template has "
                                  f"{len(template.vertices)} vertices")
    if bS.n_points != target.n_points:
        raise WeightTransferError(f"basis_target: {bS.n_points} points, the target has {target.n_points}")
    info["C_source"] = "p2p"
    return bT, bS, bS.project(bT.evecs[c["p2p"]])  # point map -> functional map


def _eigen_block(bT, bS, C):
    kS = min(C.shape[0], int(bS.n_eigen))
    kT = min(C.shape[1], int(bT.n_eigen))
    return bS.evecs[:, :kS], C[:kS, :kT], bT, kT


def _map_functions(bT, bS, C, F_T: np.ndarray) -> np.ndarray:
    """Phi_S C Phi_T^+ F_T on the eigenfunction part of both bases."""
    PhiS, Ce, _, kT = _eigen_block(bT, bS, C)
    coef = bT.evecs[:, :kT].T @ (bT.mass[:, None] * F_T)
    return PhiS @ (Ce @ coef)


def _target_normals(target) -> tuple[np.ndarray, bool]:
    """Unit target normals and whether they are oriented."""
    from .geometry import vertex_normals

    if target.normals is not None and len(target.normals) == target.n_points:
        N = np.asarray(target.normals, dtype=np.float64)
        ln = np.linalg.norm(N, axis=1, keepdims=True)
        if np.all(np.isfinite(N)) and np.all(ln > 0):
            return N / ln, True
    if target.is_mesh:
        return vertex_normals(target.points, target.faces), True
    return _pca_normals(target.points), False


def _pca_normals(P: np.ndarray, k: int = 12) -> np.ndarray:
    from .geometry import estimate_point_normals

    k = min(k, len(P) - 1)
    _, nb = _query_self(P, k + 1)
    return estimate_point_normals(P, nb)


def _pair_ok(P, Nt, oriented: bool, Q, Nq, max_dist: float, cos_min: float) -> np.ndarray:
    d = np.linalg.norm(P - Q, axis=1)
    cos = np.sum(Nt * Nq, axis=1)
    if not oriented:
        cos = np.abs(cos)
    return (d <= max_dist) & (cos >= cos_min)


# ----------------------------------------------------------------------------------------------------------------
# shape alignment of the registered template
# ----------------------------------------------------------------------------------------------------------------
class AffineAlignment:
    """Per-bone affine deformation of a (posed) template surface towards target points, blended like LBS.

    A pose-only registration leaves the body-shape difference (height, girth, proportions — the generator's bodies
    are 1.37 to 2.24 m tall, the template 1.67 m) in the residual: every pair of a tall target would look
    unreliable, and closest-point pairing slides along the limbs. Each bone b gets an affine map
    ``x -> L_b (x - c_b) + t_b`` (``c_b``: the weighted centroid of its template vertices), and template vertex v
    moves to ``Y_v = sum_b w_vb (L_b (V_v - c_b) + t_b)``. :meth:`fit` solves for all bones at once from pairs
    (target point i <-> template surface point ``S_i``, barycentric rows ``S`` (n, n_vertices)) by iteratively
    reweighted least squares (Huber at ``huber * scale``), with a smoothness prior along the bone tree (a bone's
    map close to its parent's, ``reg`` points' worth at a lever arm of ``0.02 * scale`` — bones with few
    points, fingers, follow their hand) and a weak pull (``prior``) towards the identity, so that the remaining
    residual measures local disagreement rather than body shape.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, weights: sp.csr_matrix, parents: np.ndarray, *,
                 scale: float, reg: float = 10.0, prior: float = 0.1, huber: float = 0.01):
        V = np.asarray(vertices, dtype=np.float64)
        W = sp.csr_matrix(weights)
        nT, B = W.shape
        parents = np.asarray(parents, dtype=np.int64)
        coo = W.tocoo()
        r, b, w = coo.row, coo.col, coo.data
        mass = np.bincount(b, weights=w, minlength=B)
        cent = np.stack([np.bincount(b, weights=w * V[r, j], minlength=B) for j in range(3)], axis=1)
        # bones without vertices: centred on their parent's centroid (parents come first)
        for q in np.flatnonzero(mass <= 0):
            cent[q] = cent[parents[q]] if parents[q] >= 0 else V.mean(0)
        has = mass > 0
        cent[has] /= mass[has, None]
        H = np.concatenate([V[r] - cent[b], np.ones((len(r), 1))], axis=1)
        self.X = sp.csr_matrix(((w[:, None] * H).ravel(),
                                (np.repeat(r, 4), (4 * b[:, None] + np.arange(4)).ravel())), shape=(nT, 4 * B))
        self.T0 = np.zeros((4 * B, 3))
        for q in range(B):  # identity: L = I, t = c
            self.T0[4 * q:4 * q + 3] = np.eye(3)
            self.T0[4 * q + 3] = cent[q]
        lever = 0.02 * float(scale)
        rs = np.tile([lever] * 3 + [1.0], B)  # row scales: L rows act on lever arms, t rows in metres
        # smoothness along the bone tree: bone b's map equals its parent's, A_b(x) = A_p(x), i.e.
        # L_b = L_p and t_b = t_p + L_p (c_b - c_p)
        rows, cols, vals = [], [], []
        child = np.flatnonzero(parents >= 0)
        for e, q in enumerate(child):
            p_ = parents[q]
            base = 4 * e
            for j in range(4):
                rows += [base + j, base + j]
                cols += [4 * q + j, 4 * p_ + j]
                vals += [rs[j], -rs[j]]
            dc = cent[q] - cent[p_]
            rows += [base + 3] * 3
            cols += [4 * p_ + j for j in range(3)]
            vals += (-dc).tolist()
        D = sp.csr_matrix((vals, (rows, cols)), shape=(4 * len(child), 4 * B))
        self.R = float(reg) * (D.T @ D).toarray() + np.diag(float(prior) * rs ** 2)
        self.tau = float(huber) * float(scale)
        self.V, self.F, self.B = V, np.asarray(faces, np.int64), B
        self.theta = self.T0.copy()

    def fit(self, S: sp.csr_matrix, P: np.ndarray, iters: int = 4, max_pairs: int = 8000,
            seed: int = 0) -> "AffineAlignment":
        """Fit to pairs (rows of ``S`` <-> ``P``); at most ``max_pairs`` of them (a fixed random subset)."""
        if S.shape[0] > max_pairs:
            sel = np.sort(np.random.default_rng(seed).choice(S.shape[0], int(max_pairs), replace=False))
            S, P = S[sel], P[sel]
        X = sp.csr_matrix(S @ self.X)
        rho = np.ones(X.shape[0])
        theta = self.T0
        for _ in range(int(iters)):
            Xr = sp.diags(rho) @ X
            A = (X.T @ Xr).toarray() + self.R
            theta = np.linalg.solve(A, Xr.T @ P + self.R @ self.T0)
            res = np.linalg.norm(X @ theta - P, axis=1)
            rho = np.where(res <= self.tau, 1.0, self.tau / np.maximum(res, 1e-300))
        self.theta = theta
        return self

    def vertices(self) -> np.ndarray:
        """The deformed template vertices (n_vertices, 3)."""
        return np.asarray(self.X @ self.theta)

    def scale_range(self) -> list[float]:
        L = np.swapaxes(self.theta.reshape(self.B, 4, 3)[:, :3, :], 1, 2)
        sv = np.linalg.svd(L, compute_uv=False)
        return [float(sv.min()), float(sv.max())]


# ----------------------------------------------------------------------------------------------------------------
# inpainting
# ----------------------------------------------------------------------------------------------------------------
def _knn_laplacian(points: np.ndarray, k: int = 10, normals: np.ndarray | None = None):
    """Fast symmetric heat-kernel k-NN graph Laplacian (L = D - K, lumped mass = degree x spacing^2).

    With oriented ``normals``, an edge is weighted by the normals' agreement ``max(n_i . n_j, 0)``: surfaces
    that touch (a hand on a thigh) face each other and are not linked, so inpainting does not leak across them.
    """
    n = len(points)
    k = int(min(k, n - 1))
    d, nb = _query_self(points, k + 1)
    d, nb = d[:, 1:], nb[:, 1:]
    h = float(np.median(d[:, -1])) or 1.0
    w = np.exp(-(d / h) ** 2)
    if normals is not None:
        w = w * np.clip(np.einsum("nd,nkd->nk", normals, normals[nb]), 0.0, 1.0)
    K = sp.csr_matrix((w.ravel(), (np.repeat(np.arange(n), k), nb.ravel())), shape=(n, n))
    K = K.maximum(K.T).tocsr()
    K.eliminate_zeros()
    deg = np.asarray(K.sum(axis=1)).ravel()
    L = (sp.diags(deg) - K).tocsr()
    return L, np.maximum(deg, 1e-3) * h * h


def _laplacian(points: np.ndarray, faces: np.ndarray | None, kind: str = "robust",
               normals: np.ndarray | None = None):
    import robust_laplacian as rl

    if faces is None or not len(faces):
        if kind == "knn" or (kind == "auto" and len(points) > CLOUD_ROBUST_MAX):
            return _knn_laplacian(points, normals=normals)
    if faces is not None and len(faces):
        L, M = rl.mesh_laplacian(np.ascontiguousarray(points, dtype=np.float64),
                                 np.ascontiguousarray(faces, dtype=np.int64))
    else:
        nn = int(min(30, len(points) - 1))
        L, M = rl.point_cloud_laplacian(np.ascontiguousarray(points, dtype=np.float64), n_neighbors=nn)
    return sp.csr_matrix(L), np.asarray(M.diagonal(), dtype=np.float64)


def _patch(points: np.ndarray, faces: np.ndarray | None, unknown: np.ndarray, rings: int):
    """Points (indices) and faces of a band of ``rings`` neighbourhood rings around the unknown points."""
    n = len(points)
    mask = unknown.copy()
    if faces is not None and len(faces):
        i = faces[:, [0, 1, 2, 1, 2, 0]].ravel()
        j = faces[:, [1, 2, 0, 0, 1, 2]].ravel()
        A = sp.csr_matrix((np.ones(len(i), np.float32), (i, j)), shape=(n, n))
        for _ in range(rings):
            mask |= (A @ mask.astype(np.float32)) > 0
        fmask = np.all(mask[faces], axis=1)
        sub_f = faces[fmask]
        used = np.zeros(n, bool)
        used[sub_f.ravel()] = True
        idx = np.flatnonzero(used)
        remap = np.full(n, -1, np.int64)
        remap[idx] = np.arange(len(idx))
        return idx, remap[sub_f]
    tree = cKDTree(points)
    k = int(min(10, n - 1))
    front = np.flatnonzero(mask)
    for _ in range(rings + 1):  # point-cloud Laplacian neighbourhoods are wider than one k-NN ring
        if len(front) == 0:
            break
        _, nb = tree.query(points[front], k=k + 1, workers=-1)
        hit = np.zeros(n, bool)
        hit[nb.ravel()] = True  # (the sorted distinct neighbours, without a sort)
        new = np.flatnonzero(hit & ~mask)
        mask[new] = True
        front = new
    return np.flatnonzero(mask), None


def inpaint_weights(points: np.ndarray, faces: np.ndarray | None, W0, known: np.ndarray, *, rings: int = 3,
                    laplacian_weight: float = 0.0, full_fraction: float = 0.5,
                    cloud_laplacian: str = "auto", normals: np.ndarray | None = None,
                    max_biharmonic: int = 15000) -> tuple[np.ndarray, dict]:
    """Fill the rows of ``W0`` (n, B) where ``known`` is False by squared-Laplacian inpainting on the shape.

    Minimises ``tr(W^T Q W)``, ``Q = L M^-1 L + laplacian_weight * L`` (robust-laplacian, positive
    semi-definite; ``faces`` None or empty = point cloud) with the known rows fixed. The system is assembled on
    a band of ``rings`` neighbourhood rings around the unknown points (the whole shape when the band exceeds
    ``full_fraction`` of it). Unknown regions not connected to any known point keep their ``W0`` rows. More than
    ``max_biharmonic`` unknown points (a map that failed over a large region) are filled harmonically (``Q = L``),
    whose factorisation is ~10x cheaper. ``normals`` (oriented) weight the k-NN graph Laplacian of clouds.
    Returns the dense (n, B) result (unclipped; rows sum to 1 when the known rows do) and diagnostics.
    """
    P = np.asarray(points, dtype=np.float64)
    n = len(P)
    known = np.asarray(known, dtype=bool)
    if known.shape != (n,):
        raise WeightTransferError(f"inpaint: known mask has shape {known.shape}, expected ({n},)")
    Wd = W0.toarray() if sp.issparse(W0) else np.array(W0, dtype=np.float64)
    if Wd.shape[0] != n:
        raise WeightTransferError(f"inpaint: weights have {Wd.shape[0]} rows, the shape {n} points")
    unknown = ~known
    info: dict = {"n_unknown": int(unknown.sum())}
    if not unknown.any():
        return Wd, info
    if not known.any():
        info["note"] = "no known point: nothing to inpaint from"
        return Wd, info
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3) if faces is not None and np.size(faces) else None
    t0 = time.perf_counter()
    idx, subF = _patch(P, F, unknown, rings)
    if len(idx) > full_fraction * n:
        idx, subF = np.arange(n), F
    info["n_patch"] = int(len(idx))
    L, m = _laplacian(P[idx], subF, cloud_laplacian, None if normals is None else normals[idx])
    info["t_laplacian"] = time.perf_counter() - t0
    m = np.maximum(m, 1e-12 * max(float(m.max()), 1e-300))
    u_loc = unknown[idx]
    k_loc = ~u_loc
    # unknown components not connected to a known point keep W0
    Lu0 = L[u_loc]
    Luu = Lu0[:, u_loc]
    ncomp, lab = connected_components(Luu, directed=False)
    touches = np.zeros(ncomp, bool)
    Luk = Lu0[:, k_loc]
    touches[np.unique(lab[np.diff(Luk.indptr) > 0])] = True
    free = touches[lab]
    if not free.all():
        info["unconstrained_points"] = int((~free).sum())
        k_loc = k_loc.copy()
        k_loc[np.flatnonzero(u_loc)[~free]] = True
        u_loc = ~k_loc
    if not u_loc.any():
        return Wd, info
    # only the unknown rows of Q are needed: rows of a sparse product are computed independently (the same values
    # as those rows of the whole product, several times fewer of them)
    Lu = L[u_loc]
    if int(u_loc.sum()) <= max_biharmonic:
        Qu = (Lu @ sp.diags(1.0 / m) @ L).tocsr()
    else:  # very large holes (a failed map): harmonic fill, ~10x sparser factorisation
        Qu = Lu.tocsr()
        info["harmonic"] = True
    if laplacian_weight:
        Qu = Qu + float(laplacian_weight) * Lu
    Quu = Qu[:, u_loc].tocsc()
    Quk = Qu[:, k_loc]
    Wk = Wd[idx[k_loc]]
    if Quk.nnz:
        used = np.zeros(Quk.shape[1], bool)
        used[Quk.indices] = True
        cols = np.flatnonzero(np.any(Wk[used] != 0, axis=0))
    else:
        cols = np.zeros(0, np.int64)
    out = Wd.copy()
    ui = idx[u_loc]
    out[ui] = 0.0
    t1 = time.perf_counter()
    if len(cols):
        rhs = -(Quk @ Wk[:, cols])
        lu = spla.splu(Quu, permc_spec="COLAMD")
        X = lu.solve(np.asfortranarray(rhs))
        out[np.ix_(ui, cols)] = X
    info["t_solve"] = time.perf_counter() - t1
    info["n_bones_solved"] = int(len(cols))
    return out, info


# ----------------------------------------------------------------------------------------------------------------
# the methods
# ----------------------------------------------------------------------------------------------------------------
def _surface_pairs(V, F, S, P, Nt, oriented, max_dist, cos_min):
    """Which target points agree with their template surface point (distance and normal thresholds)."""
    from .geometry import vertex_normals

    Q = S @ V
    N = S @ vertex_normals(V, F)
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    d = np.linalg.norm(P - Q, axis=1)
    return _pair_ok(P, Nt, oriented, Q, N, max_dist, cos_min), d


def _refined(template, target, corr, c, W_T, F, opts, info, accept_distance, accept_angle, rest_points):
    V = template.vertices
    P = target.points
    n = len(P)
    nT = len(V)
    # 1. embedding on the template's rest surface
    if c["tri"] is not None:
        tri, bary = c["tri"], c["bary"]
        info["embedding"] = "corr"
    else:
        bT, bS, C = _bases(template, target, corr, c, opts, info)
        # coordinate residual functions: with them the template's augmented basis reproduces its xyz exactly,
        # so Phi_Sa C_aug Phi_Ta^+ X_T with C_aug from the point map is the projection of X_T[p2p] on Phi_Sa
        bSa = bS.with_coordinates(P)
        Xs = bSa.reconstruct(bSa.project(V[c["p2p"]]))
        if len(F) == 0:  # point template: nearest vertex, no surface
            nearest = _template_tree(template).query(Xs, workers=-1)[1]
            info["embedding"] = "coordinate-residual map (nearest vertex)"
            return _finalize(sp.csr_matrix(W_T[nearest]))
        _, tri, bary = _closest_on_mesh(V, F, Xs)
        info["embedding"] = "coordinate-residual map"
    S = _bary_matrix(F, tri, bary, nT)
    diag = float(np.linalg.norm(P.max(0) - P.min(0)))
    max_dist = float(accept_distance) * diag
    cos_min = float(np.cos(np.radians(accept_angle)))
    Nt, oriented = _target_normals(target)
    Nt_oriented = Nt if oriented else None  # for the inpainting graph of point clouds
    on = opts.get("oriented_normals")
    if on is None:
        # point-cloud normals are oriented by a propagation heuristic that flips whole patches (measured: ~2% of
        # a generated cloud, on the head and toes); compare them up to sign
        oriented = oriented and target.is_mesh
    else:
        oriented = oriented and bool(on)
    align = opts.get("align", "affine")
    if align not in ("affine", "pose"):
        raise WeightTransferError(f"align: expected 'affine' or 'pose', got {align!r}")
    reembed = int(opts.get("reembed", 1))
    # 2. rejection against the registered template (posed by corr.pose / corr.trans), shape-aligned per bone
    accepted = np.ones(n, bool)
    min_conf = float(opts.get("min_confidence", 0.05))
    low = np.zeros(n, bool)
    if c["confidence"] is not None and min_conf > 0:
        # relative to the median: the confidence's scale depends on how the correspondence was made
        low = c["confidence"] < min_conf * float(np.median(c["confidence"]))
    if c["pose"] is not None:
        t0 = time.perf_counter()
        Y = c["registered"] if c["registered"] is not None else \
            c["scale"] * np.asarray(template.pose(c["pose"], c["trans"]), dtype=np.float64)
        al = None
        if align == "affine":
            al = AffineAlignment(Y, F, W_T, template.parents, scale=diag)
            Y = al.fit(S[~low] if (~low).sum() > 100 else S, P[~low] if (~low).sum() > 100 else P).vertices()
        ok, d = _surface_pairs(Y, F, S, P, Nt, oriented, max_dist, cos_min)
        info["residual_median"] = float(np.median(d))
        info["rejected_distance_normal"] = int(n - ok.sum())
        info["rejected_confidence"] = int(np.sum(low & ok))
        accepted = ok & ~low
        # repair: a point whose pair is far (or of low confidence) gets a second chance with the closest point of
        # the aligned registered template (Abdrashitov et al.'s pairing), accepted if that pair passes the same
        # tests. Pairs that are close but disagree in normal are not re-paired: that is a contact or a bad normal
        # estimate, where the closest point is the touching part's.
        repaired = 0
        far = (d > max_dist) | low
        for it in range(reembed):
            rej = np.flatnonzero(~accepted & far)
            if len(rej) == 0:
                break
            _, tri_r, bary_r = _closest_on_mesh(Y, F, P[rej])
            S_r = _bary_matrix(F, tri_r, bary_r, nT)
            ok_r, _ = _surface_pairs(Y, F, S_r, P[rej], Nt[rej], oriented, max_dist, cos_min)
            fix = rej[ok_r]
            tri = tri.copy()
            bary = bary.copy()
            tri[fix], bary[fix] = tri_r[ok_r], bary_r[ok_r]
            accepted[fix] = True
            repaired += len(fix)
            S = _bary_matrix(F, tri, bary, nT)
            if it + 1 < reembed and al is not None and len(fix):  # refit on the accepted pairs, re-test
                Y = al.fit(S[accepted], P[accepted]).vertices()
                ok, d = _surface_pairs(Y, F, S, P, Nt, oriented, max_dist, cos_min)
                accepted &= ok
                far = (d > max_dist) | (low & ~accepted)
        info["repaired"] = repaired
        if al is not None:
            info["align_scale_range"] = al.scale_range()
        info["t_align"] = time.perf_counter() - t0
    else:
        accepted &= ~low
        info["rejected_confidence"] = int(low.sum())
        info["note_rejection"] = "corr has no pose: no distance/normal rejection"
    W0 = sp.csr_matrix(S @ W_T)
    info["template_tri"], info["template_bary"] = tri, bary
    # second pass in the shared rest pose (rest_points = the target un-posed into the template's rest pose)
    if rest_points is not None:
        from .geometry import vertex_normals

        R = rest_points
        Vr = V
        if align == "affine":
            Vr = AffineAlignment(V, F, W_T, template.parents, scale=diag).fit(S[accepted] if accepted.any() else S,
                                                            R[accepted] if accepted.any() else R).vertices()
        _, tri2, bary2 = _closest_on_mesh(Vr, F, R)
        S2 = _bary_matrix(F, tri2, bary2, nT)
        if target.is_mesh:
            Nr, ro = vertex_normals(R, target.faces), True
        else:
            Nr, ro = _pca_normals(R), False
        ok2, _ = _surface_pairs(Vr, F, S2, R, Nr, ro, max_dist, cos_min)
        mode = opts.get("rest_mode", "replace")
        if mode not in ("replace", "fill"):
            raise WeightTransferError(f"rest_mode: expected 'replace' or 'fill', got {mode!r}")
        use2 = ok2 if mode == "replace" else (ok2 & ~accepted)
        W2 = sp.csr_matrix(S2 @ W_T)
        W0 = sp.csr_matrix(sp.diags(use2.astype(np.float64)) @ W2 + sp.diags((~use2).astype(np.float64)) @ W0)
        info["rest_pass_used"] = int(use2.sum())
        accepted = accepted | ok2
    info["rejected"] = int(n - accepted.sum())
    info["accepted"] = accepted
    # 3. inpaint the rejected points
    if opts.get("inpaint", True) and not accepted.all():
        t0 = time.perf_counter()
        Wd, inf = inpaint_weights(P, target.faces if target.is_mesh else None, W0, accepted,
                                  rings=int(opts.get("inpaint_rings") or (2 if target.is_mesh else 1)),
                                  laplacian_weight=float(opts.get("laplacian_weight", 0.0)),
                                  cloud_laplacian=opts.get("cloud_laplacian", "auto"),
                                  normals=None if target.is_mesh else Nt_oriented)
        info["inpaint"] = inf
        info["t_inpaint"] = time.perf_counter() - t0
        rows = np.flatnonzero(~accepted)
        fixed = _finalize(Wd[rows], float(opts.get("min_weight", MIN_WEIGHT)), fallback=W0[rows])
        scatter = sp.csr_matrix((np.ones(len(rows)), (rows, np.arange(len(rows)))), shape=(n, len(rows)))
        W0 = sp.csr_matrix(sp.diags(accepted.astype(np.float64)) @ W0 + scatter @ fixed)
    return _finalize(W0)


def transfer_weights(template, target, corr, method: str = "refined", *, max_influences: int | None = None,
                     accept_distance: float = 0.05, accept_angle: float = 30.0,
                     rest_points: np.ndarray | None = None, **opts):
    """Skinning weights (n_target, B) CSR of ``target`` from ``template`` through ``corr``.

    Parameters
    ----------
    template : :class:`~o3dskin.template.Template`.
    target : a cleaned :class:`~o3dskin.geometry.Shape` (points, faces — empty for clouds — and normals).
    corr : :class:`~o3dskin.correspondence.Correspondence` (uses ``p2p``, ``C``, ``template_tri``/``template_bary``,
        ``confidence``, ``pose``/``trans`` and, when present, ``basis_template``/``basis_target``).
    method : one of :data:`METHODS` (see the module docstring).
    max_influences : keep at most this many bones per point (renormalised); None keeps all.
    accept_distance, accept_angle : ``refined`` rejection thresholds — distance relative to the target's
        bounding-box diagonal, normal angle in degrees (Abdrashitov et al. 2023: 0.05 and 30).
    rest_points : (n, 3) the target in the template's rest pose (issue 5) for ``refined``'s second pass.

    Options (``**opts``):

    * all methods: ``return_info=True`` returns ``(W, info)`` (timings, counts, the refined method's ``accepted``
      mask and final ``template_tri`` / ``template_bary``); ``min_weight`` (1e-4) drops tiny values of computed
      (functional, inpainted) rows;
    * spectral methods: ``raw=True`` (functional methods: return the dense raw ``Phi_S C Phi_T^+ W_T``), ``k``
      (eigenfunctions when bases are computed here; default the size of ``corr.C``, else 50),
      ``basis_template`` / ``basis_target`` (:class:`~o3dskin.basis.SpectralBasis` to use; C is then rebuilt
      from ``p2p``);
    * refined: ``align`` ("affine" default, or "pose": the posed template as is), ``reembed`` (repair rounds,
      1), ``min_confidence`` (0.05, relative to the median), ``oriented_normals`` (None: meshes yes, clouds
      no), ``rest_mode`` ("replace" / "fill"), ``inpaint`` (True), ``inpaint_rings`` (band width; 2 for meshes,
      1 for clouds), ``laplacian_weight`` (adds ``w L`` to ``Q``, 0), ``cloud_laplacian`` ("auto", "robust",
      "knn").
    """
    from .basis import _blas_single_thread

    with _blas_single_thread():  # small dense solves: multi-threaded BLAS only spins on a busy machine
        return _transfer(template, target, corr, method, max_influences, accept_distance, accept_angle,
                         rest_points, opts)


def _transfer(template, target, corr, method, max_influences, accept_distance, accept_angle, rest_points, opts):
    t_start = time.perf_counter()
    unknown = set(opts) - _KNOWN_OPTS
    if unknown:
        raise WeightTransferError(f"transfer_weights: unknown option(s) {sorted(unknown)}; known: "
                                  f"{', '.join(sorted(_KNOWN_OPTS))}")
    if method not in METHODS:
        raise WeightTransferError(f"unknown weight-transfer method {method!r}; choose one of {', '.join(METHODS)}")
    if max_influences is not None:
        if isinstance(max_influences, bool) or not isinstance(max_influences, (int, np.integer)) or max_influences < 1:
            raise WeightTransferError(f"max_influences: expected a positive integer or None, got {max_influences!r}")
    if not (np.isfinite(accept_distance) and accept_distance > 0):
        raise WeightTransferError(f"accept_distance: expected a positive fraction of the bounding-box diagonal, "
                                  f"got {accept_distance!r}")
    if not (np.isfinite(accept_angle) and 0 < accept_angle <= 180):
        raise WeightTransferError(f"accept_angle: expected degrees in (0, 180], got {accept_angle!r}")
    V, F, W_T = _check_template(template)
    P = _check_target(target)
    n = len(P)
    B = W_T.shape[1]
    c = _check_corr(corr, n, len(V), len(F), B)
    if rest_points is not None:
        rest_points = np.asarray(rest_points, dtype=np.float64)
        if rest_points.shape != (n, 3):
            raise WeightTransferError(f"rest_points: expected shape ({n}, 3), got {rest_points.shape}")
        if not np.all(np.isfinite(rest_points)):
            raise WeightTransferError("rest_points: contain NaN or infinite values")
    info: dict = {"method": method}
    raw = bool(opts.get("raw", False))
    min_w = float(opts.get("min_weight", MIN_WEIGHT))
    fallback = sp.csr_matrix(W_T[c["p2p"]])

    if method == "p2p":
        W = sp.csr_matrix(W_T[c["p2p"]])
    elif method in ("functional", "functional-raw"):
        bT, bS, C = _bases(template, target, corr, c, opts, info)
        Wraw = _map_functions(bT, bS, C, W_T.toarray())
        info["raw_min"], info["raw_max"] = float(Wraw.min()), float(Wraw.max())
        if raw:
            info["t_total"] = time.perf_counter() - t_start
            return (Wraw, info) if opts.get("return_info") else Wraw
        W = _finalize(Wraw, min_w, fallback=fallback)
    elif method == "coordinate":
        bT, bS, C = _bases(template, target, corr, c, opts, info)
        Xs = _map_functions(bT, bS, C, V)
        nearest = _template_tree(template).query(Xs, workers=-1)[1]
        W = sp.csr_matrix(W_T[nearest])
        info["mapped_points"] = Xs
    else:
        W = _refined(template, target, corr, c, W_T, F, opts, info, accept_distance, accept_angle, rest_points)
    W = _finalize(W, 0.0, fallback=fallback)
    if max_influences is not None:
        W = prune_weights(W, int(max_influences))
    info["t_total"] = time.perf_counter() - t_start
    return (W, info) if opts.get("return_info") else W


# ----------------------------------------------------------------------------------------------------------------
# evaluation
# ----------------------------------------------------------------------------------------------------------------
def weight_errors(W_pred, W_gt) -> dict:
    """Table-1 style errors of predicted vs true weights (both (n, B), dense or sparse).

    ``mse_per_bone`` (B,): mean over points of (w_pred - w_gt)^2 for each bone (x100 in the tables);
    ``mse_mean`` / ``mse_max`` over bones; ``l1``: mean over points of sum_b |w_pred - w_gt|;
    ``argmax_acc``: fraction of points whose dominant bone is right.
    """
    A = W_pred.toarray() if sp.issparse(W_pred) else np.asarray(W_pred, dtype=np.float64)
    G = W_gt.toarray() if sp.issparse(W_gt) else np.asarray(W_gt, dtype=np.float64)
    if A.shape != G.shape:
        raise WeightTransferError(f"weight_errors: predicted {A.shape} vs true {G.shape}")
    D = A - G
    mse = np.mean(D ** 2, axis=0)
    return {"mse_per_bone": mse, "mse_mean": float(mse.mean()), "mse_max": float(mse.max()),
            "l1": float(np.abs(D).sum(1).mean()),
            "argmax_acc": float(np.mean(A.argmax(1) == G.argmax(1)))}
