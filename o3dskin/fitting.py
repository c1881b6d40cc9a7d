"""Fitting a rigged template to a target: skeleton pose from joints, and LBS registration to a surface.

Shared by the map refinement (:mod:`o3dskin.correspondence`) and rest-pose recovery (:mod:`o3dskin.restpose`).
All rotations here are the library convention's (see :mod:`o3dskin.skeleton`); internally the state is the
*world* rotation of every bone (the product of the relative rotations down the chain).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.linalg import LinAlgError
from scipy.linalg.lapack import dpotrf, dpotrs
from scipy.spatial import cKDTree

from .geometry import _cross, _rowdot, _rownorm, _unordered
from .skeleton import Skeleton, axis_angle_to_matrix, forward_kinematics, matrix_to_axis_angle


def kabsch(A: np.ndarray, B: np.ndarray, w: np.ndarray | None = None, with_translation: bool = True):
    """Rotation R (and translation t) minimising sum w ||R a + t - b||^2 (proper rotation, det +1)."""
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    w = np.ones(len(A)) if w is None else np.asarray(w, float)
    w = w / w.sum()
    ca = w @ A if with_translation else np.zeros(3)
    cb = w @ B if with_translation else np.zeros(3)
    H = (A - ca).T @ ((B - cb) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def bone_rotations(weights: sp.spmatrix, X: np.ndarray, Y: np.ndarray, parents: np.ndarray,
                   root_rotation: np.ndarray | None = None, min_weight: float = 1e-3) -> np.ndarray:
    """(B, 3, 3) world rotation of every bone taking the rest points ``X`` to their posed copies ``Y`` (known
    pairs): one weighted Kabsch per bone, batched, each point weighing by its squared skinning weight; a bone that
    moves (almost) no point takes its parent's rotation (a root: ``root_rotation``, default identity)."""
    W = sp.csr_matrix(weights, dtype=np.float64)
    W = W.multiply(W).tocsc()  # (n, B): the points a bone dominates count most
    tot = np.asarray(W.sum(0)).ravel()
    use = tot > min_weight
    Wt = W.T.tocsr()
    safe = np.where(use, tot, 1.0)[:, None]
    cx, cy = (Wt @ X) / safe, (Wt @ Y) / safe
    H = (Wt @ (X[:, :, None] * Y[:, None, :]).reshape(-1, 9)).reshape(-1, 3, 3) / safe[:, :, None] \
        - cx[:, :, None] * cy[:, None, :]
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.transpose(Vt, (0, 2, 1)) @ np.transpose(U, (0, 2, 1))))
    D = np.tile(np.eye(3), (len(H), 1, 1))
    D[:, 2, 2] = np.where(d == 0, 1.0, d)
    R = np.transpose(Vt, (0, 2, 1)) @ D @ np.transpose(U, (0, 2, 1))
    for b in np.flatnonzero(~use):  # parents come first: a chain of weightless bones inherits down
        R[b] = R[parents[b]] if parents[b] >= 0 else (np.eye(3) if root_rotation is None else root_rotation)
    return R


def minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction a to direction b (no twist)."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    c = float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        return axis_angle_to_matrix(perp / np.linalg.norm(perp) * np.pi)
    return axis_angle_to_matrix(axis / s * np.arctan2(s, c))


