"""Ground-truth target generator: posed MakeHuman bodies as meshes or scan-like point clouds, with their answers.

Each case is a body of random MakeHuman macro shape (gender, age, muscle, weight, height, proportions and
ethnic mix), in a random natural pose (:mod:`o3dskin.posing`), turned
about the vertical axis and moved, delivered as one of three kinds:

* ``same``      the template's own triangulation, posed;
* ``remeshed``  a different discretisation (screened-Poisson surface of the posed body, decimated to 5-20k
  vertices, every vertex projected back onto the true surface) — where limbs touch, the surface fuses them, as
  a scanner's reconstruction would;
* ``cloud``     20-60k points sampled on the surface, optional noise (1-3 mm) and holes (occluded patches).

and, asked for by name only, ``jointed``: the ``same`` case cut into 14 separate parts as a jointed mannequin's
(head and neck, torso, each upper arm, forearm, hand, thigh, shin and foot): the faces that join two parts are
dropped.

Ground truth (:class:`Case`): per-point weights (barycentric on the closest true triangle), posed and rest joints,
pose parameters (library convention, global yaw/offset folded into the root), per-point rest positions (the point
un-posed with its true weights, so re-posing them reproduces the target exactly), the point of the *template's*
rest surface each point corresponds to, and its triangle / barycentric coordinates.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from .lbs import dominant_bones, inverse_lbs, normalize_weights
from .posing import STYLES, PoseSampler
from .skeleton import axis_angle_to_matrix, forward_kinematics, matrix_to_axis_angle
from .template import MACRO_PARAMS, RACE_PARAMS, MakeHumanModel, Template

KINDS = ("same", "remeshed", "cloud")
ALL_KINDS = KINDS + ("jointed",)  # (``jointed`` only when asked for)


@dataclass
class Case:
    """One generated target and its ground truth (all in metres, library frame)."""

    points: np.ndarray            # (n, 3) the target as delivered (posed, turned, moved, noisy)
    faces: np.ndarray             # (m, 3), empty for point clouds
    kind: str
    style: str
    weights: sp.csr_matrix        # (n, B) true skinning weights
    joints: np.ndarray            # (B, 3) posed joint heads
    rest_joints: np.ndarray       # (B, 3) the body's own rest joints
    poses: np.ndarray             # (B, 3) axis-angle, library convention
    trans: np.ndarray             # (3,)
    rest_points: np.ndarray       # (n, 3) points un-posed with their true weights
    template_points: np.ndarray   # (n, 3) corresponding point on the template's rest surface
    template_tri: np.ndarray      # (n,) triangle of the template each point lies on
    template_bary: np.ndarray     # (n, 3) barycentric coordinates in that triangle
    bone_names: list[str]
    parents: np.ndarray
    shape: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    @property
    def n_points(self) -> int:
        return len(self.points)

    def save(self, stem) -> tuple[Path, Path]:
        """Write ``stem.npz`` (everything) and ``stem.ply`` (the target geometry), atomically."""
        stem = Path(stem)
        stem.parent.mkdir(parents=True, exist_ok=True)
        W = self.weights.tocoo()
        data = dict(points=self.points, faces=self.faces, kind=np.array(self.kind), style=np.array(self.style),
                    w_rows=W.row.astype(np.int32), w_cols=W.col.astype(np.int16), w_vals=W.data.astype(np.float64),
                    joints=self.joints, rest_joints=self.rest_joints, poses=self.poses, trans=self.trans,
                    rest_points=self.rest_points, template_points=self.template_points,
                    template_tri=self.template_tri.astype(np.int32), template_bary=self.template_bary,
                    bone_names=np.array(self.bone_names), parents=self.parents,
                    shape=np.array(json.dumps(self.shape)), meta=np.array(json.dumps(self.meta)))
        npz = stem.with_suffix(".npz")
        ply = stem.with_suffix(".ply")
        from ._io import atomic_output

        with atomic_output(npz) as tmp_npz, atomic_output(ply) as tmp_ply:
            np.savez_compressed(tmp_npz, **data)
            _write_ply(tmp_ply, self.points, self.faces)
        return npz, ply

    @classmethod
    def load(cls, path) -> "Case":
        path = Path(path).with_suffix(".npz")
        if not path.exists():
            raise FileNotFoundError(f"case file not found: {path}")
        d = np.load(path, allow_pickle=False)
        try:
            n, B = len(d["points"]), len(d["bone_names"])
            W = sp.csr_matrix((d["w_vals"], (d["w_rows"], d["w_cols"].astype(np.int64))), shape=(n, B))
            return cls(points=d["points"], faces=d["faces"], kind=str(d["kind"]), style=str(d["style"]), weights=W,
                       joints=d["joints"], rest_joints=d["rest_joints"], poses=d["poses"], trans=d["trans"],
                       rest_points=d["rest_points"], template_points=d["template_points"],
                       template_tri=d["template_tri"].astype(np.int64), template_bary=d["template_bary"],
                       bone_names=[str(b) for b in d["bone_names"]], parents=d["parents"],
                       shape=json.loads(str(d["shape"])), meta=json.loads(str(d["meta"])))
        except KeyError as e:
            raise ValueError(f"{path}: not an o3dskin synth case (missing {e})") from None


def _write_ply(path: Path, points: np.ndarray, faces: np.ndarray) -> None:
    from ._lazy import open3d
    o3d = open3d()
    if len(faces):
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(points), o3d.utility.Vector3iVector(faces.astype(np.int32)))
        ok = o3d.io.write_triangle_mesh(str(path), m, write_ascii=False, compressed=False, print_progress=False)
    else:
        ok = o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    if not ok:
        raise OSError(f"could not write {path}")


# ----------------------------------------------------------------------------------------------------------------
# sampling helpers
# ----------------------------------------------------------------------------------------------------------------
def sample_shape(rng: np.random.Generator, spread: float = 0.8, race_rng: np.random.Generator | None = None) -> dict:
    """Random adult macro parameters; ``spread`` in [0, 1] widens the range around the average body.

    The ethnic mix (african / asian / caucasian, normalised by the model) is drawn from ``race_rng`` when given,
    else from ``rng`` after the other parameters."""
    lo, hi = 0.5 - 0.5 * spread, 0.5 + 0.5 * spread
    p = {k: float(rng.uniform(lo, hi)) for k in MACRO_PARAMS if k not in RACE_PARAMS}
    p["gender"] = float(rng.uniform(0.0, 1.0))
    p["age"] = float(rng.uniform(0.5, 0.5 + 0.5 * spread))
    r = race_rng if race_rng is not None else rng
    p.update({k: float(r.uniform(0.0, 1.0)) for k in RACE_PARAMS})
    return p


def surface_samples(V: np.ndarray, F: np.ndarray, n: int, rng: np.random.Generator):
    """Area-uniform points on a triangle mesh: (triangle ids (n,), barycentric (n, 3))."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = rng.choice(len(F), size=n, p=area / area.sum())
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
    return tri, bary


