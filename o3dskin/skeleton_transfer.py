"""Skeleton transfer: template joints regressed from its surface, carried to a target through a correspondence.

* :func:`joint_regressor` writes every template joint as an affine combination of the *ring* of vertices around
  it (weight > ``threshold`` for both the joint's bone and its parent). Among all such combinations that
  reproduce the joint, it takes the one closest to the uniform average (min ``||r - 1/m||^2``: smooth, mostly
  positive, noise is averaged rather than amplified) that is also **exact under linear blend skinning**: the
  regressed point of an LBS-posed template is the posed joint, in any pose. With ``m_b = sum_i r_i w_ib (v_i -
  j)`` and ``s_b = sum_i r_i w_ib``, LBS gives ``sum_i r_i v'_i = sum_b s_b A_b[j] + sum_b R_b m_b``; only the
  joint's own bone and its parent carry ``j`` to the posed joint, so the constraints are ``m_b = 0`` for every
  bone touching the ring and ``s_b = 0`` for the others (plus ``sum r = 1``). For the embedded MakeHuman body it
  is also fitted (least squares, SMPL-style) to MakeHuman's own joints over 60 random body shapes of its shape
  model, so joints follow that placement on other bodies (knees: 29 -> <1 mm mean). A linear-equality
  least-squares problem per joint, solved once in closed form, cached on the template (and on disk).
* :func:`transfer_skeleton` carries the joints to a target: ``"functional"`` is the seed's ``J = R_hat C
  Phi_S^+ X_S`` — ``C`` the functional map induced by the template -> target point map, the target basis with
  its coordinate functions (exact), ``R_hat = R Phi_T`` in a template function space made of eigenfunctions and
  the skinning span (exact for LBS-posed copies), fitted with the template's coverage by the target as weights
  (holes do not pull), plus the residual detail clipped at 5 mm; ``"p2p"`` applies the regressor to target
  points through the inverted point-to-point map (the baseline). Joints are then checked to lie inside the
  target (a local test against the outward normals of the nearest points, which works with holes; for meshes
  confirmed by Open3D ``RaycastingScene`` occupancy) and, when outside, moved to the centre of the local
  cross-section.
* :func:`surface_markers` gives the rest-pose solver (:mod:`o3dskin.restpose`) centroids of groups of target
  points with their LBS model on the template: they fix the rotations joints cannot (the head, twists).

Bones without any skinning weight (e.g. game_engine's floor ``Root``) are placement handles: their joint is
carried rigidly with the torso (Kabsch rotation of the torso joints) from their nearest skinned relative.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .fitting import core_joints, kabsch
from .template import Template

__all__ = ["joint_regressor", "functional_regressor", "transfer_skeleton", "inverse_point_map", "inside_target",
           "coverage", "surface_markers", "skinned_bones", "makehuman_shape_examples", "RegressorInfo",
           "SkeletonTransferError"]


class SkeletonTransferError(ValueError):
    """Bad input to the skeleton transfer (shapes, NaN, incompatible correspondence)."""


# ----------------------------------------------------------------------------------------------------------------
# the regressor
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class RegressorInfo:
    """Per-joint diagnostics of :func:`joint_regressor`."""

    support_sizes: np.ndarray  # (B,) vertices used per joint
    kind: list                 # per joint: "ring", "bone" or "nearest" (which fallback was used)
    lbs_exact: np.ndarray      # (B,) bool: exact for LBS-posed copies of the template
    norm: np.ndarray           # (B,) ||r||_2: a joint's noise is ||r|| x the points' (a plain average: 1/sqrt(m))
    ring_radius: np.ndarray    # (B,) median distance of the ring vertices to the joint (m)
    n_shapes: int              # number of shape examples fitted


def skinned_bones(template: Template) -> np.ndarray:
    """(B,) bool: bones that carry some skinning weight (the others are placement handles)."""
    return np.asarray(template.weights.sum(axis=0)).ravel() > 1e-9


def _constrained_lsq(E: np.ndarray, f: np.ndarray, u: np.ndarray, A: np.ndarray | None, alpha: float):
    """min ||r - u||^2 + (alpha / m) ||A r - b||^2 ... in the form ``min r^T H r / 2 - g^T r`` s.t. ``E r = f``.

    ``H = I + (alpha / m) A^T A`` is inverted with Woodbury (A has few rows), the small Schur system by least
    squares (E may be rank-deficient), then one refinement step for exactness. Returns (r, max |E r - f|).
    ``A`` holds the stacked example displacements with their targets in the last column.
    """
    m = E.shape[1]
    if A is not None and len(A):
        As, b = A[:, :-1], A[:, -1]
        c = alpha / m
        K = sla.cho_factor(np.eye(len(As)) / c + As @ As.T)

        def Hinv(X):
            return X - As.T @ sla.cho_solve(K, As @ X)

        g = u + c * (As.T @ b)
    else:
        def Hinv(X):
            return X

        g = u
    HiE = Hinv(E.T)                      # (m, c)
    S = E @ HiE
    Hg = Hinv(g)
    y = np.linalg.lstsq(S, E @ Hg - f, rcond=1e-12)[0]
    r = Hg - HiE @ y
    for _ in range(2):                   # refinement: exact constraints to round-off
        r = r + HiE @ np.linalg.lstsq(S, f - E @ r, rcond=1e-12)[0]
    return r, float(np.max(np.abs(E @ r - f)))


def _solve_support(V: np.ndarray, Wsup: np.ndarray, bones: np.ndarray, j: np.ndarray, allowed: set,
                   lbs_exact: bool, examples: list, alpha: float) -> tuple[np.ndarray, bool]:
    """Weights r over one joint's support: min ||r - u||^2 + alpha/m sum_s ||D_s r - e_s||^2 subject to the affine
    (and, when feasible, LBS) constraints. Returns (r, LBS constraints used)."""
    m = len(V)
    D = V - j
    rho = np.sqrt(np.mean(np.sum(D ** 2, 1))) or 1.0
    D = D / rho
    u = np.full(m, 1.0 / m)
    A = None
    if examples:
        A = np.hstack([np.vstack([dv.T for dv, _ in examples]),
                       np.concatenate([dj for _, dj in examples])[:, None]])   # (3S, m + 1)
    affine = np.vstack([np.ones(m), D.T])
    f_aff = np.array([1.0, 0.0, 0.0, 0.0])
    if lbs_exact:
        rows = [np.ones(m)]
        for c, b in enumerate(bones):
            w = Wsup[:, c]
            if not np.any(w > 0):
                continue
            rows += [w * D[:, 0], w * D[:, 1], w * D[:, 2]]
            if b not in allowed:
                rows.append(w)
        E = np.vstack(rows)
        f = np.zeros(len(E))
        f[0] = 1.0
        nrm = np.linalg.norm(E, axis=1)
        keep = nrm > 1e-9 * nrm.max()       # bones that barely touch the support add no real constraint
        E, f = E[keep] / nrm[keep, None], f[keep] / nrm[keep]
        if len(E) < m:
            r, err = _constrained_lsq(E, f, u, A, alpha)
            if err < 1e-8 and np.max(np.abs(affine @ r - f_aff)) < 1e-9:
                return r, True
    r, _ = _constrained_lsq(affine, f_aff, u, A, alpha)
    return r, False


def _makehuman_rig(template: Template) -> str | None:
    """The rig name when ``template`` is the embedded MakeHuman body (any macro shape), else None."""
    from .template import RIG_NAMES, MakeHumanModel

    name = str(template.name)
    if not name.startswith("makehuman/"):
        return None
    rig = name.split("/", 1)[1].split("(", 1)[0]
    if rig not in RIG_NAMES:
        return None
    try:
        model = MakeHumanModel(rig)
    except (FileNotFoundError, ValueError):
        return None
    if model.n != template.n_vertices or list(model.names) != list(template.bone_names) or \
            not np.array_equal(model.faces, template.faces):
        return None
    return rig


def makehuman_shape_examples(template: Template, n: int = 60, seed: int = 12345) -> list | None:
    """Rest shapes (vertices, joints) of random MakeHuman bodies, when ``template`` is the embedded MakeHuman body
    (any macro shape, any of its rigs); None otherwise. Used to make the joint regressor follow MakeHuman's own joint
    placement across body shapes (knees, spine), as SMPL's regressor is fitted over many bodies."""
    from .synth import sample_shape
    from .template import MakeHumanModel

    rig = _makehuman_rig(template)
    if rig is None:
        return None
    model = MakeHumanModel(rig)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(int(n)):
        pts = model.shape_points(**sample_shape(rng, spread=1.0))
        skel = model.skeleton_for(pts)
        out.append((pts[: model.n], skel.heads))
    return out


