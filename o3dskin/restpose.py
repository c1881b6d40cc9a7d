"""Rest-pose recovery (seed eqs 11-12): the template pose that explains the transferred joints, then un-posing.

:func:`recover_rest_pose` finds ``(pose, trans)`` (library convention, see :mod:`o3dskin.skeleton`) such that
forward kinematics of the template skeleton — its rest directions, scaled to the bone lengths measured on the
target's joints — lands on the target's joints:

* stage 1: global rotation + translation, Kabsch on the torso joints (:func:`o3dskin.fitting.core_joints`);
* stage 2: translation + every joint's rotation by SciPy's ``dogbox`` trust-region least squares with an analytic
  Jacobian (each Gauss-Newton step from the normal equations; ``solver="scipy"``: ``least_squares`` itself),
  residuals ``FK(rest joints, theta, t) - J`` (scaled by the body size) and ``sqrt(lambda) theta_q`` for every
  non-root bone. A rotation about a bone's own axis (a twist) moves no joint when the bone has one child, so
  without the penalty the solver keeps whatever twist its path produced; ``mode="schedule"`` (default) grows
  ``lambda`` geometrically over warm-started rounds for as long as the joints stay met (the fit is made first,
  then rotation that does not move joints is driven out, and the last round that still fits is kept);
  ``"fixed-lambda"`` solves once with one ``lambda``; ``"no-reg"`` without the penalty — the seed's
  Figure 6 ablation. :func:`twist_angles` measures the twist (swing-twist decomposition about each bone's axis).

The joints alone leave some rotations free: a leaf bone (the head, the toes, finger tips) moves no joint, nor does
a twist about a bone with one child. ``markers=`` (:func:`o3dskin.skeleton_transfer.surface_markers`: centroids of
groups of target points, with their linear-blend-skinning model on the template) adds the surface's say, which
the benchmark needs to bring the rest-pose points to a few millimetres. The default start (``init="aim"``) points
every bone at its children with the smallest rotation (:func:`o3dskin.fitting.pose_from_joints`); ``"kabsch"``
is the seed's stage-1-only start, where ``no-reg`` shows its twists.

:func:`unpose` then builds the target's own rest skeleton and rest points: ``rest_joints`` is the inverse of
forward kinematics of the target's joints under the recovered pose (``FK(rest_joints, pose, trans) == joints``
exactly, bone lengths are the target's, directions the template's up to the fit residual) and ``rest_points =
inverse_lbs(points, weights, A(rest_joints, pose, trans))``, so re-posing the rest points with ``(pose, trans)``
on that skeleton gives the input points back to round-off.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .fitting import core_joints, kabsch, pose_from_joints, world_from_relative
from .lbs import as_weights, inverse_lbs
from .skeleton import Skeleton, axis_angle_to_matrix, forward_kinematics, matrix_to_axis_angle

__all__ = ["recover_rest_pose", "twist_angles", "rest_joints_from_pose", "unpose", "rest_skeleton",
           "scaled_rest_joints", "fk_residuals", "Markers", "MODES", "RestPoseError"]

MODES = ("schedule", "fixed-lambda", "no-reg")
SOLVERS = ("normal", "scipy")


class RestPoseError(ValueError):
    """Bad input to rest-pose recovery (shapes, NaN, unknown mode)."""


# ----------------------------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------------------------
def _skeleton_of(obj) -> Skeleton:
    if isinstance(obj, Skeleton):
        return obj
    s = getattr(obj, "skeleton", None)
    if isinstance(s, Skeleton):
        return s
    raise RestPoseError(f"expected an o3dskin Template or Skeleton, got {type(obj).__name__}")


def _skinned(obj, B: int) -> np.ndarray:
    W = getattr(obj, "weights", None)
    if W is None:
        return np.ones(B, bool)
    return np.asarray(W.sum(axis=0)).ravel() > 1e-9


def _check(a, shape, name) -> np.ndarray:
    try:
        x = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise RestPoseError(f"{name}: expected a numeric array of shape {shape}, got {type(a).__name__}") from None
    if x.shape != tuple(shape):
        raise RestPoseError(f"{name}: expected shape {tuple(shape)}, got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise RestPoseError(f"{name}: contains NaN or infinite values")
    return x


def _skew(v: np.ndarray) -> np.ndarray:
    z = np.zeros(v.shape[:-1])
    return np.stack([z, -v[..., 2], v[..., 1], v[..., 2], z, -v[..., 0], -v[..., 1], v[..., 0], z],
                    -1).reshape(v.shape[:-1] + (3, 3))


def _left_jacobian(theta: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobian, (B, 3) -> (B, 3, 3): exp(theta + d) = exp([J_l(theta) d]) exp(theta) to first order."""
    a = np.linalg.norm(theta, axis=-1)[..., None, None]
    K = _skew(theta)
    K2 = K @ K
    small = a < 1e-6
    a_ = np.where(small, 1.0, a)
    c1 = np.where(small, 0.5 - a ** 2 / 24.0, (1.0 - np.cos(a_)) / a_ ** 2)
    c2 = np.where(small, 1.0 / 6.0 - a ** 2 / 120.0, (a_ - np.sin(a_)) / a_ ** 3)
    return np.eye(3) + c1 * K + c2 * K2