class ClosestOnMesh:
    """Closest points of one triangle mesh (V, F), for many queries: Open3D's raycasting scene and its bounding
    volume hierarchy built once (~15-20 ms for a 27k-triangle body), each :meth:`__call__` then only searches."""

    def __init__(self, V: np.ndarray, F: np.ndarray):
        import threading

        from ._lazy import open3d

        self._o3d = o3d = open3d()
        self.V, self.F = V, F
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
        self._lock = threading.Lock()
        self._ready = False

    def __call__(self, query: np.ndarray):
        """(points, triangle ids, barycentric) of the closest surface point of each query (m, 3)."""
        q = self._o3d.core.Tensor(np.asarray(query).astype(np.float32))
        if not self._ready:
            with self._lock:  # the first query builds the hierarchy: once, whichever thread asks first
                ans = self._scene.compute_closest_points(q)
                self._ready = True
        else:
            ans = self._scene.compute_closest_points(q)
        tri = ans["primitive_ids"].numpy().astype(np.int64)
        uv = ans["primitive_uvs"].numpy().astype(np.float64)
        bary = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
        bary = np.clip(bary, 0, 1)
        bary /= (bary[:, 0] + bary[:, 1] + bary[:, 2])[:, None]  # (numpy's row sums, ~5x quicker)
        pts = np.einsum("nk,nkd->nd", bary, self.V[self.F[tri]])
        return pts, tri, bary


def closest_on_mesh(V: np.ndarray, F: np.ndarray, query: np.ndarray):
    """Closest point of a mesh for each query: (points, triangle ids, barycentric) via Open3D's raycasting scene."""
    return ClosestOnMesh(V, F)(query)