def joint_regressor(template: Template, threshold: float = 0.1, *, lbs_exact: bool = True,
                    shape_examples="auto", grow: float | None = None, alpha: float = 1e6,
                    return_info: bool = False):
    """Joint regressor ``R`` (B, n_template) CSR: ``R @ template.vertices == template.joints``, rows sum to 1.

    Each joint's support is its ring (vertices with weight > ``threshold`` for both its bone and its parent); with
    fewer than 8 such vertices, the bone's own vertices (weight > ``threshold``); then the 12 nearest vertices.
    Among the affine combinations reproducing the joint it takes the closest to the uniform average
    (``min ||r - 1/m||^2``), with, when feasible, the constraints that make it exact for LBS-posed copies of the
    template (``lbs_exact``; see the module docstring).

    ``shape_examples``: rest shapes ``[(vertices (n, 3), joints (B, 3)), ...]`` of other bodies with the template's
    topology; the regressor then also fits them in least squares (weight ``alpha``) so joints follow the template's
    own joint placement across body shapes. ``"auto"`` uses the MakeHuman shape model for the embedded template
    (:func:`makehuman_shape_examples`), nothing otherwise. ``grow``: the support is extended to the bone's and
    parent's vertices within ``grow`` x the ring radius (default 2.5 with shape examples, 0 without).
    Solved once in closed form and cached on ``template._cache``; ``return_info=True`` also returns a
    :class:`RegressorInfo`.
    """
    if not isinstance(template, Template):
        raise SkeletonTransferError(f"joint_regressor: expected an o3dskin Template, got {type(template).__name__}")
    threshold = float(threshold)
    if not (0.0 <= threshold < 1.0):
        raise SkeletonTransferError(f"joint_regressor: threshold must be in [0, 1), got {threshold}")
    auto = isinstance(shape_examples, str)
    if auto and shape_examples != "auto":
        raise SkeletonTransferError(f"joint_regressor: shape_examples must be 'auto', None or a list of "
                                    f"(vertices, joints), got {shape_examples!r}")
    key = ("joint_regressor", threshold, bool(lbs_exact), "auto" if auto else id(shape_examples), grow, float(alpha))
    if key not in template._cache:
        mh = auto and _makehuman_rig(template) is not None
        disk = _disk_key(template, key) if mh else None
        hit = _disk_load(disk, template) if disk else None
        if hit is None:
            ex = (makehuman_shape_examples(template) if mh else None) if auto else shape_examples
            from .basis import _blas_single_thread

            with _blas_single_thread():
                hit = _build_regressor(template, threshold, lbs_exact, _check_examples(template, ex), grow,
                                       float(alpha))
            if disk:
                _disk_save(disk, *hit)
        template._cache[key] = hit
    R, info = template._cache[key]
    return (R, info) if return_info else R


_REGRESSOR_VERSION = "o3dskin-joint-regressor-1"


def _disk_key(template: Template, key: tuple) -> str:
    import hashlib

    h = hashlib.sha1(_REGRESSOR_VERSION.encode())
    h.update(template.content_hash().encode())
    h.update(np.ascontiguousarray(template.joints).tobytes())
    h.update(repr(key).encode())
    return h.hexdigest()


