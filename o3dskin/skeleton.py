"""Skeleton, rotations and forward kinematics.

Frame and pose convention (the one the whole library uses)
------------------------------------------------------------
* World frame: Y up, metres, the character faces +Z, its left is +X, feet on y = 0.
* A skeleton is a tree of B bones listed parents-first (``parents[q] < q``, root has -1).
  Each bone has a rest *head* (its joint, the pivot), a rest *tail*, and a rest frame whose
  columns are the bone's local axes in world coordinates (Blender's: local +Y runs head -> tail).
* A pose is ``poses`` (B, 3) axis-angle vectors (or (B, 3, 3) rotation matrices) plus a root
  translation ``trans`` (3,) — the AMASS/SMPL convention: ``poses[q]`` rotates bone q relative to
  its parent, expressed in the rest pose's world axes, about the rest head of q.
  Forward kinematics: ``G_root = [R_0 | j_0 + trans]``, ``G_q = G_parent(q) @ [R_q | j_q - j_parent(q)]``,
  and the skinning transform of bone q is ``A_q = G_q @ T(-j_q)``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _as_array(x, shape_tail, name, dtype=np.float64) -> np.ndarray:
    a = np.asarray(x, dtype=dtype)
    if a.shape[-len(shape_tail):] != tuple(shape_tail):
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, shape_tail))}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return a


# ----------------------------------------------------------------------------------------------
# rotations
# ----------------------------------------------------------------------------------------------
def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """Rodrigues: (..., 3) axis-angle -> (..., 3, 3) rotation matrices."""
    aa = np.asarray(aa, dtype=np.float64)
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    small = theta < 1e-12
    k = aa / np.where(small, 1.0, theta)
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(kx)
    K = np.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], axis=-1).reshape(aa.shape[:-1] + (3, 3))
    s = np.sin(theta)[..., None]
    c = np.cos(theta)[..., None]
    eye = np.broadcast_to(np.eye(3), K.shape)
    R = eye + s * K + (1.0 - c) * (K @ K)
    # second-order expansion for tiny angles keeps the map smooth (and exact at 0)
    Ks = np.stack([zero, -aa[..., 2], aa[..., 1], aa[..., 2], zero, -aa[..., 0],
                   -aa[..., 1], aa[..., 0], zero], axis=-1).reshape(K.shape)
    R_small = eye + Ks + 0.5 * (Ks @ Ks)
    return np.where(small[..., None], R_small, R)


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) axis-angle (angle in [0, pi])."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R, axis1=-2, axis2=-1)
    cos = np.clip((tr - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = np.sin(theta)
    out = np.empty(R.shape[:-2] + (3,))
    regular = sin > 1e-6
    scale = np.where(regular, theta / np.where(regular, 2.0 * sin, 1.0), 0.5)
    out[...] = v * scale[..., None]
    # near pi: axis from the symmetric part
    near_pi = (~regular) & (cos < 0)
    if np.any(near_pi):
        Rp = R[near_pi]
        B = (Rp + np.swapaxes(Rp, -1, -2)) / 2.0 - np.cos(theta[near_pi])[:, None, None] * np.eye(3)
        idx = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        axis = B[np.arange(len(B)), idx]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        # fix the sign with the antisymmetric part when it carries information
        sgn = np.sign(np.sum(axis * v[near_pi], -1))
        sgn[sgn == 0] = 1.0
        out[near_pi] = axis * (sgn * theta[near_pi])[:, None]
    return out


def as_rotation_matrices(poses, n_bones: int | None = None, name: str = "poses") -> np.ndarray:
    """Accept (..., B, 3) axis-angle or (..., B, 3, 3) matrices; return (..., B, 3, 3)."""
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim >= 2 and p.shape[-1] == 3 and p.shape[-2] == 3 and (n_bones is None or p.ndim >= 3 and p.shape[-3] == n_bones):
        R = p
    elif p.ndim >= 1 and p.shape[-1] == 3:
        R = axis_angle_to_matrix(p)
    else:
        raise ValueError(f"{name}: expected (B, 3) axis-angle or (B, 3, 3) rotations, got shape {p.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    if n_bones is not None and R.shape[-3] != n_bones:
        raise ValueError(f"{name}: has {R.shape[-3]} bones, the skeleton has {n_bones}")
    return R


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, float)
    return axis_angle_to_matrix(axis / np.linalg.norm(axis) * angle)


def bone_frame_from_roll(head: np.ndarray, tail: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Blender's ``vec_roll_to_mat3`` (vectorised): rest frames (B, 3, 3) from head, tail, roll.

    Inputs are in the frame the roll was defined in (Blender's Z-up for MakeHuman rigs).
    Columns of the result are the bone's local X, Y (along the bone), Z axes.
    """
    vec = np.asarray(tail, float) - np.asarray(head, float)
    nor = vec / np.linalg.norm(vec, axis=-1, keepdims=True)
    roll = np.broadcast_to(np.asarray(roll, float), nor.shape[:-1])
    x, y, z = nor[..., 0], nor[..., 1], nor[..., 2]
    theta = 1.0 + y
    theta_alt = x * x + z * z
    regular = (theta > 6.1e-3) | (theta_alt > 2.5e-4 ** 2)
    theta = np.where(theta > 6.1e-3, theta, theta_alt * 0.5 + theta_alt ** 2 * 0.125)
    theta = np.where(regular, theta, 1.0)
    # column-major in Blender: c[i][j] is column i, row j; here M[..., row, col]
    M = np.zeros(nor.shape + (3,))
    M[..., 0, 0] = 1 - x * x / theta
    M[..., 1, 0] = -x
    M[..., 2, 0] = -x * z / theta
    M[..., 0, 1] = x
    M[..., 1, 1] = y
    M[..., 2, 1] = z
    M[..., 0, 2] = -x * z / theta
    M[..., 1, 2] = -z
    M[..., 2, 2] = 1 - z * z / theta
    M[~regular] = np.diag([-1.0, -1.0, 1.0])
    out = axis_angle_to_matrix(nor * roll[..., None]) @ M
    U, _, Vt = np.linalg.svd(out)  # clean up the closed form's rounding near -Y
    return U @ Vt