def bary_weights(W: sp.csr_matrix, F: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> sp.csr_matrix:
    """Weights at surface points: barycentric blend of the triangle's vertex weights."""
    n = len(tri)
    rows = np.repeat(np.arange(n), 3)
    S = sp.csr_matrix((bary.ravel(), (rows, F[tri].ravel())), shape=(n, W.shape[0]))
    return normalize_weights(S @ W)


def remesh(V: np.ndarray, F: np.ndarray, n_vertices: int, rng: np.random.Generator, depth: int = 8):
    """A new triangulation of a surface (Poisson reconstruction + decimation), vertices ON the surface.

    Returns (vertices, faces, triangle ids, barycentric) of the new vertices on the input surface.
    """
    from ._lazy import open3d
    o3d = open3d()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F.astype(np.int32)))
    tri, bary = surface_samples(V, F, 80000, rng)
    pts = np.einsum("nk,nkd->nd", bary, V[F[tri]])
    mesh.compute_triangle_normals()
    nrm = np.asarray(mesh.triangle_normals)[tri]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.normals = o3d.utility.Vector3dVector(nrm)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        rec, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=depth, n_threads=1)
    dens = np.asarray(dens)
    rec.remove_vertices_by_mask(dens < np.quantile(dens, 0.01))
    rec = rec.simplify_quadric_decimation(int(2 * n_vertices))
    rec.remove_degenerate_triangles()
    rec.remove_duplicated_vertices()
    rec.remove_unreferenced_vertices()
    # keep the largest connected piece
    labels, counts, _ = (np.asarray(x) for x in rec.cluster_connected_triangles())
    rec.remove_triangles_by_mask(labels != np.argmax(counts))
    rec.remove_unreferenced_vertices()
    newV = np.asarray(rec.vertices)
    newF = np.asarray(rec.triangles).astype(np.int64)
    proj, ptri, pbary = closest_on_mesh(V, F, newV)
    return proj, newF, ptri, pbary


def contact_pose(body: Template, sampler: PoseSampler, poses: np.ndarray, gap: float = 0.008) -> np.ndarray:
    """Put each hand on the front of its thigh (self-contact): place the arm over the thigh by abduction,
    then swing it back (shoulder extension) until hand and thigh touch (bisection)."""
    from scipy.spatial import cKDTree

    argmax = dominant_bones(body.weights)
    poser = body.poser()
    out = poses.copy()
    for side in (1.0, -1.0):
        ua = sampler.bones("upperarm", side)
        hand = sampler.bones("hand", side) + sampler.bones("finger", side)
        thigh = sampler.bones("thigh", side)
        if not ua or not hand or not thigh:
            continue
        q = ua[0]
        hand_v = np.flatnonzero(np.isin(argmax, hand))
        thigh_v = np.flatnonzero(np.isin(argmax, thigh))
        R0 = axis_angle_to_matrix(out[q])

        def with_angles(abd, ext):
            trial = out.copy()
            R = axis_angle_to_matrix(np.array([np.radians(ext), 0.0, 0.0])) @ \
                axis_angle_to_matrix(np.array([0.0, 0.0, side * np.radians(abd)]))
            trial[q] = matrix_to_axis_angle(R @ R0)
            return trial, poser.pose(trial)

        # 1) abduction that puts the hand over the thigh (|dx| minimal), coarse-to-fine grid
        grid = np.linspace(-20.0, 25.0, 19)
        dx = []
        for ang in grid:
            _, P = with_angles(ang, 0.0)
            h = P[hand_v].mean(0)
            near = P[thigh_v][np.abs(P[thigh_v, 1] - h[1]) < 0.04]
            dx.append(abs(h[0] - near[:, 0].mean()) if len(near) else np.inf)
        abd = float(grid[int(np.argmin(dx))])
        # 2) extension until contact (distance shrinks as the hand swings back onto the thigh)
        lo, hi = 0.0, 45.0
        best, P = with_angles(abd, lo)
        if cKDTree(P[thigh_v]).query(P[hand_v])[0].min() <= gap:
            out = best
            continue
        for _ in range(16):
            mid = 0.5 * (lo + hi)
            trial, P = with_angles(abd, mid)
            if cKDTree(P[thigh_v]).query(P[hand_v])[0].min() > gap:
                lo, best = mid, trial
            else:
                hi = mid
        out = best
    return out