def _disk_load(digest: str, template: Template):
    from .basis import default_cache_dir

    path = default_cache_dir() / f"regressor-{digest}.npz"
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            R = sp.csr_matrix((z["data"], z["indices"], z["indptr"]), shape=tuple(z["shape"]))
            info = RegressorInfo(z["support_sizes"], [str(k) for k in z["kind"]], z["lbs_exact"], z["norm"],
                                 z["ring_radius"], int(z["n_shapes"]))
        if R.shape != (template.skeleton.n_bones, template.n_vertices):
            return None
        return R, info
    except Exception:  # noqa: BLE001 - unreadable cache file: rebuild it
        return None


def _disk_save(digest: str, R: sp.csr_matrix, info: "RegressorInfo") -> None:
    import os
    import tempfile

    from .basis import default_cache_dir

    d = default_cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".regressor-", suffix=".npz.tmp", dir=d)
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, data=R.data, indices=R.indices, indptr=R.indptr, shape=np.array(R.shape),
                     support_sizes=info.support_sizes, kind=np.array(info.kind), lbs_exact=info.lbs_exact,
                     norm=info.norm, ring_radius=info.ring_radius, n_shapes=info.n_shapes)
        os.replace(tmp, d / f"regressor-{digest}.npz")
    except OSError:
        pass  # a cache is an optimisation: a read-only home must not break rigging
    finally:
        if "tmp" in locals() and os.path.exists(tmp):
            os.unlink(tmp)


def _check_examples(template: Template, ex) -> list:
    if ex is None:
        return []
    out = []
    for i, item in enumerate(ex):
        try:
            v, j = item
        except (TypeError, ValueError):
            raise SkeletonTransferError(f"shape_examples[{i}]: expected a (vertices, joints) pair") from None
        v = np.asarray(v, np.float64)
        j = np.asarray(j, np.float64)
        if v.shape != template.vertices.shape or j.shape != template.joints.shape:
            raise SkeletonTransferError(f"shape_examples[{i}]: expected vertices {template.vertices.shape} and "
                                        f"joints {template.joints.shape}, got {v.shape} and {j.shape}")
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(j))):
            raise SkeletonTransferError(f"shape_examples[{i}]: contains NaN or infinite values")
        out.append((v - template.vertices, j - template.joints))
    return out


def _build_regressor(template: Template, threshold: float, lbs_exact: bool, examples: list,
                     grow: float | None, alpha: float):
    s = template.skeleton
    V = template.vertices
    Wc = template.weights.tocsc()
    Wr = template.weights.tocsr()
    B = s.n_bones
    col = [Wc[:, q].toarray().ravel() for q in range(B)]
    skinned = skinned_bones(template)
    grow = (2.5 if examples else 0.0) if grow is None else float(grow)
    tree = cKDTree(V)
    rows, cols, vals = [], [], []
    info = RegressorInfo(np.zeros(B, np.int64), [], np.zeros(B, bool), np.zeros(B), np.zeros(B), len(examples))
    for q in range(B):
        p = int(s.parents[q])
        j = s.heads[q]
        wq = col[q]
        wp = col[p] if p >= 0 and skinned[p] else np.zeros_like(wq)
        kind = "ring"
        idx = np.flatnonzero((wq > threshold) & (wp > threshold))
        if len(idx) < 8:
            kind = "bone"
            idx = np.flatnonzero(wq > threshold)
        if len(idx) < 8:
            kind = "nearest"
            idx = np.sort(tree.query(j, k=min(12, len(V)))[1])
        ring_radius = float(np.median(np.linalg.norm(V[idx] - j, axis=1)))
        if grow > 0 and kind != "nearest":
            near = np.asarray(tree.query_ball_point(j, grow * ring_radius), np.int64)
            if len(near):
                idx = np.union1d(idx, near[(wq[near] > threshold) | (wp[near] > threshold)])
        sub = Wr[idx]
        bones = np.unique(sub.indices)
        Wsup = sub[:, bones].toarray()
        allowed = {q} | ({p} if p >= 0 else set())
        ex = [(dv[idx], dj[q]) for dv, dj in examples] if kind != "nearest" else []
        r, ok = _solve_support(V[idx], Wsup, bones, j, allowed, lbs_exact and kind != "nearest", ex, alpha)
        rows.append(np.full(len(idx), q))
        cols.append(idx)
        vals.append(r)
        info.support_sizes[q] = len(idx)
        info.kind.append(kind)
        info.lbs_exact[q] = ok
        info.norm[q] = float(np.linalg.norm(r))
        info.ring_radius[q] = ring_radius
    R = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(B, len(V)))
    return R, info