# ----------------------------------------------------------------------------------------------
# skeleton
# ----------------------------------------------------------------------------------------------
@dataclass
class Skeleton:
    """A bone tree: names, parents (parents-first order, root -1), rest heads/tails, rest frames."""

    names: list[str]
    parents: np.ndarray
    heads: np.ndarray
    tails: np.ndarray
    frames: np.ndarray | None = None
    _children: list | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.names = [str(n) for n in self.names]
        B = len(self.names)
        if B == 0:
            raise ValueError("skeleton: no bones")
        if len(set(self.names)) != B:
            raise ValueError("skeleton: bone names are not unique")
        self.parents = np.asarray(self.parents, dtype=np.int64).reshape(-1)
        if self.parents.shape != (B,):
            raise ValueError(f"skeleton: parents has {self.parents.shape[0]} entries for {B} bones")
        if self.parents[0] != -1 or np.any(self.parents[1:] < 0) or np.any(self.parents[1:] >= np.arange(1, B)):
            raise ValueError("skeleton: bones must be listed parents-first with a single root at index 0")
        self.heads = _as_array(self.heads, (3,), "skeleton heads").reshape(B, 3)
        self.tails = _as_array(self.tails, (3,), "skeleton tails").reshape(B, 3)
        if self.frames is None:
            self.frames = default_frames(self.heads, self.tails)
        self.frames = _as_array(self.frames, (3, 3), "skeleton frames").reshape(B, 3, 3)

    @property
    def n_bones(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"unknown bone name {name!r}; the skeleton has: {', '.join(self.names)}") from None

    @property
    def children(self) -> list[list[int]]:
        if self._children is None:
            ch: list[list[int]] = [[] for _ in self.names]
            for q, p in enumerate(self.parents[1:], start=1):
                ch[p].append(q)
            self._children = ch
        return self._children

    def descendants(self, q: int) -> np.ndarray:
        """Bone q and every bone below it."""
        mask = np.zeros(self.n_bones, bool)
        mask[q] = True
        for b in range(q + 1, self.n_bones):
            if mask[self.parents[b]]:
                mask[b] = True
        return np.flatnonzero(mask)

    def with_joints(self, heads: np.ndarray, tails: np.ndarray | None = None) -> "Skeleton":
        """Same tree with new rest joints; frames keep their roll relative to the bone direction."""
        heads = _as_array(heads, (3,), "heads").reshape(self.n_bones, 3)
        if tails is None:
            tails = heads + (self.tails - self.heads)
        frames = transport_frames(self.frames, self.tails - self.heads, np.asarray(tails) - heads)
        return Skeleton(self.names, self.parents, heads, tails, frames)

    def forward(self, poses, trans=None) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics; see :func:`forward_kinematics`."""
        return forward_kinematics(self.parents, self.heads, poses, trans)


def default_frames(heads: np.ndarray, tails: np.ndarray) -> np.ndarray:
    """Rest frames with local Y along the bone and zero roll (Blender's rule) in the given frame."""
    return bone_frame_from_roll(heads, tails, np.zeros(len(heads)))


def transport_frames(frames: np.ndarray, old_dir: np.ndarray, new_dir: np.ndarray) -> np.ndarray:
    """Rotate each frame by the minimal rotation taking old bone direction to the new one."""
    a = old_dir / np.linalg.norm(old_dir, axis=-1, keepdims=True)
    b = new_dir / np.linalg.norm(new_dir, axis=-1, keepdims=True)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1)
    c = np.sum(a * b, -1)
    ang = np.arctan2(s, c)
    aa = axis / np.where(s > 1e-12, s, 1.0)[:, None] * ang[:, None]
    return axis_angle_to_matrix(aa) @ frames