def minimal_rotations(a: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(m, 3, 3) smallest rotations taking unit vector ``a`` (3,), or each row of an (m, 3) ``a``, onto each row of
    the unit vectors ``B`` (m, 3): :func:`minimal_rotation` for many at once (Rodrigues' formula)."""
    a = np.broadcast_to(a, B.shape)
    v = np.cross(a, B)
    c = np.einsum("ij,ij->i", a, B)
    K = np.zeros((len(B), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    K -= np.transpose(K, (0, 2, 1))
    f = 1.0 / np.maximum(1.0 + c, 1e-6)
    R = np.eye(3)[None] + K + np.einsum("nij,njk->nik", K, K) * f[:, None, None]
    anti = c < -1.0 + 1e-6  # opposite: a half turn about any axis normal to a
    if np.any(anti):
        ax = np.cross(a[anti], np.where(np.abs(a[anti, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
        ax /= np.linalg.norm(ax, axis=1, keepdims=True)
        R[anti] = 2.0 * ax[:, :, None] * ax[:, None, :] - np.eye(3)[None]
    return R


def relative_from_world(parents: np.ndarray, Rw: np.ndarray) -> np.ndarray:
    rel = np.empty_like(Rw)
    rel[0] = Rw[0]
    rel[1:] = np.swapaxes(Rw[parents[1:]], 1, 2) @ Rw[1:]
    return rel


def world_from_relative(parents: np.ndarray, R: np.ndarray) -> np.ndarray:
    Rw = np.empty_like(R)
    Rw[0] = R[0]
    for q in range(1, len(parents)):
        Rw[q] = Rw[parents[q]] @ R[q]
    return Rw


def pose_from_joints(skeleton: Skeleton, target: np.ndarray, confidence: np.ndarray | None = None,
                     core: list[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pose (poses (B, 3), trans (3,)) that points every bone of ``skeleton`` at the ``target`` joints.

    Global rotation + translation by Kabsch on the core joints (default: all), then bones parents-first:
    a bone with several children takes the Kabsch rotation of its child offsets; a bone with one child the
    minimal rotation towards it (no twist is invented); a leaf keeps its parent's orientation.
    """
    J = skeleton.heads
    T = np.asarray(target, float)
    if T.shape != J.shape:
        raise ValueError(f"target joints: expected {J.shape}, got {T.shape}")
    B = len(J)
    par = skeleton.parents
    w = np.ones(B) if confidence is None else np.asarray(confidence, float)
    idx = core_joints(skeleton) if core is None else np.asarray(core)
    Rg, tg = kabsch(J[idx], T[idx], w[idx])
    Rw = np.empty((B, 3, 3))
    Rw[0] = Rg
    children = skeleton.children
    for q in range(B):
        base = Rw[par[q]] if q > 0 else Rg
        ch = [c for c in children[q] if np.linalg.norm(J[c] - J[q]) > 1e-6]
        if q == 0:
            Rw[0] = Rg
            continue
        if len(ch) >= 2:
            o = (J[ch] - J[q]) @ base.T  # rest offsets carried by the parent
            d = T[ch] - T[q]
            # scale-free: compare directions weighted by length
            o_n = o / np.linalg.norm(o, axis=1, keepdims=True)
            d_n = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
            Rd, _ = kabsch(o_n, d_n, w[ch] * np.linalg.norm(J[ch] - J[q], axis=1), with_translation=False)
            # degenerate (collinear children) -> minimal rotation of the mean direction
            sv = np.linalg.svd(o_n - o_n.mean(0), compute_uv=False)
            if sv[1] < 1e-3:
                Rd = minimal_rotation(o.mean(0), d.mean(0))
            Rw[q] = Rd @ base
        elif len(ch) == 1:
            c = ch[0]
            d = T[c] - T[q]
            if np.linalg.norm(d) < 1e-9:
                Rw[q] = base
            else:
                Rw[q] = minimal_rotation(base @ (J[c] - J[q]), d) @ base
        else:
            Rw[q] = base
    rel = relative_from_world(par, Rw)
    poses = matrix_to_axis_angle(rel)
    # the translation that best places the core joints, given every rotation
    G0, _ = forward_kinematics(par, J, poses, None)
    trans = np.average(T[idx] - G0[idx, :3, 3], axis=0, weights=w[idx])
    return poses, trans


def core_joints(skeleton: Skeleton) -> np.ndarray:
    """Joints that move rigidly with the torso: root, pelvis/spine/neck/clavicle heads and their children's."""
    from .posing import bone_role

    roles = [bone_role(n) for n in skeleton.names]
    torso = {q for q, r in enumerate(roles) if r in ("pelvis", "spine")}
    # a root with one child is a placement handle (e.g. game_engine's floor "Root"): it does not pin the body
    core = set(torso) | ({0} if len(skeleton.children[0]) > 1 else set())
    for q in range(1, skeleton.n_bones):
        if skeleton.parents[q] in torso:
            core.add(q)
    if len(core) < 3:
        return np.arange(skeleton.n_bones)
    return np.array(sorted(core))


def descendant_matrix(parents: np.ndarray) -> sp.csr_matrix:
    """D[b, q] = 1 when bone b is q or below it."""
    B = len(parents)
    rows, cols = [], []
    for b in range(B):
        q = b
        while q >= 0:
            rows.append(b)
            cols.append(q)
            q = parents[q]
    return sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(B, B))


_POOL = None


def _two_threads():
    """A two-thread pool shared by every registration (made on first use)."""
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="o3dskin-fit")
    return _POOL


def _bone_groups(S: np.ndarray, parents: np.ndarray, dense_share: float = 0.3):
    """(bones that move most of the points, [(bones of one limb, the points they move), ...], the pairs (i, j) of
    limbs that move common points) for block-sparse normal equations: ``S`` (n, B) subtree weights. A bone moving fewer than ``dense_share`` of the points joins
    the limb of its highest such ancestor (its subtree moves a subset of its points)."""
    moving = S > 0
    share = moving.mean(0)
    sparse = share < dense_share
    B = len(parents)
    top = np.arange(B)
    for b in range(B):  # parents come first (a skeleton's bone order)
        p = parents[b]
        if sparse[b] and p >= 0 and sparse[p]:
            top[b] = top[p]
    dense = np.flatnonzero(~sparse)
    groups = [(np.flatnonzero(sparse & (top == t)), moving[:, top == t].any(1)) for t in np.unique(top[sparse])]
    return dense, groups, [(i, j) for i in range(len(groups)) for j in range(i)
                           if np.any(groups[i][1] & groups[j][1])]  # limbs that move common points


_BLOCK_PAIRS = 500  # pairs from which the normal equations are block-sparse


def _unit_rows(v: np.ndarray) -> np.ndarray:
    """The rows of ``v`` (n, 3) scaled to unit length (zero rows stay zero)."""
    return v / np.maximum(_rownorm(v), 1e-12)[:, None]


def _cho_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``cho_solve(cho_factor(A), b)`` for a symmetric positive definite float64 ``A``: the same LAPACK routines
    (``potrf``, ``potrs``) without SciPy's per-call wrapping (~0.15 ms a solve; registrations make hundreds)."""
    if not (np.isfinite(A).all() and np.isfinite(b).all()):
        raise ValueError("array must not contain infs or NaNs")
    c, info = dpotrf(A, lower=False, clean=False)
    if info != 0:
        raise LinAlgError(f"{info}-th leading minor not positive definite" if info > 0 else "illegal value in potrf")
    x, info = dpotrs(c, b, lower=False)
    if info != 0:
        raise LinAlgError("illegal value in potrs")
    return x


class LBSRegistration:
    """Gauss-Newton registration of a posed (and optionally deformed) template to target points.

    Unknowns: a small world rotation per bone (about its posed head) and the root translation; optional
    low-frequency rest-shape displacement ``D = Phi c`` (``shape_basis``); optional body-shape model
    coefficients ``b`` (``morph_basis`` (n, 3, M), ``morph_joints`` (B, 3, M): a plausible body, not any smooth
    field).  Residuals are point-to-plane, both directions (target -> template and template -> target), pairs
    rejected beyond a distance or when normals disagree. ``single_precision=True``: the normal equations' products
    in single precision, the solve in double (1.3-1.8x faster products; for damped registrations: a step moves the
    template as in double to ~1e-3 of its move).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, weights: sp.csr_matrix, skeleton: Skeleton,
                 target: np.ndarray, target_normals: np.ndarray, shape_basis: np.ndarray | None = None,
                 shape_evals: np.ndarray | None = None, max_points: int = 6000, seed: int = 0,
                 virtual: sp.spmatrix | None = None, joint_regressor: sp.spmatrix | None = None,
                 morph_basis: np.ndarray | None = None, morph_joints: np.ndarray | None = None,
                 single_precision: bool = False):
        self.V = np.asarray(vertices, float)
        self.F = np.asarray(faces, np.int64)
        self.W = sp.csr_matrix(weights)
        self.ns = len(self.V)  # surface vertices; ``virtual`` rows follow them
        if virtual is not None:
            # virtual points: fixed averages of surface vertices (e.g. centroids of rings around a limb), posed
            # with the averaged weights; usable in fixed pairs / anchors, never in closest-point pairs
            Rg = sp.csr_matrix(virtual)
            self.V = np.vstack([self.V, Rg @ self.V])
            self.W = sp.vstack([self.W, Rg @ self.W]).tocsr()
            if shape_basis is not None:
                shape_basis = np.vstack([shape_basis, Rg @ shape_basis])
            if morph_basis is not None:
                mb = np.asarray(morph_basis, float)
                morph_basis = np.concatenate([mb, (Rg @ mb.reshape(len(mb), -1)).reshape(-1, *mb.shape[1:])])
        self.skel = skeleton
        self.S = (self.W @ descendant_matrix(skeleton.parents)).tocsr()  # (n, B) subtree weights
        self._Sd = self.S.toarray()  # ... dense: every step gathers rows of it
        self._groups = _bone_groups(self._Sd, skeleton.parents)
        self._no_groups = (np.arange(skeleton.n_bones), [], [])
        self.target_all = np.asarray(target, float)
        self.target_normals_all = np.asarray(target_normals, float)
        self._sample(max_points, seed)
        nF = len(self.F)
        # vertex x face incidence and the faces' corners as contiguous columns, for normals (every step)
        self._vf = sp.csr_matrix((np.ones(3 * nF), (self.F.T.ravel(), np.tile(np.arange(nF), 3))),
                                 shape=(len(self.V), nF))
        self._corners = tuple(np.ascontiguousarray(self.F[:, i]) for i in range(3))
        self._rest_key = None  # (basis, coefficients, rest vertices) of the last rest shape built
        self._frozen_joints = None  # a window's rest joints (its shape frozen)
        # (contiguous: a column slice of a basis makes every product with it several times slower)
        self.Phi = None if shape_basis is None else np.ascontiguousarray(shape_basis, float)
        self.evals = shape_evals
        # joints that follow the rest-shape displacement (J = J0 + R Phi c): limbs change length, not only girth
        self.JPhi = None
        if joint_regressor is not None and shape_basis is not None:
            Jr = sp.csr_matrix(joint_regressor)
            if Jr.shape != (skeleton.n_bones, self.ns):
                raise ValueError(f"joint_regressor: expected shape ({skeleton.n_bones}, {self.ns}), got {Jr.shape}")
            self.JPhi = np.asarray(Jr @ shape_basis[: self.ns])
        self.c = None if shape_basis is None else np.zeros((shape_basis.shape[1], 3))
        # a linear body-shape model (the template's own morphs, whitened: unit prior on each coefficient):
        # displacement of point i = morph_basis[i] @ b, of joint q = morph_joints[q] @ b
        self.Bm = None if morph_basis is None else np.asarray(morph_basis, float)
        self.BmJ = None if morph_joints is None else np.asarray(morph_joints, float)
        if self.Bm is not None:
            M = self.Bm.shape[-1]
            if self.Bm.shape != (len(self.V), 3, M):
                raise ValueError(f"morph_basis: expected shape ({self.ns}, 3, M) (one row per vertex), got "
                                 f"{np.shape(morph_basis)}")
            if self.BmJ is None or self.BmJ.shape != (skeleton.n_bones, 3, M):
                raise ValueError(f"morph_joints: expected shape ({skeleton.n_bones}, 3, {M})")
        self.b = None if self.Bm is None else np.zeros(self.Bm.shape[-1])
        # morph_joints in the (axis, bone) order of the Jacobian's joint sensitivities
        self._BmJ_cb = None if self.BmJ is None else np.ascontiguousarray(
            np.transpose(self.BmJ, (1, 0, 2)).reshape(-1, self.BmJ.shape[-1]))
        self._D = descendant_matrix(skeleton.parents)  # (B, B): row b sums omega over b and its ancestors
        # global scale about the origin, applied after posing: bodies differ in size far beyond what a
        # low-frequency shape displacement should absorb (posed point = scale * LBS(rest; pose, trans))
        self.scale = 1.0
        # ``single_precision``: the normal equations (and the rest shape's displacement products) in single
        # precision, the solve in double: their products 1.3-1.8x faster. A regularised registration's steps are
        # then the same to ~1e-3 of their size; a nearly singular one (no damping) converges less far
        self.single = bool(single_precision)
        self._singles: dict = {}  # single-precision copies of template arrays (:meth:`_single`)
        self._order_key = None  # (:meth:`_query_orders`)

    def _sample(self, max_points: int, seed: int) -> None:
        """The target points (and template vertices) the closest-point pairs are drawn from."""
        self.sample_key = (int(max_points), int(seed))
        rng = np.random.default_rng(seed)
        T = self.target_all
        sel = rng.choice(len(T), min(max_points, len(T)), replace=False) if len(T) > max_points else np.arange(len(T))
        self.T = T[sel]
        self.Tn = self.target_normals_all[sel]
        self.tree_T = cKDTree(self.T)
        self.tsel = rng.choice(self.ns, min(max_points, self.ns), replace=False) if self.ns > max_points \
            else np.arange(self.ns)

    def copy(self) -> "LBSRegistration":
        """An independent copy (own shape coefficients and scale) sharing the sample and the template data."""
        import copy

        other = copy.copy(self)
        other.c = None if self.c is None else self.c.copy()
        other.b = None if self.b is None else self.b.copy()
        return other

    def window(self, keep: np.ndarray, tsel: np.ndarray) -> "LBSRegistration":
        """A copy restricted to the surface vertices ``keep``: it poses only them and the other corners of their
        faces, draws its closest-point pairs from ``keep`` (template -> target: from ``tsel``, a subset of
        ``keep``), and has its rest shape, scale and joints frozen as they are (no shape, body-shape or scale
        solve). For refits of one limb, where a step over the whole template is mostly wasted: every vertex that
        can pair with the target points (within the steps' largest pair distance of them) must be in ``keep``;
        the pairs, the posed points and the normal equations are then those of the whole registration."""
        import copy

        keep = np.unique(np.asarray(keep, np.int64))
        inside = np.zeros(self.ns, bool)
        inside[keep] = True
        if not np.all(inside[np.asarray(tsel, np.int64)]):
            raise ValueError("window: tsel must be a subset of keep")
        fsel = np.flatnonzero(inside[self.F].any(1))  # every face around a kept vertex: exact vertex normals
        corners = np.unique(self.F[fsel])
        ids = np.concatenate([keep, corners[~inside[corners]]])  # the kept vertices first: ``ns`` of them
        local = np.full(len(self.V), -1, np.int64)
        local[ids] = np.arange(len(ids))
        other = copy.copy(self)
        other._frozen_joints = self.rest_joints().copy()
        other.V = self._rest()[ids].copy()
        other.W = self.W[ids]
        other.S = self.S[ids]
        other._Sd = np.ascontiguousarray(self._Sd[ids])
        dense, groups, overlaps = self._groups  # the same blocks (each limb's points taken among ``ids``)
        other._groups = (dense, [(b, m[ids]) for b, m in groups], overlaps)
        other.F = local[self.F[fsel]]
        other.ns = len(keep)
        nF = len(other.F)
        other._vf = sp.csr_matrix((np.ones(3 * nF), (other.F.T.ravel(), np.tile(np.arange(nF), 3))),
                                  shape=(len(ids), nF))
        other._corners = tuple(np.ascontiguousarray(other.F[:, i]) for i in range(3))
        other.Phi = other.c = other.JPhi = other.Bm = other.b = other.BmJ = other._BmJ_cb = None
        other._rest_key = None
        other._singles = {}
        other.tsel = local[np.asarray(tsel, np.int64)]
        return other

    def state(self) -> dict:
        """What a fit changes (shape coefficients, body-shape coefficients, scale) and which sample it drew its
        pairs from: small, picklable; :meth:`with_state` rebuilds the registration from it."""
        return dict(c=None if self.c is None else self.c.copy(), b=None if self.b is None else self.b.copy(),
                    scale=float(self.scale), sample=self.sample_key)

    def with_state(self, state: dict) -> "LBSRegistration":
        """A :meth:`copy` (or :meth:`resampled`, when the sample differs) set to ``state`` (see :meth:`state`)."""
        other = self.copy() if tuple(state["sample"]) == self.sample_key else self.resampled(*state["sample"])
        other.c = None if state["c"] is None else np.array(state["c"], float)
        other.b = None if state["b"] is None else np.array(state["b"], float)
        other.scale = float(state["scale"])
        return other

    def resampled(self, max_points: int, seed: int) -> "LBSRegistration":
        """A :meth:`copy` drawing its closest-point pairs from a new sample of ``max_points``: cheaper than
        building another registration."""
        other = self.copy()
        other._sample(max_points, seed)
        return other

    def rest_vertices(self) -> np.ndarray:
        """The (possibly shape-adapted) rest surface vertices."""
        return self._rest()[: self.ns]

    def _rest(self) -> np.ndarray:
        if self.c is None and self.b is None:
            return self.V
        key = self._rest_key
        if (key is not None and key[0] is self.Phi and (self.c is None or np.array_equal(key[1], self.c))
                and (self.b is None or np.array_equal(key[2], self.b))):
            return key[3]
        # (the displacements' products in single precision where the normal equations are: centimetres, to ~1e-7 m)
        Phi, Bm = (self._single("Phi"), self._single("Bm")) if self.single else (self.Phi, self.Bm)  # (None: none)
        X = self.V if self.c is None else self.V + Phi @ self.c.astype(Phi.dtype)
        if self.b is not None and np.any(self.b):
            X = X + (Bm.reshape(-1, Bm.shape[-1]) @ self.b.astype(Bm.dtype)).reshape(-1, 3)  # (one product, not n)
        self._rest_key = (self.Phi, None if self.c is None else self.c.copy(),
                          None if self.b is None else self.b.copy(), X)
        return X

    def rest_joints(self) -> np.ndarray:
        """The rest joints of the (possibly shape-adapted) template."""
        if self._frozen_joints is not None:  # (a :meth:`window`)
            return self._frozen_joints
        J = self.skel.heads
        if self.c is not None and self.JPhi is not None:
            J = J + self.JPhi @ self.c
        if self.b is not None and np.any(self.b):
            J = J + self.BmJ @ self.b
        return J

    def posed(self, Rw: np.ndarray, trans: np.ndarray, rows: np.ndarray | None = None, _Wr=None):
        """(posed points, blended (n, 3, 4) transforms, (B, 4, 4) bone transforms) for world rotations ``Rw``;
        ``rows``: only those points (and their transforms), same values.

        Same as :func:`o3dskin.skeleton.forward_kinematics` on the relative rotations, vectorised over bones:
        posed head g_q = j_0 + trans + sum over q's chain of Rw_parent(a) (j_a - j_parent(a))."""
        J = self.rest_joints()
        par = self.skel.parents
        o = np.zeros_like(J)
        o[1:] = np.einsum("bij,bj->bi", Rw[par[1:]], J[1:] - J[par[1:]])
        g = J[0] + np.asarray(trans, float) + self._D @ o
        A = np.empty((len(J), 3, 4))
        A[:, :, :3] = Rw
        A[:, :, 3] = g - np.einsum("bij,bj->bi", Rw, J)
        G = np.zeros((len(J), 4, 4))
        G[:, :3, :3] = Rw
        G[:, :3, 3] = g
        G[:, 3, 3] = 1.0
        Wr = self.W if rows is None else (self.W[rows] if _Wr is None else _Wr)
        M = (Wr @ A.reshape(-1, 12)).reshape(-1, 3, 4)
        X = self._rest() if rows is None else np.take(self._rest(), rows, 0)
        P = self.scale * (np.einsum("nij,nj->ni", M[:, :, :3], X) + M[:, :, 3])
        return P, M, G

    def vertex_normals(self, P: np.ndarray, F: np.ndarray) -> np.ndarray:
        """Area-weighted vertex normals of the posed surface (``F`` must be this registration's faces)."""
        return _unit_rows(self._normal_sums(P))

    def _normal_sums(self, P: np.ndarray) -> np.ndarray:
        """:meth:`vertex_normals` not yet of unit length (each row's length is made 1 where it is used)."""
        f0, f1, f2 = self._corners
        p0 = np.take(P, f0, axis=0)  # (np.take: several times faster than fancy indexing here)
        fn = _cross(np.take(P, f1, axis=0) - p0, np.take(P, f2, axis=0) - p0)
        return self._vf @ fn

    def pairs(self, P: np.ndarray, Pn: np.ndarray, max_dist: float, cos_min: float, both_ways: bool = True,
              workers: int = 1, unit: bool = True):
        """(template vertex, target point, normal) pairs from both directions; ``both_ways=False``: target ->
        template only (the first part of the two-way list). ``unit=False``: the rows of ``Pn`` (template normals)
        are not of unit length yet (sums of the faces' normals): only those of the vertices paired are made so."""
        un = (lambda x: x) if unit else _unit_rows
        # built every step: the quick build pays (sliding midpoint, larger leaves, not compacted: ~20% less than the
        # default build + query here, the same neighbours)
        tree_P = cKDTree(P[: self.ns], leafsize=32, balanced_tree=False, compact_nodes=False)
        # (the searches bounded by ``max_dist``: the same neighbours within it, a pair beyond is rejected anyway;
        # asked in a spatially coherent order, the answers put back in the points' order: ~10% quicker)
        o1, T_o, o2, tsel_o = self._query_orders()
        d1, i1 = _unordered(tree_P.query(T_o, distance_upper_bound=max_dist, workers=workers), o1)  # target -> tpl.
        t1 = np.flatnonzero(d1 < max_dist)
        i1 = i1[t1]
        # (rows gathered by np.take: ~3x quicker than fancy indexing for three columns, the same rows)
        keep = _rowdot(un(np.take(Pn, i1, 0)), np.take(self.Tn, t1, 0)) > cos_min
        i1, t1 = i1[keep], t1[keep]
        if not both_ways:
            return i1, np.take(self.T, t1, 0), np.take(self.Tn, t1, 0)
        d2, j2 = _unordered(self.tree_T.query(np.take(P, tsel_o, 0), distance_upper_bound=max_dist, workers=workers),
                            o2)
        v2 = np.flatnonzero(d2 < max_dist)
        j2 = j2[v2]
        keep = _rowdot(un(np.take(Pn, self.tsel[v2], 0)), np.take(self.Tn, j2, 0)) > cos_min
        v2, j2 = v2[keep], j2[keep]
        t = np.concatenate([t1, j2])
        return np.concatenate([i1, self.tsel[v2]]), np.take(self.T, t, 0), np.take(self.Tn, t, 0)

    def _query_orders(self):
        """(order, target sample in it, order, template sample in it): the samples' closest-point questions in
        the leaf order of a kd-tree of each (the target sample's own tree; the template sample's at rest), made
        once per sample. Any order gives the same answers."""
        key = self._order_key
        if key is None or key[0] is not self.T or key[1] is not self.tsel:
            o1 = self.tree_T.indices if self.tree_T.n == len(self.T) else np.arange(len(self.T))
            o2 = cKDTree(np.take(self.V, self.tsel, 0)).indices
            key = (self.T, self.tsel, o1, np.take(self.T, o1, 0), o2, np.take(self.tsel, o2))
            self._order_key = key
        return key[2:]

    def residual(self, Rw, trans, max_dist=0.05, cos_min=0.3) -> float:
        P, _, _ = self.posed(Rw, trans)
        vi, tp, nn = self.pairs(P, self._normal_sums(P), np.inf, -1.0, unit=False)
        d = np.abs(_rowdot(P[vi] - tp, nn))
        return float(np.sqrt(np.mean(np.minimum(d, max_dist) ** 2)))

    def step(self, Rw, trans, max_dist, cos_min, lam_pose=1e-3, solve_shape=False, lam_shape=1e-2, pairs=None,
             anchors=None, anchor_weight: float = 1.0, anchor_scale: float = 0.05, solve_scale: bool = False,
             shape_prior: float = 0.0, morph_prior: float = 0.0, both_ways: bool = True, threads: int = 1,
             lam_bones: np.ndarray | None = None, lam_trans: float | None = None, _fixed=None):
        """One Gauss-Newton step; returns updated (Rw, trans) and the rms residual.

        ``pairs=None``: point-to-plane on closest-point pairs (both directions) within ``max_dist`` whose normals
        agree (cosine > ``cos_min``); ``pairs=(template vertex ids, target points)``: point-to-point on those fixed
        pairs, robust scale ``max_dist``.  ``anchors=(template vertex ids, target points)`` adds fixed
        point-to-point pairs (robust scale ``anchor_scale``) to the closest-point terms, their total weight
        ``anchor_weight`` times that of the surface terms: they keep the registration from sliding along limbs.
        ``solve_scale``: also update the global :attr:`scale`. ``shape_prior``: weight of a prior pulling the
        rest-shape displacement itself to zero (``lam_shape`` only damps its increments), so the global scale,
        not an inflated shape, takes a body's size.  ``morph_prior > 0``: also solve the body-shape model's
        coefficients (with or without the free-form displacement of ``solve_shape``), under a unit Gaussian prior
        of that weight. ``both_ways=False``: closest-point pairs from the target to the template only (no template
        vertex is pulled toward the target where the target has no data). ``lam_bones`` (B,): each bone's damping
        times ``lam_pose`` (a large value holds a bone still), ``lam_trans`` the translation's. ``threads=2``: for
        a step no other runs beside, its nearest neighbours and normal equations on two threads (the same step up
        to rounding).
        """
        if pairs is None:
            P, M, G = self.posed(Rw, trans)
        else:  # fixed pairs: only their template points are posed (``_fixed``: their rows, computed once)
            rows, local, Wr = self._fixed_rows(pairs[0]) if _fixed is None else _fixed
            P, M, G = self.posed(Rw, trans, rows, Wr)

        def fixed(li, v0, t0, scale):
            m = len(v0)
            d3 = _rownorm(np.take(P, li, 0) - t0)  # robust weight from the full 3D distance of each pair
            return (np.tile(li, 3), np.tile(v0, 3), np.tile(t0, (3, 1)), np.repeat(np.eye(3), m, axis=0),
                    np.tile(1.0 / (1.0 + (d3 / scale) ** 2) ** 2, 3))

        if pairs is None:
            # (the template's normals made of unit length only where a pair asks: ~2x fewer rows)
            vi, tp, nn = self.pairs(P, self._normal_sums(P), max_dist, cos_min, both_ways, threads, unit=False)
            rw = 1.0 / (1.0 + (_rowdot(np.take(P, vi, 0) - tp, nn) / (max_dist / 3.0)) ** 2)
            if anchors is not None and anchor_weight > 0 and len(anchors[0]) and len(vi):
                av0 = np.asarray(anchors[0])
                _, av, at, an, aw = fixed(av0, av0, np.asarray(anchors[1], float), anchor_scale)
                aw = aw * (anchor_weight * rw.sum() / max(aw.sum(), 1e-12))
                vi, tp, nn, rw = (np.concatenate([vi, av]), np.vstack([tp, at]), np.vstack([nn, an]),
                                  np.concatenate([rw, aw]))
            li = vi  # all points posed: local index = vertex index
        else:
            li, vi, tp, nn, rw = fixed(local, pairs[0], pairs[1], max_dist)
        if len(vi) < 50:
            return Rw, trans, np.inf
        m = len(vi)
        Pv = np.take(P, li, 0)
        r = _rowdot(Pv - tp, nn)
        B = self.skel.n_bones
        s = self.scale
        heads = s * G[:, :3, 3]
        sw = np.sqrt(rw)
        use_free = solve_shape and self.Phi is not None
        use_morph = morph_prior > 0 and self.Bm is not None
        per_pair = (vi, li, Pv, nn, sw, r)
        shared = (M, Rw, heads, use_free, use_morph, solve_scale)
        if threads > 1 and m >= 2000:
            # the two halves of the pairs at once (numpy releases the GIL on large arrays): the same sums up to
            # rounding
            h = m // 2
            halves = [tuple(x[:h] for x in per_pair), tuple(x[h:] for x in per_pair)]
            (A, g), (A2, g2) = _two_threads().map(lambda half: self._normal_equations(half, *shared), halves)
            A += A2
            g += g2
        else:
            A, g = self._normal_equations(per_pair, *shared)
        scale = float(rw.sum())
        reg = np.zeros(len(A))
        reg[: 3 * B] = lam_pose * scale if lam_bones is None else np.repeat(lam_pose * scale * lam_bones, 3)
        reg[3 * B: 3 * B + 3] = (1e-6 if lam_trans is None else lam_trans) * scale
        if use_free:
            k = self.Phi.shape[1]
            ev = self.evals if self.evals is not None else np.ones(k)
            wk = np.tile(1.0 + 10.0 * ev / max(ev[-1], 1e-12), 3)
            reg[3 * B + 3: 3 * B + 3 + 3 * k] = (lam_shape + shape_prior) * scale * wk
            if shape_prior > 0:  # a prior on the displacement itself (not only on its increment): size is the
                # global scale's, the shape takes only what the scale cannot explain
                g[3 * B + 3: 3 * B + 3 + 3 * k] += shape_prior * scale * wk * self.c.T.ravel()
        if use_morph:
            o = 3 * B + 3 + (3 * self.Phi.shape[1] if use_free else 0)
            nm = self.Bm.shape[-1]
            reg[o: o + nm] = morph_prior * scale
            g[o: o + nm] += morph_prior * scale * self.b
        if solve_scale:
            reg[-1] = 1e-6 * scale
        A[np.diag_indices_from(A)] += reg
        try:
            delta = -_cho_solve(A, g)
        except LinAlgError:
            return Rw, trans, np.inf
        omega = delta[: 3 * B].reshape(B, 3)
        # a bone turns with the increments of itself and of all its ancestors
        Omega = self._D @ omega
        newRw = axis_angle_to_matrix(Omega) @ Rw
        # the root turns about its posed head (which FK keeps at j0 + trans); the translation moves it
        trans = trans + delta[3 * B: 3 * B + 3]
        if use_free:
            k = self.Phi.shape[1]
            self.c = self.c + delta[3 * B + 3: 3 * B + 3 + 3 * k].reshape(3, k).T
        if use_morph:
            self.b = self.b + delta[o: o + nm]
        if solve_scale:
            self.scale = float(np.clip(s + delta[-1], 0.5 * s, 2.0 * s))
        rms = float(np.sqrt(np.average(r ** 2, weights=rw)))
        return newRw, trans, rms

    def _normal_equations(self, per_pair, M, Rw, heads, use_free, use_morph, solve_scale):
        """(J^T J, J^T r) of the pairs ``per_pair`` = (template vertex, its row of the posed arrays ``M``, posed
        point, target normal, sqrt weight, residual); columns: bone rotations, translation, free-form shape, morph
        coefficients, scale.

        Block-sparse: a bone's rotation moves only the points its subtree weighs, so the rotations of each limb's
        bones (:func:`_bone_groups`: a hand's fingers, an arm, a leg) get their products from that limb's pairs
        only; the bones that move most of the body and the other unknowns from all pairs. The same sums as the
        dense product (the products left out are of zeros), ~1.3-2x faster on a human rig. Products in single
        precision with :attr:`single` (returned in double)."""
        vi, li, Pv, nn, sw, r = per_pair
        m = len(vi)
        B = self.skel.n_bones
        s = self.scale
        lo = self._single if self.single else (lambda name: getattr(self, name))
        if self.single:
            Pv, nn, sw, r = (np.asarray(x, np.float32) for x in (Pv, nn, sw, r))
            heads = heads.astype(np.float32)
        Sw = np.take(lo("_Sd"), vi, axis=0) * sw[:, None]  # (m, B) subtree weights, times the pair's sqrt weight
        cxn = _cross(Pv, nn)
        # (few pairs — a fit to fixed pairs —: the plain product, the blocks' bookkeeping would cost more)
        dense_bones, groups, overlaps = self._groups if m >= _BLOCK_PAIRS else self._no_groups

        def jrot(rows, bones):
            """Rotation columns of ``bones`` on pairs ``rows`` (None: all): d(p . n)/d omega_b = S_ib (p_i - h_b)
            x n_i = S_ib (p_i x n_i - h_b x n_i), with h_b x n_i = n_i K_b (K_b the transposed cross-product
            matrix of h_b): one matrix product for all."""
            h = heads[bones]
            nb = len(bones)
            K = np.zeros((3, nb, 3), nn.dtype)
            K[0, :, 1], K[0, :, 2] = h[:, 2], -h[:, 1]
            K[1, :, 0], K[1, :, 2] = -h[:, 2], h[:, 0]
            K[2, :, 0], K[2, :, 1] = h[:, 1], -h[:, 0]
            n_r, c_r, S_r = (nn, cxn, Sw) if rows is None else (np.take(nn, rows, 0), np.take(cxn, rows, 0),
                                                                 np.take(Sw, rows, 0))
            J = (n_r @ K.reshape(3, 3 * nb)).reshape(len(n_r), nb, 3)
            np.subtract(c_r[:, None, :], J, out=J)
            J *= S_r[:, bones, None]
            return J.reshape(len(n_r), 3 * nb)

        # each limb's pairs (the rows its bones move)
        limbs = [(rows, bones) for bones, mask in groups if len(rows := np.flatnonzero(mask[vi]))]
        cols = [jrot(None, dense_bones), (s * sw)[:, None] * nn]
        if use_free or use_morph:
            Mr = np.take(M, li, axis=0)[:, :, :3]
            a = (s * sw)[:, None] * np.einsum("mij,mi->mj", Mr.astype(np.float32) if self.single else Mr, nn)  # s R^T n
            with_joints = use_morph or self.JPhi is not None
            if with_joints:
                # the joints move too: translation of bone b is sum over its chain of (Rw_parent(a) - Rw_a) j_a;
                # the sensitivity of each pair to the rest joints of the bones that move it (weighted), bones
                # and pairs in blocks as the rotations'
                Rp = np.concatenate([np.eye(3)[None], Rw[self.skel.parents[1:]]])
                Ku = (s * np.transpose(Rp - Rw, (1, 2, 0))).astype(nn.dtype)  # (3, 3, B)

                def joint_terms(rows, bones):
                    """(shape, morph) columns' joint terms of ``bones`` on pairs ``rows`` (None: all)."""
                    n_r, S_r = (nn, Sw) if rows is None else (np.take(nn, rows, 0), np.take(Sw, rows, 0))
                    nb = len(bones)
                    U = (n_r @ Ku[:, :, bones].reshape(3, 3 * nb)).reshape(len(n_r), 3, nb)
                    U *= S_r[:, None, bones]
                    jc = (U.reshape(-1, nb) @ lo("JPhi")[bones]).reshape(len(n_r), 3, -1) \
                        if use_free and self.JPhi is not None else None
                    jm = U.reshape(len(n_r), -1) @ np.transpose(lo("BmJ")[bones], (1, 0, 2)).reshape(3 * nb, -1) \
                        if use_morph else None
                    return jc, jm

                terms = [(None, joint_terms(None, dense_bones))] + [(rows, joint_terms(rows, bones))
                                                                    for rows, bones in limbs]
        if use_free:
            Jc = a[:, :, None] * np.take(lo("Phi"), vi, axis=0)[:, None, :]  # (m, 3, k): the vertex's own displacement
            if self.JPhi is not None:  # ... and the joints'
                for rows, (jc, _) in terms:
                    if rows is None:
                        Jc += jc
                    else:
                        Jc[rows] += jc
            cols.append(Jc.reshape(m, -1))  # order (axis, k)
        if use_morph:
            Jm = np.einsum("ma,mak->mk", a, np.take(lo("Bm"), vi, axis=0))  # (m, M): the vertex's own displacement ...
            for rows, (_, jm) in terms:  # ... and the joints'
                if rows is None:
                    Jm += jm
                else:
                    Jm[rows] += jm
            cols.append(Jm)
        if solve_scale:
            cols.append((sw * _rowdot(Pv, nn) / s)[:, None])
        Jd = np.hstack(cols)  # the dense columns, each row times its pair's sqrt weight
        rs = r * sw
        if not groups:
            return (Jd.T @ Jd).astype(np.float64), (Jd.T @ rs).astype(np.float64)
        # assembled in the order (dense columns, each limb's rotations), put in the columns' order at the end
        blocks = [(rows, jrot(rows, bones), bones) for rows, bones in limbs]
        if len(blocks) < len(groups):  # a limb without pairs: the overlaps' numbers are of all limbs
            overlaps = [(i, j) for i in range(len(blocks)) for j in range(i)]
        ends = np.cumsum([Jd.shape[1]] + [Jg.shape[1] for _, Jg, _ in blocks])
        A = np.empty((ends[-1], ends[-1]), Jd.dtype)
        g = np.empty(ends[-1], Jd.dtype)
        nd = Jd.shape[1]
        A[:nd, :nd] = Jd.T @ Jd
        g[:nd] = Jd.T @ rs
        A[nd:, nd:] = 0.0  # (limbs that move no common point)
        for i, (rows, Jg, _) in enumerate(blocks):
            a0, a1 = ends[i], ends[i + 1]
            A[a0:a1, :nd] = Jg.T @ np.take(Jd, rows, 0)
            A[:nd, a0:a1] = A[a0:a1, :nd].T
            A[a0:a1, a0:a1] = Jg.T @ Jg
            g[a0:a1] = Jg.T @ rs[rows]
        for i, j in overlaps:  # limbs that share pairs (both legs' near the crotch)
            (rows, Jg, _), (rows2, Jg2, _) = blocks[i], blocks[j]
            both, ia, ib = np.intersect1d(rows, rows2, assume_unique=True, return_indices=True)
            if len(both):
                A[ends[i]:ends[i + 1], ends[j]:ends[j + 1]] = Jg[ia].T @ Jg2[ib]
                A[ends[j]:ends[j + 1], ends[i]:ends[i + 1]] = A[ends[i]:ends[i + 1], ends[j]:ends[j + 1]].T
        # the columns' places: each bone's rotation at 3 b, then translation, shape, morph, scale
        place = np.concatenate([(3 * dense_bones[:, None] + np.arange(3)).ravel(),
                                np.arange(3 * B, 3 * B + nd - 3 * len(dense_bones))]
                               + [(3 * bones[:, None] + np.arange(3)).ravel() for _, _, bones in blocks])
        if len(place) < 3 * B + nd - 3 * len(dense_bones):  # a limb without pairs: its rotations get none
            A2 = np.zeros((3 * B + nd - 3 * len(dense_bones),) * 2)
            g2 = np.zeros(len(A2))  # (float64 either way)
            A2[np.ix_(place, place)] = A
            g2[place] = g
            return A2, g2
        order = np.argsort(place)
        return A.take(order, 0).take(order, 1).astype(np.float64), g[order].astype(np.float64)  # (take: ~3x quicker than np.ix_)

    def _single(self, name: str) -> np.ndarray:
        """Template array ``name`` (``_Sd``, ``Phi``, ``JPhi``, ``Bm``, ``BmJ``) in single precision, made once per
        array (copies share them; a :meth:`window`'s own arrays get their own)."""
        src = getattr(self, name)
        if src is None:
            return None
        got = self._singles.get(name)
        if got is None or got[0] is not src:
            got = (src, np.ascontiguousarray(src, np.float32))
            self._singles[name] = got
        return got[1]

    def _fixed_rows(self, ids):
        """(posed rows, each pair's row among them, their skinning weights) of fixed pairs' template points."""
        rows, local = np.unique(np.asarray(ids), return_inverse=True)
        return rows, local, self.W[rows]

    def fit_pairs(self, poses, trans, template_ids, target_points, scales=(0.15, 0.08, 0.04), iters: int = 3,
                  lam_pose: float = 1e-3, solve_scale: bool = False):
        """Pose the template onto fixed (template vertex, target point) pairs, robustly (coarse to fine)."""
        Rw = world_from_relative(self.skel.parents, axis_angle_to_matrix(poses))
        trans = np.asarray(trans, float).copy()
        fixed = self._fixed_rows(template_ids)
        for s in scales:
            for _ in range(iters):
                Rw, trans, _ = self.step(Rw, trans, s, -1.0, lam_pose=lam_pose, pairs=(template_ids, target_points),
                                         solve_scale=solve_scale, _fixed=fixed)
        return matrix_to_axis_angle(relative_from_world(self.skel.parents, Rw)), trans

    def fit(self, poses, trans, schedule=((0.15, 0.0, 6), (0.06, 0.3, 6), (0.03, 0.5, 6)), shape_iters: int = 0,
            lam_pose: float = 1e-3):
        """Run the schedule of (max pair distance, min normal cosine, iterations); returns poses, trans, rms."""
        Rw = world_from_relative(self.skel.parents, axis_angle_to_matrix(poses))
        trans = np.asarray(trans, float).copy()
        rms = np.inf
        for max_dist, cos_min, iters in schedule:
            for _ in range(iters):
                Rw, trans, rms = self.step(Rw, trans, max_dist, cos_min, lam_pose=lam_pose)
        for _ in range(shape_iters):
            Rw, trans, rms = self.step(Rw, trans, schedule[-1][0], schedule[-1][1], lam_pose=lam_pose,
                                       solve_shape=True)
        rel = relative_from_world(self.skel.parents, Rw)
        return matrix_to_axis_angle(rel), trans, rms