# ----------------------------------------------------------------------------------------------------------------
# the generator
# ----------------------------------------------------------------------------------------------------------------
class Generator:
    """Deterministic ground-truth cases: ``Generator(seed=0).case(kind="cloud", style="contact")``."""

    def __init__(self, seed: int = 0, rig: str = "game_engine"):
        self.seed = int(seed)
        self.model = MakeHumanModel(rig)
        self.base = self.model.template()
        self._walk = None

    def walk_poses(self, skeleton) -> np.ndarray | None:
        """Frames of the shipped MakeHuman walk cycle on this skeleton (None when it does not fit the rig)."""
        if self._walk is None:
            from .motion import load_motion
            from .template import DATA_DIR

            try:
                self._walk = load_motion(DATA_DIR / "walk_cycle.npz", skeleton).poses
            except (ValueError, FileNotFoundError, KeyError):
                self._walk = np.zeros((0,))
        return self._walk if len(self._walk) else None

    def case(self, index: int = 0, *, kind: str | None = None, style: str | None = None, shape: dict | None = None,
             n_points: int | None = None, noise: float | None = None, holes: int | None = None,
             yaw: float | None = None, offset=None, n_vertices: int | None = None) -> Case:
        """Case number ``index`` of this seed; any argument left None is drawn at random (deterministically)."""
        if kind is not None and kind not in ALL_KINDS:
            raise ValueError(f"unknown kind {kind!r}; choose one of {', '.join(ALL_KINDS)}")
        if style is not None and style not in STYLES:
            raise ValueError(f"unknown pose style {style!r}; choose one of {', '.join(STYLES)}")
        if n_points is not None and not (100 <= int(n_points) <= 5_000_000):
            raise ValueError(f"n_points must be between 100 and 5,000,000, got {n_points}")
        if noise is not None and not (0.0 <= float(noise) <= 0.05):
            raise ValueError(f"noise is a standard deviation in metres in [0, 0.05], got {noise}")
        if holes is not None and int(holes) < 0:
            raise ValueError(f"holes must be >= 0, got {holes}")
        if n_vertices is not None and not (500 <= int(n_vertices) <= 200_000):
            raise ValueError(f"n_vertices must be between 500 and 200,000, got {n_vertices}")
        rng = np.random.default_rng([self.seed, int(index)])
        kind = kind or KINDS[int(index) % 3]
        if style is None:
            style = str(rng.choice(["apose", "relaxed", "raised", "action", "action", "contact", "walk"]))
        shape = sample_shape(rng, race_rng=np.random.default_rng([self.seed, int(index), 1])) if shape is None \
            else dict(shape)
        body = self.model.template(with_shape_model=False, **shape)
        sampler = PoseSampler(body.skeleton)
        if style == "walk":
            walk = self.walk_poses(body.skeleton)
            if walk is None:
                style = "action"
                poses = sampler.sample(rng, style)
            else:
                poses = walk[int(rng.integers(len(walk)))].copy()
        else:
            poses = sampler.sample(rng, style)
        if style == "contact":
            poses = contact_pose(body, sampler, poses)
        yaw = float(rng.uniform(-np.pi, np.pi)) if yaw is None else float(yaw)
        offset = rng.uniform(-1.0, 1.0, 3) * np.array([1.0, 0.2, 1.0]) if offset is None else np.asarray(offset, float)
        # global yaw + offset folded into the root: p' = Ry p + o
        Ry = axis_angle_to_matrix(np.array([0.0, yaw, 0.0]))
        skel = body.skeleton
        j0 = skel.heads[0]
        poses = poses.copy()
        poses[0] = matrix_to_axis_angle(Ry @ axis_angle_to_matrix(poses[0]))
        trans = Ry @ j0 + offset - j0
        G, A = forward_kinematics(skel.parents, skel.heads, poses, trans)
        posedV = body.pose(poses, trans).astype(np.float64)
        F = body.faces
        meta = dict(seed=self.seed, index=int(index), yaw=yaw, offset=offset.tolist())

        if kind in ("same", "jointed"):
            tri = _vertex_triangles(F, body.n_vertices)
            bary = _vertex_bary(F, tri, body.n_vertices)
            points = posedV.copy()
            faces = F.copy() if kind == "same" else F[_within_one_part(body, F)]
            W = body.weights.copy()
        elif kind == "remeshed":
            nv = int(rng.integers(5000, 20001)) if n_vertices is None else int(n_vertices)
            points, faces, tri, bary = remesh(posedV, F, nv, rng)
            W = bary_weights(body.weights, F, tri, bary)
            meta["n_vertices_requested"] = nv
        else:
            npts = int(rng.integers(20000, 60001)) if n_points is None else int(n_points)
            sigma = float(rng.uniform(0.001, 0.003)) if noise is None else float(noise)
            n_holes = int(rng.integers(0, 5)) if holes is None else int(holes)
            tri, bary = surface_samples(posedV, F, int(npts * 1.15) + 100, rng)
            points = np.einsum("nk,nkd->nd", bary, posedV[F[tri]])
            keep = np.ones(len(points), bool)
            if n_holes:
                centres = points[rng.choice(len(points), n_holes, replace=False)]
                radii = rng.uniform(0.03, 0.07, n_holes)
                d = np.linalg.norm(points[:, None, :] - centres[None], axis=2)
                keep &= ~np.any(d < radii[None], axis=1)
            idx = np.flatnonzero(keep)
            idx = idx[:npts] if len(idx) >= npts else idx
            tri, bary, points = tri[idx], bary[idx], points[idx]
            if sigma > 0:
                points = points + rng.normal(0.0, sigma, points.shape)
            faces = np.zeros((0, 3), np.int64)
            W = bary_weights(body.weights, F, tri, bary)
            meta.update(noise=sigma, holes=n_holes, n_points_requested=npts)
        rest_points = inverse_lbs(points, W, A)
        template_points = np.einsum("nk,nkd->nd", bary, self.base.vertices[F[tri]])
        return Case(points=points, faces=faces, kind=kind, style=style, weights=W, joints=G[:, :3, 3].copy(),
                    rest_joints=skel.heads.copy(), poses=poses, trans=trans, rest_points=rest_points,
                    template_points=template_points, template_tri=tri, template_bary=bary,
                    bone_names=list(skel.names), parents=skel.parents.copy(), shape=shape, meta=meta)