_LEVELS: dict = {}


def _depth_levels(parents: np.ndarray) -> list:
    """``[(bones, their parents), ...]`` for depths 1, 2, ... of a parents-first tree (cached per tree)."""
    key = parents.tobytes()
    out = _LEVELS.get(key)
    if out is None:
        par = parents.astype(np.int64)
        depth = np.zeros(len(par), np.int64)
        for q in range(1, len(par)):
            depth[q] = depth[par[q]] + 1
        out = [(np.flatnonzero(depth == d), par[depth == d]) for d in range(1, int(depth.max(initial=0)) + 1)]
        if len(_LEVELS) > 64:
            _LEVELS.clear()
        _LEVELS[key] = out
    return out


def forward_kinematics(parents: np.ndarray, heads: np.ndarray, poses, trans=None):
    """Global bone transforms for a batch of poses.

    Args:
        parents: (B,) parents-first, root -1.
        heads: (B, 3) rest joint heads.
        poses: (..., B, 3) axis-angle or (..., B, 3, 3) rotations (see module docstring).
        trans: (..., 3) root translation, or None.
    Returns:
        G: (..., B, 4, 4) global transforms of the bones (posed joint q is ``G[..., q, :3, 3]``).
        A: (..., B, 3, 4) skinning transforms ``G_q @ T(-j_q)`` (what LBS blends).
    """
    parents = np.asarray(parents)
    heads = np.asarray(heads, dtype=np.float64)
    B = len(parents)
    R = as_rotation_matrices(poses, B)
    batch = R.shape[:-3]
    if trans is None:
        t = np.zeros(batch + (3,))
    else:
        t = _as_array(trans, (3,), "trans")
        t = np.broadcast_to(t, batch + (3,))
    # A_q = A_parent @ [R_q | j_q - R_q j_q]  (exactly the identity at the rest pose), G_q = A_q @ T(j_q)
    local_t = heads - np.einsum("...bij,bj->...bi", R, heads)  # (..., B, 3)
    AR = np.empty(batch + (B, 3, 3))
    At = np.empty(batch + (B, 3))
    AR[..., 0, :, :] = R[..., 0, :, :]
    At[..., 0, :] = local_t[..., 0, :] + t
    for q, p in _depth_levels(parents):   # every bone of one depth at once (11 levels for 53 bones)
        ARp = AR[..., p, :, :]
        AR[..., q, :, :] = ARp @ R[..., q, :, :]
        At[..., q, :] = np.einsum("...nij,...nj->...ni", ARp, local_t[..., q, :]) + At[..., p, :]
    G = np.zeros(batch + (B, 4, 4))
    G[..., :3, :3] = AR
    G[..., :3, 3] = At + np.einsum("...bij,bj->...bi", AR, heads)
    G[..., 3, 3] = 1.0
    A = np.empty(batch + (B, 3, 4))
    A[..., :3] = AR
    A[..., 3] = At
    return G, A
