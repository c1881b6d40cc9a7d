"""Rigged templates: the embedded MakeHuman body (CC0) with its rigs, or your own arrays.

The embedded template is the MakeHuman hm08 ``body`` (13,380 vertices, 26,756 triangles) in the library frame
(Y up, metres, facing +Z, left on +X, feet on y=0), with three rigs selectable by name:

* ``game_engine`` (53 bones, default), ``cmu_mb`` (31 bones, the names of the CMU BVH clips), ``mixamo`` (52).

Joints are recomputed from the mesh exactly as MakeHuman does (joint-cube centres and vertex means), so
:class:`MakeHumanModel` can build a rigged body of any macro shape (gender, age, muscle, weight, height,
proportions, ethnic mix) — the ground-truth generator uses it — and gives the default template its
:class:`ShapeModel` (those morphs as whitened principal directions), which the correspondence fits.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ._io import atomic_savez
from .lbs import as_weights, normalize_weights, Poser
from .skeleton import Skeleton, bone_frame_from_roll

DATA_DIR = Path(__file__).resolve().parent / "data"
TEMPLATE_FILE = DATA_DIR / "makehuman_template.npz"
RIG_NAMES = ("game_engine", "cmu_mb", "mixamo")
# Blender (Z-up, facing -Y) -> library (Y-up, facing +Z)
BLENDER_TO_LIB = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])


@dataclass
class ShapeModel:
    """A linear body-shape model about a template's rest shape, whitened (each coefficient has a unit prior).

    Attributes:
        vertices: (n, 3, M) displacement of each rest vertex per unit coefficient.
        joints: (B, 3, M) displacement of each rest joint (bone head) per unit coefficient.
    """

    vertices: np.ndarray
    joints: np.ndarray

    def __post_init__(self) -> None:
        V = np.asarray(self.vertices, dtype=np.float64)
        J = np.asarray(self.joints, dtype=np.float64)
        if V.ndim != 3 or V.shape[1] != 3 or J.ndim != 3 or J.shape[1] != 3 or V.shape[2] != J.shape[2]:
            raise ValueError(f"shape model: expected (n, 3, M) and (B, 3, M) arrays, got {V.shape} and {J.shape}")
        if not (np.all(np.isfinite(V)) and np.all(np.isfinite(J))):
            raise ValueError("shape model: contains NaN or infinite values")
        self.vertices, self.joints = V, J

    @property
    def n_components(self) -> int:
        return self.vertices.shape[2]


@dataclass
class Template:
    """A rigged template: rest surface, skeleton and linear-blend-skinning weights.

    Attributes:
        vertices: (n, 3) rest positions, metres, library frame.
        faces: (m, 3) triangles (may be empty for a point template).
        skeleton: bone tree with rest joints (heads), tails and frames.
        weights: (n, B) CSR, non-negative, rows sum to 1.
        name: a label (``"makehuman/game_engine"`` for the embedded one).
        mirror: (n,) index of each vertex's left/right mirror, or None if unknown.
        shape_model: an optional :class:`ShapeModel` (the embedded body has MakeHuman's macro morphs): the
            correspondence fits the target's body shape with it.
    """

    vertices: np.ndarray
    faces: np.ndarray
    skeleton: Skeleton
    weights: sp.csr_matrix
    name: str = "template"
    mirror: np.ndarray | None = None
    shape_model: ShapeModel | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        V = np.asarray(self.vertices, dtype=np.float64)
        if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0:
            raise ValueError(f"template vertices: expected a non-empty (n, 3) array, got shape {V.shape}")
        if not np.all(np.isfinite(V)):
            raise ValueError("template vertices: contain NaN or infinite values")
        F = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3) if np.size(self.faces) else np.zeros((0, 3), np.int64)
        if len(F) and (F.min() < 0 or F.max() >= len(V)):
            raise ValueError(f"template faces: indices must be in [0, {len(V)}), got [{F.min()}, {F.max()}]")
        self.vertices, self.faces = V, F
        if not isinstance(self.skeleton, Skeleton):
            raise TypeError("template skeleton: expected an o3dskin.skeleton.Skeleton")
        self.weights = normalize_weights(as_weights(self.weights, len(V), self.skeleton.n_bones, "template weights"))
        if self.mirror is not None:
            m = np.asarray(self.mirror, dtype=np.int64)
            if m.shape != (len(V),) or m.min() < 0 or m.max() >= len(V):
                raise ValueError("template mirror: expected (n,) vertex indices")
            self.mirror = m
        if self.shape_model is not None:
            if not isinstance(self.shape_model, ShapeModel):
                raise TypeError("template shape_model: expected an o3dskin.template.ShapeModel")
            if (self.shape_model.vertices.shape[0] != len(V)
                    or self.shape_model.joints.shape[0] != self.skeleton.n_bones):
                raise ValueError(f"template shape_model: expected ({len(V)}, 3, M) vertex and "
                                 f"({self.skeleton.n_bones}, 3, M) joint displacements")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_arrays(cls, vertices, faces, bone_names, parents, joints, weights, *, tails=None, frames=None,
                    name: str = "template", mirror=None) -> "Template":
        """Build a template from plain arrays (joints = rest bone heads, (B, 3)).

        Bones need not be parents-first: they are re-ordered (and weights columns with them).
        Missing tails are placed at the first child's head (leaves: continue the parent's direction).
        """
        names = [str(b) for b in bone_names]
        parents = np.asarray(parents, dtype=np.int64).reshape(-1)
        J = np.asarray(joints, dtype=np.float64)
        B = len(names)
        if parents.shape != (B,) or J.shape != (B, 3):
            raise ValueError(f"template: {B} bone names but parents {parents.shape} and joints {J.shape}")
        order = _parents_first_order(parents)
        inv = np.empty(B, np.int64)
        inv[order] = np.arange(B)
        new_parents = np.array([inv[parents[o]] if parents[o] >= 0 else -1 for o in order])
        J = J[order]
        W = as_weights(weights, len(np.asarray(vertices)), B, "template weights")[:, order]
        if tails is None:
            T = default_tails(new_parents, J)
        else:
            T = np.asarray(tails, dtype=np.float64)[order]
        fr = None if frames is None else np.asarray(frames, dtype=np.float64)[order]
        skel = Skeleton([names[o] for o in order], new_parents, J, T, fr)
        return cls(np.asarray(vertices), np.asarray(faces), skel, W, name=name, mirror=mirror)

    # ------------------------------------------------------------------ derived data
    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def bone_names(self) -> list[str]:
        return self.skeleton.names

    @property
    def joints(self) -> np.ndarray:
        return self.skeleton.heads

    @property
    def parents(self) -> np.ndarray:
        return self.skeleton.parents

    def content_hash(self) -> str:
        """Stable hash of the geometry + weights (for caches)."""
        if "hash" not in self._cache:
            h = hashlib.sha1()
            for a in (self.vertices, self.faces, self.weights.indptr, self.weights.indices, self.weights.data):
                h.update(np.ascontiguousarray(a).tobytes())
            self._cache["hash"] = h.hexdigest()
        return self._cache["hash"]

    def poser(self) -> Poser:
        if "poser" not in self._cache:
            self._cache["poser"] = Poser(self.vertices, self.weights, self.skeleton)
        return self._cache["poser"]

    def pose(self, poses, trans=None) -> np.ndarray:
        """Posed vertices ((F,) n, 3) for AMASS-convention ``poses`` (B, 3) and ``trans`` (3,)."""
        return self.poser().pose(poses, trans)

    def to_open3d(self):
        """The rest surface as an ``open3d.geometry.TriangleMesh`` (or PointCloud if there are no faces)."""
        from ._lazy import open3d
        o3d = open3d()
        if len(self.faces):
            m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                          o3d.utility.Vector3iVector(self.faces.astype(np.int32)))
            m.compute_vertex_normals()
            return m
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.vertices))

    # ------------------------------------------------------------------ files
    def save(self, path) -> None:
        """Save to ``.npz`` (written atomically)."""
        path = Path(path)
        W = self.weights.tocoo()
        data = dict(vertices=self.vertices, faces=self.faces, bone_names=np.array(self.bone_names),
                    parents=self.parents, joints=self.skeleton.heads, tails=self.skeleton.tails,
                    frames=self.skeleton.frames, w_rows=W.row, w_cols=W.col, w_vals=W.data,
                    name=np.array(self.name), mirror=self.mirror if self.mirror is not None else np.zeros(0, np.int64))
        if self.shape_model is not None:
            data.update(shape_vertices=self.shape_model.vertices, shape_joints=self.shape_model.joints)
        atomic_savez(path, data)

    @classmethod
    def load(cls, path) -> "Template":
        """Load a template saved with :meth:`save`."""
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"template file not found: {path}")
        try:
            d = np.load(path, allow_pickle=False)
            n = len(d["vertices"])
            B = len(d["bone_names"])
            W = sp.csr_matrix((d["w_vals"], (d["w_rows"], d["w_cols"])), shape=(n, B))
            skel = Skeleton(list(d["bone_names"]), d["parents"], d["joints"], d["tails"], d["frames"])
            mirror = d["mirror"] if len(d["mirror"]) else None
            sm = ShapeModel(d["shape_vertices"], d["shape_joints"]) if "shape_vertices" in d.files else None
            return cls(d["vertices"], d["faces"], skel, W, name=str(d["name"]), mirror=mirror, shape_model=sm)
        except KeyError as e:
            raise ValueError(f"{path}: not an o3dskin template file (missing {e})") from None
        except (OSError, ValueError) as e:
            if isinstance(e, ValueError) and str(e).startswith(str(path)):
                raise
            raise ValueError(f"{path}: cannot read template: {e}") from None


def default_tails(parents: np.ndarray, heads: np.ndarray) -> np.ndarray:
    """Tail of each bone: its first child's head; leaves continue their parent's direction (10 cm min)."""
    B = len(parents)
    tails = np.empty_like(heads)
    has_child = np.zeros(B, bool)
    for q in range(B - 1, 0, -1):
        p = parents[q]
        tails[p] = heads[q]
        has_child[p] = True
    for q in range(B):
        if not has_child[q] or np.linalg.norm(tails[q] - heads[q]) < 1e-6:
            p = parents[q]
            d = heads[q] - heads[p] if p >= 0 else np.array([0.0, 0.1, 0.0])
            L = np.linalg.norm(d)
            d = d / L if L > 1e-9 else np.array([0.0, 1.0, 0.0])
            tails[q] = heads[q] + d * max(0.5 * L, 0.02)
    return tails


def _parents_first_order(parents: np.ndarray) -> np.ndarray:
    B = len(parents)
    roots = np.flatnonzero(parents < 0)
    if len(roots) != 1:
        raise ValueError(f"template: the skeleton must have exactly one root, found {len(roots)}")
    if np.any(parents >= B):
        raise ValueError("template: parent index out of range")
    children = [[] for _ in range(B)]
    for q, p in enumerate(parents):
        if p >= 0:
            children[p].append(q)
    order, stack = [], [int(roots[0])]
    while stack:
        q = stack.pop()
        order.append(q)
        stack.extend(reversed(children[q]))
    if len(order) != B:
        raise ValueError("template: the parents do not form a tree (cycle or disconnected bones)")
    return np.array(order)


# ======================================================================================================
# the embedded MakeHuman body
# ======================================================================================================
_SHAPE_MODEL_VERSION = "1"


@lru_cache(maxsize=None)
def _template_file_hash() -> str:
    return hashlib.sha1(TEMPLATE_FILE.read_bytes()).hexdigest()


def _shape_model_path(key: tuple) -> Path | None:
    """Where the embedded body's shape model for ``key`` is cached (the cache folder of the spectral bases,
    :func:`o3dskin.basis.default_cache_dir`), keyed by the embedded data's content and ``key``; None if unknown."""
    try:
        from .basis import default_cache_dir

        h = hashlib.sha1(f"{_SHAPE_MODEL_VERSION}|{_template_file_hash()}|{key!r}".encode()).hexdigest()
        return default_cache_dir() / f"shape-model-{h[:24]}.npz"
    except OSError:
        return None