def _ancestor_pairs(parents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (q, k) with k a strict ancestor of q."""
    qs, ks = [], []
    for q in range(len(parents)):
        k = parents[q]
        while k >= 0:
            qs.append(q)
            ks.append(k)
            k = parents[k]
    return np.array(qs, np.int64), np.array(ks, np.int64)


def scaled_rest_joints(skeleton: Skeleton, target_joints: np.ndarray) -> np.ndarray:
    """The template's rest joints with each bone (parent head -> head) scaled to the target's length."""
    s = _skeleton_of(skeleton)
    J = np.asarray(target_joints, float)
    par = s.parents
    out = s.heads.copy()
    for q in range(1, s.n_bones):
        p = par[q]
        d = s.heads[q] - s.heads[p]
        L = np.linalg.norm(d)
        Lt = np.linalg.norm(J[q] - J[p])
        out[q] = out[p] + (d * (Lt / L) if L > 1e-9 else d)
    return out


# ----------------------------------------------------------------------------------------------------------------
# residuals and Jacobian
# ----------------------------------------------------------------------------------------------------------------
class _Problem:
    """Least-squares problem over ``x = [theta (B, 3), t (3)]``.

    Attached points ride rigidly on a bone (joint q rides on its parent; the root joint on the translation only);
    each residual point is a blend of attached points (a joint: itself; a surface marker: the LBS blend of its
    components), minus its target, weighted and divided by the body scale; plus ``sqrt(lam) theta_q``.
    """

    def __init__(self, parents, heads, target, weights, penalised, scale, markers=None):
        import scipy.sparse as sp

        self.par = np.asarray(parents)
        self.heads = heads
        self.B = B = len(parents)
        self.pen = penalised
        self.h = scale
        self.lam = 0.0
        att = np.concatenate([[-1], self.par[1:]])
        U = heads.copy()
        T = target.copy()
        w = weights.copy()
        rows, cols, vals = list(range(B)), list(range(B)), [1.0] * B
        if markers is not None:
            m_idx, m_bone, m_share, m_rest, m_target, m_weight = markers
            att = np.concatenate([att, m_bone])
            U = np.vstack([U, m_rest])
            T = np.vstack([T, m_target])
            w = np.concatenate([w, m_weight])
            rows += list(B + m_idx)
            cols += list(B + np.arange(len(m_bone)))
            vals += list(m_share)
        self.att, self.U, self.T, self.w = att, U, T, w
        S = sp.csr_matrix((vals, (rows, cols)), shape=(len(T), len(att)))
        self.S = S
        qs, ks = [], []
        for i, a in enumerate(att):
            k = a
            while k >= 0:
                qs.append(i)
                ks.append(k)
                k = self.par[k]
        self.pq, self.pk = np.array(qs, np.int64), np.array(ks, np.int64)
        # the Jacobian's data rows, scattered: attached point i sits in residual point res[i] with share[i]
        # (each column of S holds one entry), so block (i, k) adds share[i] w / h d x_i / d theta_k there
        res = np.asarray(rows, np.int64)         # cols == arange(len(att))
        self._res, self._share = res, np.asarray(vals, np.float64)
        ncol = 3 * B + 3
        r3 = 3 * res[self.pq][:, None, None] + np.arange(3)[None, :, None]
        c3 = 3 * self.pk[:, None, None] + np.arange(3)[None, None, :]
        self._flat = (r3 * ncol + c3).ravel()

    def unpack(self, x):
        return x[: 3 * self.B].reshape(self.B, 3), x[3 * self.B:]

    def attached(self, theta, t):
        G, _ = forward_kinematics(self.par, self.heads, theta, t)
        a = self.att
        X = np.empty((len(a), 3))
        root = a < 0
        X[root] = self.U[root] + t
        Ga = G[a[~root]]
        X[~root] = np.einsum("mij,mj->mi", Ga[:, :3, :3], self.U[~root] - self.heads[a[~root]]) + Ga[:, :3, 3]
        return X, G

    def points(self, theta, t):
        X, G = self.attached(theta, t)
        return self.S @ X, G

    def data_rms(self, x) -> np.ndarray:
        """rms distance (m) of the joints, and of the markers, to their targets (points with weight > 0)."""
        theta, t = self.unpack(x)
        X, _ = self.points(theta, t)
        d2 = np.sum((X - self.T) ** 2, 1)
        out = []
        for sel in (np.arange(len(d2)) < self.B, np.arange(len(d2)) >= self.B):
            sel = sel & (self.w > 0)
            out.append(float(np.sqrt(d2[sel].mean())) if sel.any() else 0.0)
        return np.array(out)

    def n_residuals(self):
        n = 3 * len(self.T) + (3 * len(self.pen) if self.lam > 0 else 0)
        return max(n, 3 * self.B + 3)   # LM needs at least as many residuals as unknowns (pad with zeros)

    def residuals(self, x):
        theta, t = self.unpack(x)
        X, _ = self.points(theta, t)
        r = np.zeros(self.n_residuals())
        m = 3 * len(self.T)
        r[:m] = ((X - self.T) * self.w[:, None]).ravel() / self.h
        if self.lam > 0:
            r[m: m + 3 * len(self.pen)] = np.sqrt(self.lam) * theta[self.pen].ravel()
        return r

    def jacobian(self, x):
        theta, t = self.unpack(x)
        X, G = self.attached(theta, t)
        Rw = G[:, :3, :3]
        Xb = G[:, :3, 3]
        B = self.B
        ncol = 3 * B + 3
        # d p_i / d theta_k = -[p_i - x_k]_x Rw_parent(k) J_l(theta_k), k the bone p_i rides on or an ancestor
        Rp = np.empty((B, 3, 3))
        Rp[0] = np.eye(3)
        Rp[1:] = Rw[self.par[1:]]
        M = (Rp @ _left_jacobian(theta))[self.pk]
        v = X[self.pq] - Xb[self.pk]
        c = (self._share * self.w[self._res] / self.h)[self.pq]
        v = v * c[:, None]
        blocks = np.empty_like(M)                   # -[v]_x M, row by row
        blocks[:, 0] = v[:, 2, None] * M[:, 1] - v[:, 1, None] * M[:, 2]
        blocks[:, 1] = v[:, 0, None] * M[:, 2] - v[:, 2, None] * M[:, 0]
        blocks[:, 2] = v[:, 1, None] * M[:, 0] - v[:, 0, None] * M[:, 1]
        Jac = np.bincount(self._flat, blocks.ravel(), minlength=self.n_residuals() * ncol)
        Jac = Jac.reshape(self.n_residuals(), ncol)
        m = 3 * len(self.T)
        wt = self.w / self.h                        # the translation moves every point of a residual (shares sum to 1)
        tot = np.bincount(self._res, self._share, minlength=len(self.T)) * wt
        for d in range(3):
            Jac[3 * np.arange(len(self.T)) + d, 3 * B + d] = tot
        if self.lam > 0:
            sl = np.sqrt(self.lam)
            i = np.arange(len(self.pen))
            for d in range(3):
                Jac[m + 3 * i + d, 3 * self.pen + d] = sl
        return Jac


def fk_residuals(template, target_joints: np.ndarray, lam: float = 0.0, *, heads: np.ndarray | None = None,
                 joint_weights: np.ndarray | None = None, markers: "Markers | None" = None,
                 marker_weight: float = 0.2):
    """The stage-2 problem as two functions ``(residuals(x), jacobian(x))`` of ``x = [pose.ravel(), trans]``
    (for checking the analytic Jacobian against finite differences)."""
    s = _skeleton_of(template)
    B = s.n_bones
    J = _check(target_joints, (B, 3), "target joints")
    w = _skinned(template, B).astype(float) if joint_weights is None else _check(joint_weights, (B,), "joint weights")
    heads = s.heads if heads is None else heads
    h = _body_scale(heads, w)
    mk = None if markers is None else _marker_arrays(s, heads, _check_markers(markers, B), marker_weight)
    pr = _Problem(s.parents, heads, J, w, np.arange(1, B), h, mk)
    pr.lam = float(lam)
    return pr.residuals, pr.jacobian


@dataclass
class Markers:
    """Surface markers (see :func:`o3dskin.skeleton_transfer.surface_markers`): centroids of groups of target
    points, modelled as the template would pose them by linear blend skinning. They pin the rotations the joints
    cannot see (a leaf bone such as the head, twists about a bone's axis).

    A marker m is the blend of its components c (``marker[c] == m``): its posed position is
    ``sum_c share[c] * (Rw[bone[c]] (rest[c] - j[bone[c]]) + x[bone[c]])`` — ``share`` sums to 1 per marker,
    ``rest`` (C, 3) are weighted centroids on the template's rest surface (template frame). ``target`` (M, 3) are
    the markers on the target, ``weight`` (M,) in [0, 1] their confidence.
    """

    marker: np.ndarray
    bones: np.ndarray
    share: np.ndarray
    rest: np.ndarray
    target: np.ndarray
    weight: np.ndarray

    @property
    def n_markers(self) -> int:
        return int(len(self.target))


def _check_markers(markers, B: int) -> "Markers":
    if not isinstance(markers, Markers):
        raise RestPoseError(f"markers: expected an o3dskin.restpose.Markers, got {type(markers).__name__}")
    M = len(np.asarray(markers.target))
    tgt = _check(markers.target, (M, 3), "markers target")
    wt = _check(markers.weight, (M,), "markers weight")
    mi = np.asarray(markers.marker)
    b = np.asarray(markers.bones)
    C = len(mi)
    for name, a, hi in (("marker", mi, M), ("bones", b, B)):
        if a.shape != (C,) or (C and (not np.issubdtype(a.dtype, np.integer) or a.min() < 0 or a.max() >= hi)):
            raise RestPoseError(f"markers {name}: expected ({C},) indices in [0, {hi})")
    share = _check(markers.share, (C,), "markers share")
    rest = _check(markers.rest, (C, 3), "markers rest")
    return Markers(mi.astype(np.int64), b.astype(np.int64), share, rest, tgt, np.clip(wt, 0.0, None))


def _bone_ratios(s: Skeleton, heads: np.ndarray) -> np.ndarray:
    """Length ratio of each bone (fitted heads / template heads, head -> first child; leaves: the parent's)."""
    ratio = np.ones(s.n_bones)
    for q in range(s.n_bones):
        ch = [c for c in s.children[q] if np.linalg.norm(s.heads[c] - s.heads[q]) > 1e-9]
        if ch:
            ratio[q] = np.linalg.norm(heads[ch[0]] - heads[q]) / np.linalg.norm(s.heads[ch[0]] - s.heads[q])
        elif q > 0:
            ratio[q] = ratio[s.parents[q]]
    return ratio


def _marker_arrays(s: Skeleton, heads: np.ndarray, mk: "Markers", weight: float):
    """Marker components in the fitted skeleton's rest frame: offsets from their bone's head, the along-bone part
    scaled like the bone."""
    b = mk.bones
    axis = s.tails - s.heads
    axis = axis / np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
    off = mk.rest - s.heads[b]
    along = np.sum(off * axis[b], 1)
    ratio = _bone_ratios(s, heads)[b]
    off = off + ((ratio - 1.0) * along)[:, None] * axis[b]
    return mk.marker, b, mk.share, heads[b] + off, mk.target, float(weight) * mk.weight


def _body_scale(heads: np.ndarray, w: np.ndarray) -> float:
    sel = w > 0
    X = heads[sel] if sel.sum() >= 2 else heads
    return float(np.sqrt(np.mean(np.sum((X - X.mean(0)) ** 2, 1)))) or 1.0


# ----------------------------------------------------------------------------------------------------------------
# twist
# ----------------------------------------------------------------------------------------------------------------
def twist_angles(template, pose) -> np.ndarray:
    """(B,) signed twist (radians, in (-pi, pi]) of each bone's relative rotation about the bone's own rest axis
    (head -> tail), by swing-twist decomposition of its quaternion."""
    s = _skeleton_of(template)
    R = np.asarray(pose, np.float64)
    if R.shape == (s.n_bones, 3):
        R = axis_angle_to_matrix(R)
    elif R.shape != (s.n_bones, 3, 3):
        raise RestPoseError(f"pose: expected ({s.n_bones}, 3) axis-angle or ({s.n_bones}, 3, 3), got {R.shape}")
    if not np.all(np.isfinite(R)):
        raise RestPoseError("pose: contains NaN or infinite values")
    aa = matrix_to_axis_angle(R)
    ang = np.linalg.norm(aa, axis=1)
    axis = aa / np.maximum(ang, 1e-12)[:, None]
    w = np.cos(ang / 2)
    v = axis * np.sin(ang / 2)[:, None]
    b = s.tails - s.heads
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    tw = 2.0 * np.arctan2(np.sum(v * b, 1), w)
    return (tw + np.pi) % (2 * np.pi) - np.pi


# ----------------------------------------------------------------------------------------------------------------
# the solver
# ----------------------------------------------------------------------------------------------------------------
def _blas_single_thread():
    """Small dense solves: multi-threaded BLAS only spins on a busy machine (10x slower wall time seen)."""
    from .basis import _blas_single_thread as single

    return single()


def _box_dogleg(fun, jac, x0: np.ndarray, max_nfev: int, ftol: float, xtol: float, gtol: float):
    """Unbounded ``least_squares(method="dogbox", x_scale=1)``: the same dogleg steps in a box trust region, the
    same radius updates and stopping tests, but each Gauss-Newton step from the Cholesky factor of the normal
    equations ``J^T J`` (Jacobi-scaled) instead of an SVD of ``J`` (825 x 162 here: ~1.5 vs ~10 ms), falling back to
    the SVD when the factor fails. For full-rank Jacobians only (the penalised rounds). Returns ``(x, cost, nfev)``."""
    from scipy.linalg import LinAlgError, cho_factor, cho_solve

    x = np.array(x0, np.float64)
    f = fun(x)
    J = jac(x)
    nfev = 1
    cost = 0.5 * float(f @ f)
    g = J.T @ f
    delta = float(np.max(np.abs(x))) or 1.0
    while True:
        if float(np.max(np.abs(g))) < gtol or nfev >= max_nfev:
            break
        A = J.T @ J
        d = np.sqrt(np.maximum(np.diag(A), 1e-300))
        try:
            newton = -cho_solve(cho_factor(A / np.outer(d, d)), g / d) / d
            if not np.all(np.isfinite(newton)):
                raise LinAlgError("non-finite step")
        except LinAlgError:
            newton = np.linalg.lstsq(J, -f, rcond=-1)[0]
        Jg = J @ g
        a, b = 0.5 * float(Jg @ Jg), -float(g @ g)      # the model along -g: a t^2 + b t
        reduction, status = -1.0, None
        while reduction <= 0 and nfev < max_nfev:
            if np.all(np.abs(newton) <= delta):
                step, hit = newton, False
            else:
                with np.errstate(divide="ignore"):
                    to_box = float(np.min(np.where(g != 0, delta / np.abs(g), np.inf)))
                t = to_box
                if a != 0 and 0 < -0.5 * b / a < to_box and (-0.5 * b / a) * (a * (-0.5 * b / a) + b) < t * (a * t + b):
                    t = -0.5 * b / a
                cauchy = -t * g
                diff = newton - cauchy
                with np.errstate(divide="ignore", invalid="ignore"):
                    lim = np.where(diff != 0, np.maximum((-delta - cauchy) / diff, (delta - cauchy) / diff), np.inf)
                size = float(np.min(lim))
                step, hit = cauchy + size * diff, bool(np.isfinite(size))
            Js = J @ step
            predicted = -(0.5 * float(Js @ Js) + float(g @ step))
            x_new = x + step
            f_new = fun(x_new)
            nfev += 1
            step_inf = float(np.max(np.abs(step)))
            if not np.all(np.isfinite(f_new)):
                delta = 0.25 * step_inf
                continue
            cost_new = 0.5 * float(f_new @ f_new)
            reduction = cost - cost_new
            ratio = reduction / predicted if predicted > 0 else (1.0 if predicted == reduction == 0 else 0.0)
            if ratio < 0.25:
                delta = 0.25 * step_inf
            elif ratio > 0.75 and hit:
                delta *= 2.0
            f_ok = reduction < ftol * cost and ratio > 0.25
            x_ok = float(np.linalg.norm(step)) < xtol * (xtol + float(np.linalg.norm(x)))
            status = 1 if (f_ok or x_ok) else None
            if status is not None:
                break
        if reduction > 0:
            x, f, cost = x_new, f_new, cost_new
            if status is None:
                J = jac(x)
                g = J.T @ f
        if status is not None:
            break
    return x, cost, nfev


def _run_rounds(pr: "_Problem", x: np.ndarray, lams: list, mode: str, iters: int, fit_tol, history: list,
                solver: str = "normal"):
    """The stage-2 solves, one per lambda (warm-started); the schedule stops at the first round that no longer
    fits the data (joints, markers) within ``fit_tol`` of the first round and keeps the previous one."""
    base = None
    for r, lm in enumerate(lams):
        pr.lam = lm
        # Levenberg-Marquardt (MINPACK) without the penalty; with it, the flat directions (twists that move
        # nothing) have curvature lambda only, which LM's damping crawls along — dogbox takes them in a few steps.
        # Later rounds start next to their optimum: a short budget is enough.
        budget = iters if r == 0 else min(iters, 40)
        if lm > 0 and solver == "normal":
            x_r, cost, nfev = _box_dogleg(pr.residuals, pr.jacobian, x, budget, 1e-8, 1e-8, 1e-8)
        else:
            from scipy.optimize import least_squares  # (only here: importing scipy.optimize costs ~0.1 s)

            res = least_squares(pr.residuals, x, jac=pr.jacobian, method="dogbox" if lm > 0 else "lm",
                                max_nfev=budget, xtol=1e-8, ftol=1e-8, gtol=1e-8)
            x_r, cost, nfev = res.x, res.cost, res.nfev
        data_rms = pr.data_rms(x_r)
        accept = True
        if mode == "schedule":
            if base is None:
                base = data_rms
            accept = bool(np.all(data_rms <= base * (1.0 + fit_tol[1]) + fit_tol[0]))
        history.append(dict(lam=float(lm), cost=float(cost), nfev=int(nfev),
                            joints_rms_mm=float(data_rms[0] * 1000), markers_rms_mm=float(data_rms[1] * 1000),
                            accepted=bool(accept)))
        if not accept:
            break
        x = x_r
    return x


def recover_rest_pose(template, target_joints, *, mode: str = "schedule", init=None, lam: float | None = None,
                      iters: int = 100, joint_weights=None, markers: "Markers | None" = None,
                      marker_weight: float = 0.2, scale_bones: bool = True,
                      lam_range: tuple[float, float] = (1e-6, 1e-2), rounds: int = 5,
                      fit_tol: tuple[float, float] = (1e-4, 0.05), robust: float | None = None,
                      robust_passes: int = 2, solver: str = "normal"):
    """The pose that carries the template skeleton onto ``target_joints``: returns ``(pose (B, 3), trans (3,), info)``.

    Args:
        template: an o3dskin Template (bones without skinning weight — placement handles — get no joint residual)
            or a Skeleton.
        target_joints: (B, 3) the target's joints (e.g. from :func:`o3dskin.skeleton_transfer.transfer_skeleton`).
        mode: ``"schedule"`` (default): lambda grows geometrically over ``rounds`` warm-started solves from
            ``lam_range[0]`` to ``lam_range[1]``, as long as the data stay met — a round whose rms distance
            to the joints, or to the markers, exceeds the first round's by more than ``fit_tol = (absolute m,
            relative)`` is rejected and ends the schedule — so the result is the least rotation that still fits;
            ``"fixed-lambda"``: one solve at ``lam`` (default ``lam_range[0]``, the schedule's starting value);
            ``"no-reg"``: no penalty.
        init: where stage 2 starts: ``"aim"`` (default; stage 1 — Kabsch of the torso joints — then every bone
            aimed at its children with the smallest rotation, :func:`o3dskin.fitting.pose_from_joints`: no twist
            is invented and the solve starts in the right basin), ``"kabsch"`` (stage 1 only, every other rotation
            zero: the seed's set-up), or a ``(pose, trans)`` pair (e.g. the correspondence's registration pose).
        lam: penalty weight of ``fixed-lambda`` (residuals are in units of the body's joint spread ``h``, rotations
            in radians: ``lam = 1e-4`` prices 1 rad like a joint error of ``0.01 h``, about 4 mm).
        iters: maximum function evaluations of the first solve (later, warm-started rounds: at most 40).
        joint_weights: (B,) weights of the joint residuals (default 1 for skinned bones, 0 for the others).
        markers: optional surface :class:`Markers` (residuals weighted by ``marker_weight``, 0.2: enough to fix
            what the joints leave free — leaf bones such as the head, twists — without letting a poor map drag
            the rest).
        scale_bones: fit the template's rest directions scaled to the target's bone lengths (default) rather than
            the template's own lengths.
        solver: the penalised solves' steps — ``"normal"`` (default): SciPy's ``dogbox`` trust-region method
            (unbounded) with each Gauss-Newton step solved from the normal equations (Cholesky; ~4x faster per
            step than the SVD of the Jacobian, the same fits to ~1e-6 mm); ``"scipy"``:
            ``scipy.optimize.least_squares(method="dogbox")`` itself. ``no-reg`` solves by Levenberg-Marquardt
            (``least_squares(method="lm")``) either way.
    info: ``joints`` — the target joints with every placement handle moved to where the fitted pose puts it (use
    these as the rigged target's joints and for :func:`unpose`); ``rms_mm`` / ``max_mm`` joint residual (skinned
    bones); ``twist_deg`` (B,); ``mean_twist_deg`` (mean |twist| of the non-root skinned bones); ``rounds``
    (lambda, cost, nfev of each solve); ``fit_heads``; ``time``.
    """
    t0 = time.perf_counter()
    s = _skeleton_of(template)
    B = s.n_bones
    J = _check(target_joints, (B, 3), "target joints")
    if mode not in MODES:
        raise RestPoseError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if int(iters) < 1:
        raise RestPoseError(f"iters must be >= 1, got {iters}")
    if solver not in SOLVERS:
        raise RestPoseError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    w = _skinned(template, B).astype(float) if joint_weights is None else _check(joint_weights, (B,), "joint weights")
    if np.any(w < 0) or w.sum() <= 0:
        raise RestPoseError("joint weights: must be non-negative and not all zero")
    mk = None if markers is None else _check_markers(markers, B)
    heads = scaled_rest_joints(s, J) if scale_bones else s.heads.copy()
    h = _body_scale(heads, w)
    if init is None or isinstance(init, str):
        if init not in (None, "aim", "kabsch"):
            raise RestPoseError(f"init must be 'aim', 'kabsch' or a (pose, trans) pair, got {init!r}")
        core = np.array([q for q in core_joints(s) if w[q] > 0])
        if len(core) < 3:
            core = np.flatnonzero(w > 0)
        if init == "kabsch":
            Rg, tg = kabsch(heads[core], J[core], w[core])
            theta0 = np.zeros((B, 3))
            theta0[0] = matrix_to_axis_angle(Rg)
            t_init = tg + Rg @ heads[0] - heads[0]
        else:
            fit_skel = Skeleton(s.names, s.parents, heads, heads + (s.tails - s.heads), s.frames)
            theta0, t_init = pose_from_joints(fit_skel, J, confidence=np.maximum(w, 1e-9), core=list(core))
    else:
        try:
            p0, tr0 = init
        except (TypeError, ValueError):
            raise RestPoseError("init: expected a (pose, trans) pair") from None
        theta0 = np.asarray(p0, np.float64)
        if theta0.shape == (B, 3, 3):
            theta0 = matrix_to_axis_angle(theta0)
        theta0 = _check(theta0, (B, 3), "init pose")
        t_init = _check(tr0, (3,), "init trans")
    mka = None if mk is None or mk.n_markers == 0 else _marker_arrays(s, heads, mk, marker_weight)
    pr = _Problem(s.parents, heads, J, w, np.arange(1, B), h, mka)
    x = np.concatenate([theta0.ravel(), t_init])
    if mode == "no-reg":
        lams = [0.0]
    elif mode == "fixed-lambda":
        lams = [float(lam_range[0]) if lam is None else float(lam)]
        if not (np.isfinite(lams[0]) and lams[0] >= 0):
            raise RestPoseError(f"lam must be a non-negative number, got {lam}")
    else:
        lo, hi = (float(v) for v in lam_range)
        if not (0 < lo <= hi and np.isfinite(hi)):
            raise RestPoseError(f"lam_range must be 0 < low <= high, got {lam_range}")
        lams = list(np.geomspace(lo, hi, max(int(rounds), 1)))
    history = []
    with _blas_single_thread():
        x0 = x
        x = _run_rounds(pr, x0, lams, mode, int(iters), fit_tol, history, solver)
        if robust:
            # iteratively reweighted: joints / markers far from what the others agree on (a poor map) lose weight
            w0 = pr.w.copy()
            for _ in range(int(robust_passes)):
                Xp, _ = pr.points(*pr.unpack(x))
                d = np.linalg.norm(Xp - pr.T, axis=1)
                pr.w = w0 / (1.0 + (d / float(robust)) ** 2)
                x = _run_rounds(pr, x, lams, mode, int(iters), fit_tol, history, solver)
            pr.w = w0
    theta, trans = pr.unpack(x)
    pose = matrix_to_axis_angle(axis_angle_to_matrix(theta))   # canonical axis-angle (angle in [0, pi])
    trans = np.asarray(trans, np.float64).copy()
    G, _ = forward_kinematics(s.parents, heads, pose, trans)
    X = G[:, :3, 3]
    err = np.linalg.norm(X - J, axis=1)[w > 0]
    joints = J.copy()
    joints[w <= 0] = X[w <= 0]
    tw = np.degrees(twist_angles(s, pose))
    sel = np.arange(B) > 0
    sel &= w > 0
    info = dict(mode=mode, joints=joints, rms_mm=float(np.sqrt(np.mean(err ** 2)) * 1000),
                max_mm=float(err.max() * 1000), twist_deg=tw,
                mean_twist_deg=float(np.mean(np.abs(tw[sel]))) if sel.any() else 0.0, rounds=history,
                fit_heads=heads, n_markers=0 if mk is None else mk.n_markers, time=time.perf_counter() - t0)
    return pose, trans, info


# ----------------------------------------------------------------------------------------------------------------
# un-posing
# ----------------------------------------------------------------------------------------------------------------
def rest_joints_from_pose(parents, joints, pose, trans) -> np.ndarray:
    """Inverse forward kinematics: rest joints ``r`` with ``FK(parents, r, pose, trans) == joints`` exactly.

    ``r_root = J_root - trans``, ``r_q = r_parent + Rw_parent^T (J_q - J_parent)`` (Rw: world rotations).
    """
    par = np.asarray(parents, np.int64)
    B = len(par)
    J = _check(joints, (B, 3), "joints")
    R = axis_angle_to_matrix(_check(pose, (B, 3), "pose")) if np.shape(pose) == (B, 3) else \
        _check(pose, (B, 3, 3), "pose")
    t = _check(trans, (3,), "trans")
    Rw = world_from_relative(par, R)
    r = np.empty_like(J)
    r[0] = J[0] - t
    for q in range(1, B):
        p = par[q]
        r[q] = r[p] + Rw[p].T @ (J[q] - J[p])
    return r


def unpose(points, weights, skeleton, pose, trans, *, joints=None) -> tuple[np.ndarray, np.ndarray]:
    """Un-pose target points by inverse LBS; returns ``(rest_points (n, 3), rest_joints (B, 3))``.

    Args:
        points: (n, 3) the posed target points.
        weights: (n, B) their skinning weights (sparse or dense).
        skeleton: a Template or Skeleton (the bone tree; its rest heads are used when ``joints`` is None).
        pose, trans: the recovered pose (:func:`recover_rest_pose`).
        joints: (B, 3) the target's posed joints (from the skeleton transfer): the rest joints are then
            :func:`rest_joints_from_pose` of them — the target's own bone lengths — and ``FK(rest_joints, pose,
            trans) == joints``.
    Re-posing: ``lbs(rest_points, weights, forward_kinematics(parents, rest_joints, pose, trans)[1]) == points``.
    """
    s = _skeleton_of(skeleton)
    B = s.n_bones
    try:
        P = np.asarray(points, np.float64)
    except (TypeError, ValueError):
        raise RestPoseError(f"points: expected an (n, 3) numeric array, got {type(points).__name__}") from None
    if P.ndim != 2 or P.shape[1] != 3 or len(P) == 0:
        raise RestPoseError(f"points: expected a non-empty (n, 3) array, got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        raise RestPoseError("points: contain NaN or infinite values")
    try:
        W = as_weights(weights, len(P), B)
    except ValueError as e:
        raise RestPoseError(str(e)) from None
    pose = _check(pose, (B, 3), "pose")
    trans = _check(trans, (3,), "trans")
    rest_j = s.heads.copy() if joints is None else rest_joints_from_pose(s.parents, joints, pose, trans)
    _, A = forward_kinematics(s.parents, rest_j, pose, trans)
    row = np.asarray(W.sum(axis=1)).ravel()
    if np.any(row <= 1e-12):
        raise RestPoseError(f"weights: {int(np.sum(row <= 1e-12))} points have no weight at all")
    rest = inverse_lbs(P, W, A)
    if not np.all(np.isfinite(rest)):
        raise RestPoseError("unpose: a blended transform is singular (weights mixing opposite rotations)")
    return rest, rest_j


def rest_skeleton(template, rest_joints) -> Skeleton:
    """The target's rest skeleton: the template's bone tree and frames' roll, ``rest_joints`` as heads, tails at
    the template's tail offsets scaled like each bone (ratio of the target's to the template's head -> child
    length; leaves take their parent's ratio)."""
    s = _skeleton_of(template)
    r = _check(rest_joints, (s.n_bones, 3), "rest joints")
    ratio = np.ones(s.n_bones)
    for q in range(s.n_bones):
        ch = [c for c in s.children[q] if np.linalg.norm(s.heads[c] - s.heads[q]) > 1e-9]
        if ch:
            c = ch[0]
            ratio[q] = np.linalg.norm(r[c] - r[q]) / np.linalg.norm(s.heads[c] - s.heads[q])
        elif q > 0:
            ratio[q] = ratio[s.parents[q]]
    tails = r + (s.tails - s.heads) * ratio[:, None]
    return s.with_joints(r, tails)