# ----------------------------------------------------------------------------------------------------------------
# maps
# ----------------------------------------------------------------------------------------------------------------
def _check_points(points, name="target points") -> np.ndarray:
    raw = points.points if hasattr(points, "points") else points
    try:
        P = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        raise SkeletonTransferError(f"{name}: expected an (n, 3) numeric array, got {type(raw).__name__}") from None
    if P.ndim != 2 or P.shape[1] != 3 or len(P) == 0:
        raise SkeletonTransferError(f"{name}: expected a non-empty (n, 3) array, got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        raise SkeletonTransferError(f"{name}: contain NaN or infinite values")
    return P


def _corr_template_points(template: Template, corr, n: int) -> np.ndarray:
    tp = getattr(corr, "template_points", None)
    if tp is None:
        p2p = getattr(corr, "p2p", None)
        if p2p is None:
            raise SkeletonTransferError("correspondence: has neither template_points nor p2p")
        p2p = np.asarray(p2p)
        if p2p.shape != (n,) or not np.issubdtype(p2p.dtype, np.integer) or p2p.min() < 0 or \
                p2p.max() >= template.n_vertices:
            raise SkeletonTransferError(f"correspondence p2p: expected ({n},) template vertex indices, got "
                                        f"shape {p2p.shape}")
        return template.vertices[p2p]
    tp = np.asarray(tp, np.float64)
    if tp.shape != (n, 3):
        raise SkeletonTransferError(f"correspondence template_points: expected ({n}, 3) for {n} target points, "
                                    f"got {tp.shape}")
    if not np.all(np.isfinite(tp)):
        raise SkeletonTransferError("correspondence template_points: contain NaN or infinite values")
    return tp


def inverse_point_map(template: Template, corr, n_target: int) -> np.ndarray:
    """(n_template,) for each template vertex, the target point whose mapped template point is nearest to it."""
    tp = _corr_template_points(template, corr, n_target)
    return cKDTree(tp).query(template.vertices, k=1, workers=-1)[1].astype(np.int64)


def _template_eigenbasis(template: Template, k: int, corr=None):
    bT = None
    if corr is not None:
        try:  # a lazily computed property on o3dskin's Correspondence: reuse it when it can be had
            bT = getattr(corr, "basis_template", None)
        except Exception:  # noqa: BLE001 - a correspondence without its template: use our own basis
            bT = None
    if bT is not None and int(getattr(bT, "n_eigen", 0)) < k:
        bT = None
    if bT is not None:
        if bT.n_points != template.n_vertices:
            raise SkeletonTransferError(f"correspondence basis_template: {bT.n_points} points, the template has "
                                        f"{template.n_vertices} vertices")
        return bT
    from .basis import template_basis

    return template_basis(template, k)


def _function_space(template: Template, k: int, basis: str, threshold: float, corr=None,
                    shape_examples="auto") -> dict:
    """Cached template function space: Phi (n, K), mass m, Gram G = Phi^T M Phi (Cholesky), R Phi."""
    if basis not in ("eigen", "skinning"):
        raise SkeletonTransferError(f"functional basis must be 'eigen' or 'skinning', got {basis!r}")
    k = int(k)
    if k < 1:
        raise SkeletonTransferError(f"functional transfer: k must be >= 1, got {k}")
    key = ("function_space", k, basis, float(threshold), "auto" if isinstance(shape_examples, str)
           else id(shape_examples))
    if key not in template._cache:
        R = joint_regressor(template, threshold, shape_examples=shape_examples)
        bT = _template_eigenbasis(template, k, corr)
        m = bT.mass
        Phi = bT.evecs[:, :k]
        if basis == "skinning":
            W = template.weights[:, np.flatnonzero(skinned_bones(template))].toarray()
            X = template.vertices
            Phi = np.hstack([Phi[:, 1:]] + [W] + [W * X[:, [d]] for d in range(3)])  # w_b sum to 1: drop phi_0
        G = Phi.T @ (m[:, None] * Phi)
        ridge = 1e-10 * np.trace(G) / len(G)
        G[np.diag_indices_from(G)] += ridge
        template._cache[key] = dict(Phi=np.ascontiguousarray(Phi), m=m, G=G, ridge=ridge,
                                    chol=sla.cho_factor(G), RPhi=np.asarray(R @ Phi))
    return template._cache[key]


def functional_regressor(template: Template, k: int = 60, *, basis: str = "skinning", threshold: float = 0.1,
                         corr=None, shape_examples="auto") -> np.ndarray:
    """The regressor expressed in a function space of the template and back: ``Q = R Phi (Phi^T M Phi)^-1 Phi^T M``
    (B, n_template), so that ``Q f = R_hat a`` for the least-squares coefficients ``a`` of a template function ``f``.

    ``basis="eigen"``: the first ``k`` Laplace-Beltrami eigenfunctions (the seed's ``R_hat = R Phi_T``);
    ``"skinning"`` (default) adds the skinning span ``{w_b, w_b x, w_b y, w_b z}`` of every skinned bone, which
    holds every linear-blend-skinned copy of the template exactly (the truncation then no longer costs ~1 cm at
    the fingers, and a posed template copy gives its joints back exactly). Cached on the template.
    """
    fs = _function_space(template, k, basis, threshold, corr, shape_examples)
    key = ("functional_regressor", int(k), basis, float(threshold), "auto" if isinstance(shape_examples, str)
           else id(shape_examples))
    if key not in template._cache:
        template._cache[key] = sla.cho_solve(fs["chol"], fs["RPhi"].T).T @ (fs["Phi"].T * fs["m"][None, :])
    return template._cache[key]


def coverage(template: Template, template_points: np.ndarray, spacing: float | None = None,
             faces: np.ndarray | None = None) -> np.ndarray:
    """(n_template,) in (0, 1]: how well each template vertex is covered by the target, from the distance (template
    space) to the nearest mapped target point — ~0 inside holes and occluded patches.

    ``faces``: the target's triangles (meshes). A mapped triangle covers the template between its corners, so
    each mapped point's reach is also its longest mapped edge (capped at 4x the median): a low-polygon character
    has vertices far apart on its torso, and no hole there."""
    tree = cKDTree(template_points)
    d, nearest = tree.query(template.vertices, k=1, workers=-1)
    if spacing is None:
        dd, _ = tree.query(template_points[:: max(1, len(template_points) // 5000)], k=2)
        edge = np.median(np.linalg.norm(template.vertices[template.faces[:, 0]] - template.vertices[template.faces[:, 1]],
                                        axis=1)) if len(template.faces) else 0.0
        spacing = max(float(np.median(dd[:, 1])), float(edge))
    reach = np.full(len(template_points), float(spacing))
    if faces is not None and np.size(faces):
        F = np.asarray(faces, np.int64).reshape(-1, 3)
        e = np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        ln = np.linalg.norm(template_points[e[:, 0]] - template_points[e[:, 1]], axis=1)
        ln = np.minimum(ln, 4.0 * float(np.median(ln)))
        longest = np.zeros(len(template_points))
        np.maximum.at(longest, e[:, 0], ln)
        np.maximum.at(longest, e[:, 1], ln)
        reach = np.maximum(reach, longest / 1.5)
    s = reach[nearest]
    # 1 up to 1.5 x the reach (sampling gaps), then a Gaussian fall-off
    return np.maximum(np.exp(-(np.maximum(d - 1.5 * s, 0.0) / (1.5 * s)) ** 2), 1e-3)


def _functional_joints(template: Template, f: np.ndarray, cov: np.ndarray, k: int, basis: str, threshold: float,
                       corr=None, shape_examples="auto") -> tuple[np.ndarray, np.ndarray]:
    """Joints ``R Phi a`` and the reconstruction ``Phi a``, ``a`` the coverage-weighted least-squares coefficients of
    the pulled-back target coordinates ``f`` (uncovered template vertices — holes — do not pull the fit)."""
    from .basis import _blas_single_thread

    fs = _function_space(template, k, basis, threshold, corr, shape_examples)
    Phi, m = fs["Phi"], fs["m"]
    un = np.flatnonzero(cov < 1.0)
    with _blas_single_thread():
        rhs = Phi.T @ ((m * cov)[:, None] * f)
        if len(un) == 0:
            a = sla.cho_solve(fs["chol"], rhs)
        else:   # G minus the uncovered vertices' share: a low-rank update of the cached Gram matrix
            Pu = Phi[un]
            Gw = fs["G"] - Pu.T @ ((m[un] * (1.0 - cov[un]))[:, None] * Pu)
            Gw[np.diag_indices_from(Gw)] += 1e-8 * np.trace(Gw) / len(Gw)
            a = sla.solve(Gw, rhs, assume_a="pos")
        return fs["RPhi"] @ a, Phi @ a


# ----------------------------------------------------------------------------------------------------------------
# inside test
# ----------------------------------------------------------------------------------------------------------------
def _point_normals(P: np.ndarray) -> np.ndarray:
    from .geometry import _knn, _point_cloud_normals

    _, nb = _knn(P, 12)
    return _point_cloud_normals(P, None, True, {}, nb)


def _local_side(P: np.ndarray, N: np.ndarray, tree: cKDTree, Q: np.ndarray, k: int = 16) -> np.ndarray:
    """Signed distance of each query to the mean tangent plane of its k nearest points (> 0: outside)."""
    d, nb = tree.query(Q, k=min(k, len(P)), workers=-1)
    d = d.reshape(len(Q), -1)
    nb = nb.reshape(len(Q), -1)
    w = 1.0 / (d + 1e-4)
    w /= w.sum(1, keepdims=True)
    c = np.einsum("mk,mkd->md", w, P[nb])
    nrm = np.einsum("mk,mkd->md", w, N[nb])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return np.sum((Q - c) * nrm, 1)


def _occupancy(P: np.ndarray, faces: np.ndarray, Q: np.ndarray) -> np.ndarray:
    from ._lazy import open3d
    o3d = open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(P.astype(np.float32)), o3d.core.Tensor(np.asarray(faces).astype(np.uint32)))
    return scene.compute_occupancy(o3d.core.Tensor(np.asarray(Q, np.float32).reshape(-1, 3)), nsamples=7).numpy() > 0.5


def _point_areas(P: np.ndarray, tree: cKDTree, idx: np.ndarray, faces=None) -> np.ndarray:
    """Surface area represented by points ``idx``: vertex areas for meshes, pi d_8^2 / 8 for point clouds."""
    if faces is not None:
        from .geometry import vertex_areas

        return vertex_areas(P, faces)[idx]
    d, _ = tree.query(P[idx], k=min(9, len(P)), workers=-1)
    d8 = np.atleast_2d(d)[:, -1]
    return np.pi * d8 ** 2 / 8.0


def local_winding(points, normals, queries, radius, *, faces=None, tree: cKDTree | None = None) -> np.ndarray:
    """(m,) generalised winding number of the target at each query, from the oriented points within ``radius``
    (scalar or (m,)): ``sum_i a_i (p_i - x) . n_i / (4 pi |p_i - x|^3)`` — about 1 inside, 0 outside, 0.5 on
    the plane of a hole (a hole's missing solid angle is split evenly), 2 inside two overlapping parts; robust to
    noise, folds and self-intersections, unlike ray parity or a single tangent plane."""
    P = np.asarray(points, np.float64)
    N = np.asarray(normals, np.float64)
    Q = np.asarray(queries, np.float64).reshape(-1, 3)
    tree = cKDTree(P) if tree is None else tree
    rad = np.broadcast_to(np.asarray(radius, np.float64), (len(Q),))
    groups = tree.query_ball_point(Q, rad)
    allidx = np.unique(np.concatenate([np.asarray(g, np.int64) for g in groups] + [np.zeros(0, np.int64)]))
    area = np.zeros(len(P))
    if len(allidx):
        area[allidx] = _point_areas(P, tree, allidx, faces)
    out = np.zeros(len(Q))
    for i, g in enumerate(groups):
        if not len(g):
            continue
        g = np.asarray(g, np.int64)
        d = P[g] - Q[i]
        r = np.maximum(np.linalg.norm(d, axis=1), 1e-6)
        out[i] = np.sum(area[g] * np.einsum("nd,nd->n", d, N[g]) / r ** 3) / (4 * np.pi)
    return out


def inside_target(points, queries, *, faces=None, normals=None, radius=None, threshold: float = 0.5) -> np.ndarray:
    """(m,) bool: is each query point inside the target?

    Generalised winding number (:func:`local_winding`) of the points within ``radius`` (default: all) above
    ``threshold``: works for point clouds with holes (a joint pulled out through a
    hole has winding < 0.5) and is not fooled by folds. ``normals`` must point outward (estimated when missing;
    vertex normals for meshes). For meshes a query must also be outside by Open3D ``RaycastingScene``
    occupancy (majority over 7 ray directions, exact for closed surfaces); the winding keeps self-intersecting
    meshes (hands pressed into thighs, where ray parity flips) from false alarms.
    """
    P = _check_points(points)
    Q = np.asarray(queries, np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(Q)):
        raise SkeletonTransferError("inside_target: queries contain NaN or infinite values")
    F = None if faces is None or np.size(faces) == 0 else np.asarray(faces, np.int64)
    if normals is None:
        if F is not None:
            from .geometry import vertex_normals

            normals = vertex_normals(P, F)
        else:
            normals = _point_normals(P)
    if radius is None:
        radius = 2.0 * float(np.linalg.norm(P.max(0) - P.min(0)))   # every point
    out = local_winding(P, normals, Q, radius, faces=F) < threshold
    if F is not None and np.any(out):
        out[out] = ~_occupancy(P, F, Q[out])
    return ~out


def _cross_section_centre(X: np.ndarray, J: np.ndarray, axis: np.ndarray, half: float) -> np.ndarray | None:
    """Centroid of the points of X in the slab |(x - J).axis| < half, moved back into J's plane."""
    h = (X - J) @ axis
    sel = np.abs(h) < half
    if sel.sum() < 4:
        return None
    c = X[sel].mean(0)
    return c - ((c - J) @ axis) * axis


# ----------------------------------------------------------------------------------------------------------------
# transfer
# ----------------------------------------------------------------------------------------------------------------
def transfer_skeleton(template: Template, target_points, corr, method: str = "functional", *, faces=None,
                      normals=None, keep_inside: bool = True, k: int = 60, basis: str = "skinning",
                      fill_holes: bool | None = None, detail: float = 0.005, threshold: float = 0.1,
                      shape_examples="auto", return_info: bool = False):
    """Template joints carried to the target: (B, 3) joint heads in the target's pose and frame.

    Args:
        template: the rigged template the correspondence maps from.
        target_points: (n, 3) target points, or a :class:`o3dskin.geometry.Shape` (its faces and normals are
            then used), in the order of the correspondence's per-point arrays.
        corr: a :class:`o3dskin.correspondence.Correspondence`; uses ``template_points`` (else ``p2p``), and
            ``basis_template`` when present.
        method: ``"functional"`` — the seed's ``J = R_hat C Phi_S^+ X_S``: ``C`` is the functional map induced by
            the template -> target point map (each template vertex -> the target point mapped nearest to it), the
            target basis holds the coordinate functions (so ``Phi_S^+ X_S`` is exact and needs no target
            eigen-solve) and ``R_hat = R Phi_T`` lives in the template space ``basis`` (see
            :func:`functional_regressor`), fitted with :func:`coverage` weights; the fit over that space
            averages the map's noise (1 cm of map noise: max joint error 40 mm vs 82 mm for p2p).
            ``"p2p"`` — the baseline: the regressor applied to the target points through the inverted point map.
        faces: (m, 3) target triangles (meshes). normals: (n, 3) outward normals (point clouds; estimated if
            missing).
        keep_inside: move joints found outside the target (by more than 0.3 x the joint's ring radius, or the
            point spacing) to the centre of the local cross-section of the target points that map to the ring.
        k, basis: the functional transfer's template space (eigenfunctions; ``"skinning"`` or ``"eigen"``).
        detail: functional only: the residual of the pulled-back coordinates outside the function space, clipped
            per vertex at ``detail`` metres, is added back through the regressor (0: the pure spectral transfer).
            It restores body-shape detail (~1 mm mean, the knees of unusual bodies: 50 -> 5 mm) while a noisy map's
            outliers stay bounded.
        fill_holes: template vertices the target does not cover (holes: far, in template space, from every mapped
            target point; see :func:`coverage`) get no say: the functional fit is weighted by coverage, and p2p
            takes their position from that fit. Default: on for ``"functional"``, off for the ``"p2p"`` baseline.
        threshold, shape_examples: passed to :func:`joint_regressor`.
    Returns:
        joints (B, 3); with ``return_info`` also a dict (``moved_inside``: names of moved joints, timings).
    """
    import time

    t0 = time.perf_counter()
    if not isinstance(template, Template):
        raise SkeletonTransferError(f"transfer_skeleton: expected an o3dskin Template, got {type(template).__name__}")
    if hasattr(target_points, "points") and hasattr(target_points, "faces"):
        faces = target_points.faces if faces is None else faces
        normals = getattr(target_points, "normals", None) if normals is None else normals
    P = _check_points(target_points)
    n = len(P)
    if faces is not None and np.size(faces):
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer) or \
                faces.min() < 0 or faces.max() >= n:
            raise SkeletonTransferError(f"target faces: expected (m, 3) integer indices into {n} points, got "
                                        f"shape {faces.shape}")
        faces = faces.astype(np.int64)
    else:
        faces = None
    if normals is not None:
        normals = np.asarray(normals, np.float64)
        if normals.shape != (n, 3) or not np.all(np.isfinite(normals)):
            raise SkeletonTransferError(f"target normals: expected finite ({n}, 3), got {normals.shape}")
    if method not in ("functional", "p2p"):
        raise SkeletonTransferError(f"transfer_skeleton: method must be 'functional' or 'p2p', got {method!r}")
    detail = float(detail)
    if not (np.isfinite(detail) and detail >= 0):
        raise SkeletonTransferError(f"transfer_skeleton: detail must be a non-negative length, got {detail}")
    if corr is None:
        raise SkeletonTransferError("transfer_skeleton: a correspondence is required")
    R, rinfo = joint_regressor(template, threshold, shape_examples=shape_examples, return_info=True)
    tp = _corr_template_points(template, corr, n)
    inv = cKDTree(tp).query(template.vertices, k=1, workers=-1)[1]
    f = P[inv]                                       # target coordinates pulled back to the template
    cov = coverage(template, tp, faces=faces)
    info: dict = {"method": method, "uncovered": float(np.mean(cov < 0.5))}
    if fill_holes is None:
        fill_holes = method == "functional"
    if method == "functional" or fill_holes:
        Jf, recon = _functional_joints(template, f, cov if fill_holes else np.ones_like(cov), k, basis, threshold,
                                       corr, shape_examples)
        info.update(k=int(k), basis=basis)
    if method == "p2p":
        if fill_holes:
            f = cov[:, None] * f + (1.0 - cov[:, None]) * recon
        J = R @ f
    else:
        J = Jf
        if detail > 0:
            # the part of the pulled-back coordinates the function space misses: body-shape detail (which the
            # shape-aware regressor uses) or map noise. Clipped per vertex at `detail` metres, it keeps the former
            # and bounds the latter (Huber-like); holes contribute nothing.
            full = cov >= 1.0
            r = (f - recon) * full[:, None]
            nr = np.linalg.norm(r, axis=1)
            dJ = R @ (r * np.minimum(1.0, detail / np.maximum(nr, 1e-12))[:, None])
            # only for joints whose whole support is seen: a partial ring's residual is unbalanced
            absR = abs(R)
            seen_d = (absR @ full.astype(np.float64)) / np.maximum(np.asarray(absR.sum(axis=1)).ravel(), 1e-12)
            J = J + dJ * (seen_d >= 0.999)[:, None]
    J = np.asarray(J, np.float64)
    full = (cov >= 1.0).astype(np.float64)
    absR = abs(R)
    seen = (absR @ full) / np.maximum(np.asarray(absR.sum(axis=1)).ravel(), 1e-12)   # support share covered
    skinned = skinned_bones(template)
    if not np.all(skinned):
        J = _place_handles(template, J, skinned)
    info["t_regress"] = time.perf_counter() - t0
    info["moved_inside"] = []
    if keep_inside:
        # near a hole the scan's own inside test is meaningless (the true joint itself tests "outside" there);
        # those joints rely on the coverage-weighted estimate, which holes do not pull
        J, info["moved_inside"] = _keep_inside(template, P, faces, normals, J, R, rinfo, skinned & (seen >= 0.95),
                                               tp)
    info["t_total"] = time.perf_counter() - t0
    return (J, info) if return_info else J


def _place_handles(template: Template, J: np.ndarray, skinned: np.ndarray) -> np.ndarray:
    """Unskinned bones follow the torso rigidly from their nearest skinned relative."""
    s = template.skeleton
    core = np.array([q for q in core_joints(s) if skinned[q]])
    if len(core) < 3:
        core = np.flatnonzero(skinned)
    Rg, _ = kabsch(s.heads[core], J[core])
    J = J.copy()
    for q in np.flatnonzero(~skinned):
        ref = next((d for d in s.descendants(q)[1:] if skinned[d]), None)
        if ref is None:
            a = s.parents[q]
            while a >= 0 and not skinned[a]:
                a = s.parents[a]
            ref = a if a >= 0 else None
        if ref is not None:
            J[q] = J[ref] + Rg @ (s.heads[q] - s.heads[ref])
    return J


def _bone_segments(s, J: np.ndarray, q: int) -> list:
    """Skeleton segments around joint q that do not go through q (parent -> children, grandparent -> parent,
    children -> grandchildren): they stay inside the body even when q itself is off."""
    p = s.parents[q]
    ch = list(s.children[q])
    segs = [(J[c], J[g]) for c in ch for g in s.children[c]]
    if p >= 0:
        segs += [(J[p], J[c]) for c in ch]
        if s.parents[p] >= 0:
            segs.append((J[s.parents[p]], J[p]))
        if not ch:
            segs.append((J[p], J[q]))
    return segs or [(J[q], J[q])]


def _axis_oriented(X: np.ndarray, N: np.ndarray, segs: list) -> np.ndarray:
    """Normals flipped to point away from the nearest skeleton segment (scans' normals flip where parts touch)."""
    best = np.full(len(X), np.inf)
    away = np.zeros_like(X)
    for a, b in segs:
        ab = b - a
        t = np.clip(((X - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        c = a + t[:, None] * ab
        d = np.linalg.norm(X - c, axis=1)
        sel = d < best
        best[sel] = d[sel]
        away[sel] = (X - c)[sel]
    sgn = np.sign(np.einsum("nd,nd->n", N, away))
    sgn[sgn == 0] = 1.0
    return N * sgn[:, None]


def _keep_inside(template, P, faces, normals, J, R, rinfo, skinned, tp):
    """Joints of skinned bones found outside the target (local winding < 0.4 and beyond the local tangent plane by
    0.3 x the ring radius) are moved inside: the smallest step back through the local surface, or to the centre of
    the local cross-section, that reaches winding > 0.6. Joints of parts thinner than 3 point spacings are left."""
    s = template.skeleton
    idx = np.flatnonzero(skinned)
    if len(idx) < 2:  # nothing (reliably seen) to check
        return J, []
    scale = float(np.sqrt(np.sum(np.var(J[idx], 0)) / max(np.sum(np.var(s.heads[idx], 0)), 1e-12)))
    if normals is None:
        if faces is not None:
            from .geometry import vertex_normals

            normals = vertex_normals(P, faces)
        else:   # unoriented PCA normals do: they are oriented about the skeleton below
            from .geometry import _knn, estimate_point_normals

            normals = estimate_point_normals(P, _knn(P, 12)[1])
    tree = cKDTree(P)
    rad = np.maximum(rinfo.ring_radius * scale, 0.005)
    dd, _ = tree.query(P[:: max(1, len(P) // 5000)], k=2)
    spacing = float(np.median(dd[:, 1]))
    # parts thinner than a few point spacings (fingers of a 30k-point scan) have no defined inside: not checked
    resolved = rad >= 3.0 * spacing
    J0 = J.copy()
    J = J.copy()
    moved = []
    all_areas = None
    for q in np.flatnonzero(skinned & resolved):
        idx = np.asarray(tree.query_ball_point(J0[q], 3.0 * rad[q]), np.int64)
        if len(idx) < 8:
            continue
        X, N = P[idx], normals[idx]
        if faces is None:
            N = _axis_oriented(X, N, _bone_segments(s, J0, q))
        if all_areas is None:  # every point's area at once: one batched query instead of one per joint
            all_areas = _point_areas(P, tree, np.arange(len(P)), faces)
        area = all_areas[idx]

        def tests(Q):
            d = X[None, :, :] - Q[:, None, :]
            r = np.maximum(np.linalg.norm(d, axis=2), 1e-6)
            wind = np.sum(area * np.einsum("mnd,nd->mn", d, N) / r ** 3, 1) / (4 * np.pi)
            k = np.argsort(r, axis=1)[:, :16]
            c = X[k].mean(1)
            nrm = N[k].mean(1)
            nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
            return wind, np.sum((Q - c) * nrm, 1), nrm

        wind, side, nrm = tests(J0[q][None])
        if not (wind[0] < 0.4 and side[0] > 0.3 * rad[q]):
            continue
        if faces is not None and _occupancy(P, faces, J0[q][None])[0]:
            continue
        # candidates: steps back through the local surface, then the cross-section centre; the smallest move wins
        cands = [J0[q] - (side[0] + e * rad[q]) * nrm[0] for e in (0.25, 0.5, 1.0)]
        p = s.parents[q]
        dirs = ([J0[q] - J0[p]] if p >= 0 else []) + [J0[c] - J0[q] for c in s.children[q]]
        dirs = [v / np.linalg.norm(v) for v in dirs if np.linalg.norm(v) > 1e-9]
        axis = np.mean(dirs, 0) if dirs else np.array([0.0, 1.0, 0.0])
        axis = axis / max(np.linalg.norm(axis), 1e-12)
        near = np.linalg.norm(X - J0[q], axis=1) < 2.0 * rad[q]
        cc = _cross_section_centre(X[near], J0[q], axis, 0.5 * rad[q]) if near.sum() else None
        if cc is not None:
            cands.append(cc)
        cands = np.array(cands)
        w, _, _ = tests(cands)
        good = np.flatnonzero(w > 0.6)
        new = cands[good[np.argmin(np.linalg.norm(cands[good] - J0[q], axis=1))]] if len(good) else \
            cands[int(np.argmax(w))]
        moved.append(s.names[q])
        J[q] = new
    return J, moved


# ----------------------------------------------------------------------------------------------------------------
# surface markers (for the rest pose: rotations that joints do not determine)
# ----------------------------------------------------------------------------------------------------------------
def _marker_labels(template: Template, per_bone: int) -> np.ndarray:
    """(n_template,) marker group of every template vertex: its dominant bone, split into ``per_bone`` sectors
    around the bone's axis (local x / z of the bone's rest frame)."""
    key = ("marker_labels", int(per_bone))
    if key not in template._cache:
        s = template.skeleton
        from .lbs import dominant_bones

        b = dominant_bones(template.weights)
        off = template.vertices - s.heads[b]
        fr = s.frames[b]                                  # columns: local x, y (along the bone), z
        ax = np.einsum("nd,nd->n", off, fr[:, :, 0])
        az = np.einsum("nd,nd->n", off, fr[:, :, 2])
        sector = np.floor((np.arctan2(az, ax) + np.pi) / (2 * np.pi / per_bone)).astype(np.int64) % per_bone
        template._cache[key] = b * per_bone + sector
    return template._cache[key]


def surface_markers(template: Template, target_points, corr, *, per_bone: int = 4, min_points: int = 8):
    """Surface markers for :func:`o3dskin.restpose.recover_rest_pose` (:class:`o3dskin.restpose.Markers`).

    The target points are grouped by the template region they map to (dominant bone x ``per_bone`` sectors around
    its axis); each group with at least ``min_points`` points gives one marker: the centroid of its target points,
    modelled as the LBS blend of the same points' template rest positions (their weights from the template:
    barycentric when the correspondence has ``template_tri``/``template_bary``, else the nearest vertex's). So a
    linear-blend-skinned copy of the template is matched exactly, and averaging many points makes them robust to
    noise; groups lost in holes simply disappear. They pin rotations the joints leave free (a leaf bone such as the
    head, twists).
    """
    from .restpose import Markers

    P = _check_points(target_points)
    n = len(P)
    tp = _corr_template_points(template, corr, n)
    lab_t = _marker_labels(template, int(per_bone))
    tv = cKDTree(template.vertices).query(tp, k=1, workers=-1)[1]
    lab = lab_t[tv]
    L = int(template.skeleton.n_bones * per_bone)
    cnt = np.bincount(lab, minlength=L).astype(np.float64)
    keep = np.flatnonzero(cnt >= min_points)
    remap = np.full(L, -1, np.int64)
    remap[keep] = np.arange(len(keep))
    g = remap[lab]
    sel = np.flatnonzero(g >= 0)
    M = len(keep)
    Gm = sp.csr_matrix((np.ones(len(sel)), (g[sel], sel)), shape=(M, n))
    tri = getattr(corr, "template_tri", None)
    bary = getattr(corr, "template_bary", None)
    W = template.weights
    if tri is not None and bary is not None and len(template.faces) and np.shape(tri) == (n,) and \
            np.shape(bary) == (n, 3):
        Fc = template.faces[np.asarray(tri, np.int64)]
        Sb = sp.csr_matrix((np.asarray(bary, float).ravel(), (np.repeat(np.arange(n), 3), Fc.ravel())),
                           shape=(n, template.n_vertices))
        Wp = (Sb @ W).tocsr()
    else:
        Wp = W[tv]
    c = cnt[keep]
    target = (Gm @ P) / c[:, None]
    Ssum = (Gm @ Wp).tocoo()                     # (M, B) summed weights per marker and bone
    share = Ssum.data / c[Ssum.row]
    ok = share > 1e-3
    mi, bones, ssum = Ssum.row[ok], Ssum.col[ok], Ssum.data[ok]
    share = share[ok]
    share = share / np.bincount(mi, weights=share, minlength=M)[mi]
    rest = np.empty((len(mi), 3))
    for d in range(3):
        Sd = (Gm @ Wp.multiply(tp[:, [d]]).tocsr()).tocsr()
        rest[:, d] = np.asarray(Sd[mi, bones]).ravel() / ssum
    conf = getattr(corr, "confidence", None)
    cf = np.ones(n) if conf is None or np.shape(conf) != (n,) else np.clip(np.nan_to_num(np.asarray(conf, float)), 0, 1)
    weight = (Gm @ cf) / c
    return Markers(marker=mi.astype(np.int64), bones=bones.astype(np.int64), share=share, rest=rest,
                   target=target, weight=weight)