@lru_cache(maxsize=1)
def _makehuman_data() -> dict:
    if not TEMPLATE_FILE.exists():
        raise FileNotFoundError(f"embedded template data missing: {TEMPLATE_FILE} (run tools/build_template.py)")
    with np.load(TEMPLATE_FILE, allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


MACRO_PARAMS = ("gender", "age", "muscle", "weight", "height", "proportions", "african", "asian", "caucasian")
RACE_PARAMS = ("african", "asian", "caucasian")


def _macro_weights(names: np.ndarray, params: dict) -> np.ndarray:
    """MakeHuman macro-modifier weights (piecewise linear per variable, multiplied) for the shipped targets."""
    return _macro_weights_batch(names, np.array([[float(params.get(k, 1.0 if k in RACE_PARAMS else 0.5))
                                                  for k in MACRO_PARAMS]]))[0]


def _macro_weights_batch(names: np.ndarray, P: np.ndarray) -> np.ndarray:
    """:func:`_macro_weights` of many parameter rows ``P`` (N, len(MACRO_PARAMS)) at once: (N, targets)."""
    P = np.asarray(P, dtype=np.float64).reshape(-1, len(MACRO_PARAMS))
    g, a, m, w, h, p = P[:, :6].T
    race = P[:, 6:9]
    tot = race.sum(1, keepdims=True)
    race = np.where(tot > 0, race / np.where(tot > 0, tot, 1.0), 1.0 / 3.0)
    wr = dict(zip(RACE_PARAMS, race.T))
    wg = {"female": 1.0 - g, "male": g}
    t = (a - 0.5) / 0.5
    wa = {"young": 1.0 - t, "old": t}

    def tri(x, lo, mid, hi):
        return {lo: np.maximum(0.0, 1.0 - 2.0 * x), mid: 1.0 - np.abs(2.0 * x - 1.0), hi: np.maximum(0.0, 2.0 * x - 1.0)}

    wm = tri(m, "minmuscle", "averagemuscle", "maxmuscle")
    ww = tri(w, "minweight", "averageweight", "maxweight")
    wh = {"minheight": np.maximum(0.0, 1.0 - 2.0 * h), "maxheight": np.maximum(0.0, 2.0 * h - 1.0)}
    wp = {"uncommonproportions": np.maximum(0.0, 1.0 - 2.0 * p), "idealproportions": np.maximum(0.0, 2.0 * p - 1.0)}
    out = np.zeros((len(P), len(names)))
    for i, full in enumerate(names):
        kind, _, rest = str(full).rpartition("/")
        parts = rest.split("-")
        if parts[0] in wr:  # ethnic target: race x gender x age
            out[:, i] = wr[parts[0]] * wg[parts[1]] * wa[parts[2]]
            continue
        if kind == "":
            parts = parts[1:]  # drop "universal"
        gw = wg[parts[0]] * wa[parts[1]] * wm[parts[2]] * ww[parts[3]]
        if kind == "height":
            gw = gw * wh[parts[4]]
        elif kind == "proportions":
            gw = gw * wp[parts[4]]
        out[:, i] = gw
    return out


class MakeHumanModel:
    """The embedded MakeHuman body as a shape model: ``MakeHumanModel("game_engine").template(weight=0.8)``.

    Macro parameters are in [0, 1] like MakeHuman's sliders: gender (0 female, 1 male), age (0.5 = 25 years,
    1 = 90 years; adults only), muscle, weight, height, proportions (0.5 = average), and the ethnic mix african,
    asian, caucasian (normalised to sum 1; equal by default).
    """

    _shape_models: dict = {}

    def __init__(self, rig: str = "game_engine"):
        if rig not in RIG_NAMES:
            raise ValueError(f"unknown rig {rig!r}; choose one of {', '.join(RIG_NAMES)}")
        d = _makehuman_data()
        self.rig = rig
        self.base_vertices = d["vertices"]
        self.faces = d["faces"].astype(np.int64)
        self.anchors = d["anchors"]
        self.n = len(self.base_vertices)
        n_ext = self.n + len(self.anchors)
        self.names = [str(s) for s in d[f"{rig}/names"]]
        self.parents = d[f"{rig}/parents"].astype(np.int64)
        self.roll = d[f"{rig}/roll"]
        B = len(self.names)
        self.head_reg = sp.csr_matrix((d[f"{rig}/head_vals"], (d[f"{rig}/head_rows"], d[f"{rig}/head_cols"])), shape=(B, n_ext))
        self.tail_reg = sp.csr_matrix((d[f"{rig}/tail_vals"], (d[f"{rig}/tail_rows"], d[f"{rig}/tail_cols"])), shape=(B, n_ext))
        self.weights = normalize_weights(sp.csr_matrix(
            (d[f"{rig}/w_vals"].astype(np.float64), (d[f"{rig}/w_rows"], d[f"{rig}/w_cols"].astype(np.int64))), shape=(self.n, B)))
        self.mirror = d["mirror"].astype(np.int64)
        self._shape_names = d["shape/names"]
        self._shape_coeffs = d["shape/coeffs"].astype(np.float64)
        self._shape_basis = np.multiply(d["shape/basis_q"], d["shape/basis_scale"][:, None], dtype=np.float64)

    def shape_points(self, **params) -> np.ndarray:
        """Body vertices followed by joint anchors ((n + H), 3) for the given macro parameters."""
        unknown = set(params) - set(MACRO_PARAMS)
        if unknown:
            raise ValueError(f"unknown shape parameter(s) {sorted(unknown)}; use {', '.join(MACRO_PARAMS)}")
        full = {k: 0.5 for k in MACRO_PARAMS}
        for k, v in params.items():
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"shape parameter {k}: expected a number in [0, 1], got {v!r}") from None
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"shape parameter {k}: expected a number in [0, 1], got {v}")
            full[k] = v
        if full["age"] < 0.5:
            raise ValueError("shape parameter age: only adults are shipped (age in [0.5, 1])")
        wts = _macro_weights(self._shape_names, full)
        delta = (wts @ self._shape_coeffs) @ self._shape_basis
        pts = np.concatenate([self.base_vertices, self.anchors]) + delta.reshape(-1, 3)
        # keep the feet on the floor
        pts[:, 1] -= pts[: self.n, 1].min()
        return pts

    def shape_model(self, n_samples: int = 4000, min_rms: float = 5e-4, seed: int = 0, **params) -> ShapeModel:
        """The macro morphs as a whitened linear model about the body of ``params``: the principal directions of
        the displacements of bodies drawn uniformly over the sliders' whole (adult) range, scaled by their spread
        about this body; directions whose rms displacement is under ``min_rms`` metres are dropped."""
        key = (self.rig, n_samples, min_rms, seed, tuple(sorted(params.items())))
        cache = MakeHumanModel._shape_models  # shared by every model object: load_template() builds a new one
        if key in cache:
            return cache[key]
        # ... and, for the embedded body itself (every command's template), on disk: every fresh process would spend
        # 0.06-0.4 s on it (0.4 s where its BLAS threads meet other work, as at a command's start). Other bodies'
        # models (5 MB each) are not written: a caller may make thousands of bodies
        path = None if params else _shape_model_path(key)
        if path is not None and path.exists():
            try:
                with np.load(path, allow_pickle=False) as z:
                    cache[key] = ShapeModel(z["vertices"], z["joints"])
                return cache[key]
            except Exception:  # noqa: BLE001 - a corrupt cache file is recomputed
                pass
        base = {k: 0.5 for k in MACRO_PARAMS}
        base.update({k: float(v) for k, v in params.items()})
        rng = np.random.default_rng(seed)
        U = rng.random((n_samples, len(MACRO_PARAMS)))
        U[:, MACRO_PARAMS.index("age")] = 0.5 + 0.5 * U[:, MACRO_PARAMS.index("age")]
        W = _macro_weights_batch(self._shape_names, U)
        beta = W @ self._shape_coeffs - _macro_weights(self._shape_names, base) @ self._shape_coeffs
        # principal directions of the displacements themselves (not of the non-orthogonal coefficients), through
        # the Gram matrix of the stored basis: G = L L^T, eigenvectors of L^T cov L
        Bs = self._shape_basis
        L = np.linalg.cholesky(Bs @ Bs.T + 1e-12 * np.eye(len(Bs)))
        ev, vec = np.linalg.eigh(L.T @ (beta.T @ beta / n_samples) @ L)
        ev, vec = ev[::-1].clip(0.0), vec[:, ::-1]
        m = max(1, int(np.sum(np.sqrt(ev / (Bs.shape[1] // 3)) >= min_rms)))
        D = (np.linalg.solve(L.T, vec[:, :m] * np.sqrt(ev[:m])).T @ Bs).reshape(m, -1, 3)  # (m, n + H, 3)
        Dv = np.ascontiguousarray(np.transpose(D[:, : self.n], (1, 2, 0)))  # (as it is read back from disk)
        Dj = (self.head_reg @ np.transpose(D, (1, 2, 0)).reshape(D.shape[1], -1)).reshape(-1, 3, m)  # (B, 3, m)
        cache[key] = ShapeModel(Dv, Dj)
        if path is not None:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                atomic_savez(path, dict(vertices=Dv, joints=Dj))
            except (OSError, ValueError):  # (no usable cache folder: computed again next time)
                pass
        return cache[key]

    def skeleton_for(self, ext_points: np.ndarray) -> Skeleton:
        heads = self.head_reg @ ext_points
        tails = self.tail_reg @ ext_points
        C = BLENDER_TO_LIB
        frames = C @ bone_frame_from_roll(heads @ C, tails @ C, self.roll)
        return Skeleton(self.names, self.parents, heads, tails, frames)

    def template(self, with_shape_model: bool = True, **params) -> Template:
        """A rigged template of the given body shape (defaults: the average body), with the macro morphs about it
        as its :attr:`Template.shape_model` unless ``with_shape_model=False``."""
        pts = self.shape_points(**params)
        skel = self.skeleton_for(pts)
        label = "makehuman/" + self.rig
        if params:
            label += "(" + ",".join(f"{k}={float(v):g}" for k, v in sorted(params.items())) + ")"
        return Template(pts[: self.n], self.faces, skel, self.weights, name=label, mirror=self.mirror,
                        shape_model=self.shape_model(**params) if with_shape_model else None)


def load_template(name: str = "makehuman", rig: str = "game_engine") -> Template:
    """The embedded template (``name="makehuman"``, ``rig`` one of game_engine / cmu_mb / mixamo), or a file.

    ``name`` may also be a path to a template ``.npz`` saved with :meth:`Template.save`, or a rigged ``.glb``.
    """
    if name in ("makehuman", "default", None):
        return MakeHumanModel(rig).template()
    p = Path(name)
    if p.suffix.lower() == ".npz":
        return Template.load(p)
    if p.suffix.lower() in (".glb", ".gltf"):
        from .gltf import read_rigged_glb  # noqa: WPS433 (optional module)

        rig_data = read_rigged_glb(p)
        return Template(rig_data.vertices, rig_data.faces, rig_data.skeleton, rig_data.weights, name=p.stem)
    if name in RIG_NAMES:
        return MakeHumanModel(name).template()
    raise ValueError(f"unknown template {name!r}: use 'makehuman' (rigs: {', '.join(RIG_NAMES)}), a template .npz "
                     "or a rigged .glb")