_JOINTED_PART = {"neck": "head", "toe": "foot", "finger": "hand", "clavicle": "torso", "spine": "torso",
                 "pelvis": "torso", None: "torso"}


def _within_one_part(body: Template, F: np.ndarray) -> np.ndarray:
    """(m,) whether each face lies within one part of a jointed mannequin (by each vertex's dominant bone: head
    and neck, torso, and each side's upper arm, forearm, hand, thigh, shin, foot)."""
    from .posing import bone_role, bone_side

    sk = body.skeleton
    part = []
    for q, name in enumerate(sk.names):
        role = bone_role(name)
        role = _JOINTED_PART.get(role, role)
        part.append(role if role in ("head", "torso") else f"{role}_{bone_side(sk.heads[q, 0])}")
    _, lab = np.unique(np.array(part), return_inverse=True)
    v = lab[dominant_bones(body.weights)]
    return (v[F[:, 0]] == v[F[:, 1]]) & (v[F[:, 1]] == v[F[:, 2]])


def _vertex_triangles(F: np.ndarray, n: int) -> np.ndarray:
    """One incident triangle per vertex."""
    tri = np.full(n, -1, np.int64)
    tri[F[:, 2]] = np.arange(len(F))
    tri[F[:, 1]] = np.arange(len(F))
    tri[F[:, 0]] = np.arange(len(F))
    if np.any(tri < 0):
        raise ValueError("template has unreferenced vertices")
    return tri


def _vertex_bary(F: np.ndarray, tri: np.ndarray, n: int) -> np.ndarray:
    corners = F[tri]
    return (corners == np.arange(n)[:, None]).astype(np.float64)


def generate(n: int, out_dir, seed: int = 0, kinds=KINDS, styles=None, progress=None) -> list[Path]:
    """Write ``n`` cases (cycling through ``kinds``) to ``out_dir`` as ``case_XXX_<kind>.npz/.ply``."""
    if int(n) < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    for k in kinds:
        if k not in KINDS:
            raise ValueError(f"unknown kind {k!r}; choose from {', '.join(KINDS)}")
    if styles is not None:
        for s in styles:
            if s not in STYLES:
                raise ValueError(f"unknown pose style {s!r}; choose from {', '.join(STYLES)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    gen = Generator(seed)
    paths = []
    for i in range(int(n)):
        kind = kinds[i % len(kinds)]
        style = None if styles is None else styles[(i // len(kinds)) % len(styles)]
        c = gen.case(i, kind=kind, style=style)
        npz, _ = c.save(out / f"case_{i:03d}_{kind}")
        paths.append(npz)
        if progress:
            progress(i + 1, int(n), npz)
    return paths
