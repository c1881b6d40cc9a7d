"""The rigged target: one object for everything o3dskin learns about a target, and :func:`rig` that builds it.

``rig(target)`` runs the whole pipeline — clean the input, correspondence (:mod:`o3dskin.correspondence`),
skinning weights (:mod:`o3dskin.weights`), skeleton (:mod:`o3dskin.skeleton_transfer`), rest pose
(:mod:`o3dskin.restpose`) — and returns a :class:`RiggedTarget` in the input's point order.

File format (``.npz``; keys of issue 5, input point order kept):
``bone_names`` (B), ``parents`` (B), ``weights`` (n, B), ``joints`` (B, 3: joint heads in the input's pose and
frame), ``rest_points`` (n, 3: the points in the template's rest pose and frame), ``rest_joints`` (B, 3), ``pose``
(B, 3) and ``trans`` (3) (the recovered pose, library convention: posing ``rest_points`` with it gives the input),
``template_points`` (n, 3: the template rest-surface point each input point maps to), ``faces`` (m, 3, empty for
point clouds), ``confidence`` (n); plus ``points`` (n, 3, the input), ``rest_tails``, ``rest_frames`` (B, 3 / B, 3, 3)
and ``template`` (its name).
"""
from __future__ import annotations

import os
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from .lbs import Poser, as_weights
from .skeleton import Skeleton, forward_kinematics


class UnreliableCorrespondenceWarning(UserWarning):
    """:func:`rig` found the automatic correspondence unreliable, as a whole or on a limb (see
    :attr:`o3dskin.correspondence.Correspondence.reliable` and ``doubtful_parts``); the rig is returned all the
    same."""


REQUIRED_KEYS = ("bone_names", "parents", "weights", "joints", "rest_points", "rest_joints", "pose", "trans",
                 "template_points", "faces", "confidence")


@dataclass
class RiggedTarget:
    """A target made ready to animate (all arrays in the input's point order, metres, library frame)."""

    points: np.ndarray
    faces: np.ndarray
    weights: sp.csr_matrix
    bone_names: list[str]
    parents: np.ndarray
    joints: np.ndarray
    rest_points: np.ndarray
    rest_joints: np.ndarray
    pose: np.ndarray
    trans: np.ndarray
    template_points: np.ndarray
    confidence: np.ndarray
    rest_tails: np.ndarray | None = None
    rest_frames: np.ndarray | None = None
    template: str = ""
    info: dict = field(default_factory=dict)
    _poser: Poser | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, np.float64)
        n = len(self.points)
        self.faces = np.asarray(self.faces, np.int64).reshape(-1, 3) if np.size(self.faces) else np.zeros((0, 3), np.int64)
        self.bone_names = [str(b) for b in self.bone_names]
        B = len(self.bone_names)
        self.parents = np.asarray(self.parents, np.int64)
        self.weights = as_weights(self.weights, n, B, "rig weights")
        for name, shape in (("joints", (B, 3)), ("rest_points", (n, 3)), ("rest_joints", (B, 3)), ("pose", (B, 3)),
                            ("trans", (3,)), ("template_points", (n, 3)), ("confidence", (n,))):
            a = np.asarray(getattr(self, name), np.float64)
            if a.shape != shape:
                raise ValueError(f"rigged target {name}: expected shape {shape}, got {a.shape}")
            setattr(self, name, a)

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def is_mesh(self) -> bool:
        return len(self.faces) > 0

    @property
    def skeleton(self) -> Skeleton:
        """The target's own rest skeleton (template bone tree, the target's joints and bone lengths)."""
        tails = self.rest_tails
        if tails is None:
            from .template import default_tails

            tails = default_tails(self.parents, self.rest_joints)
        return Skeleton(self.bone_names, self.parents, self.rest_joints, tails, self.rest_frames)

    def poser(self) -> Poser:
        if self._poser is None:
            self._poser = Poser(self.rest_points, self.weights, self.skeleton)
        return self._poser

    def pose_points(self, poses, trans=None) -> np.ndarray:
        """The target's points ((F,) n, 3) in any pose of its rest skeleton."""
        return self.poser().pose(poses, trans)

    def posed_joints(self, poses, trans=None) -> np.ndarray:
        G, _ = forward_kinematics(self.parents, self.rest_joints, poses, trans)
        return G[..., :3, 3]

    # ------------------------------------------------------------------ files
    def save(self, path) -> Path:
        """Write ``.npz`` atomically (no half-written file on error)."""
        path = Path(path)
        if path.suffix.lower() != ".npz":
            raise ValueError(f"{path}: a rigged target is saved as .npz (use o3dskin.gltf for .glb)")
        data = dict(bone_names=np.array(self.bone_names), parents=self.parents,
                    weights=self.weights.toarray().astype(np.float32), joints=self.joints,
                    rest_points=self.rest_points, rest_joints=self.rest_joints, pose=self.pose, trans=self.trans,
                    template_points=self.template_points, faces=self.faces, confidence=self.confidence,
                    points=self.points, template=np.array(self.template))
        if self.rest_tails is not None:
            data["rest_tails"] = self.rest_tails
        if self.rest_frames is not None:
            data["rest_frames"] = self.rest_frames
        from ._io import atomic_savez

        atomic_savez(path, data)
        return path

    @classmethod
    def load(cls, path) -> "RiggedTarget":
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"rig file not found: {path}")
        try:
            d = np.load(path, allow_pickle=False)
        except Exception as e:  # noqa: BLE001 - any unreadable file
            raise ValueError(f"{path}: not a readable .npz file ({e})") from None
        missing = [k for k in REQUIRED_KEYS if k not in d.files]
        if missing:
            raise ValueError(f"{path}: not an o3dskin rig file (missing {', '.join(missing)})")
        W = sp.csr_matrix(d["weights"].astype(np.float64))
        pts = d["points"] if "points" in d.files else None
        if pts is None:
            # posing the rest points reproduces the input
            G, A = forward_kinematics(d["parents"], d["rest_joints"], d["pose"], d["trans"])
            from .lbs import lbs

            pts = lbs(d["rest_points"], W, A)
        return cls(points=pts, faces=d["faces"], weights=W, bone_names=list(d["bone_names"]), parents=d["parents"],
                   joints=d["joints"], rest_points=d["rest_points"], rest_joints=d["rest_joints"], pose=d["pose"],
                   trans=d["trans"], template_points=d["template_points"], confidence=d["confidence"],
                   rest_tails=d["rest_tails"] if "rest_tails" in d.files else None,
                   rest_frames=d["rest_frames"] if "rest_frames" in d.files else None,
                   template=str(d["template"]) if "template" in d.files else "")


def _scatter(shape, values: np.ndarray) -> np.ndarray:
    """Values of the cleaned shape's points -> the user's input order (dropped points take their nearest kept
    point's value)."""
    inv = getattr(shape, "inverse_map", None)
    if inv is None:
        return values
    inv = np.asarray(inv)
    if np.any(inv < 0):
        raise ValueError("target: some input points are not finite; remove them before rigging")
    return values[inv]


SKELETON_METHODS = ("auto", "registration", "functional", "p2p")


def registered_joints(template, corr) -> np.ndarray:
    """Target joints from the registration: the template's joint regressor on its body-adapted rest shape,
    carried by each bone's posed transform."""
    from .skeleton_transfer import joint_regressor

    if getattr(corr, "registered_joints", None) is not None:
        return np.asarray(corr.registered_joints, dtype=np.float64)
    V = corr.adapted_vertices if corr.adapted_vertices is not None else template.vertices
    rest = joint_regressor(template) @ V  # the adapted body's own joints (the registration's skeleton)
    G, _ = forward_kinematics(template.parents, rest, corr.pose, corr.trans)
    return float(getattr(corr, "scale", 1.0)) * G[:, :3, 3]


def skeleton_joints(template, shape, corr, method: str = "auto") -> np.ndarray:
    """The target's joints (B, 3) by ``method`` (:data:`SKELETON_METHODS`). ``auto`` (rig()'s default): the ring
    regressor carried through the map (``functional``) where the map is known vertex for vertex (a target with the
    template's triangulation: exact for any pose of the template's body), else the registered, body-adapted
    template's own joints (``registration``), where a registration is at hand (else ``functional``).

    Why: through an estimated map, the ring regressor amplifies the map's and the sampling's small errors — a knee
    is an affine combination of its ring with coefficients up to +-38 (exact for the template's body shapes), a
    regressor without that exactness puts knees 45 mm off — while the registration places the body's joints
    with its pose and shape model: on the benchmark's 23 remeshed and cloud targets mapped well, 10.9 mm mean /
    42.3 mm max against 11.6 / 51.9 (knees 8-10 against 23 mm; the fingers 0-6 mm worse)."""
    from .skeleton_transfer import transfer_skeleton

    if method not in SKELETON_METHODS:
        raise ValueError(f"unknown skeleton method {method!r}; choose one of {', '.join(SKELETON_METHODS)}")
    if method == "auto":
        exact = str(getattr(corr, "info", {}).get("shared_triangulation", "")).startswith("used")
        has_reg = getattr(corr, "registered_joints", None) is not None or \
            getattr(corr, "adapted_vertices", None) is not None
        method = "registration" if has_reg and not exact else "functional"
    if method == "registration":
        return registered_joints(template, corr)
    return transfer_skeleton(template, shape, corr, method=method)


def rig(target, template=None, *, method: str = "refined", landmarks=None, seed: int = 0, progress=None,
        rest_mode: str = "schedule", skeleton_method: str = "auto", shared_topology: bool = True,
        hand_search: bool = True, cleaned=None) -> RiggedTarget:
    """Rig ``target`` (a path, an Open3D mesh / point cloud, an (n, 3) array, (points, faces), a Shape) with
    ``template`` (default: the embedded MakeHuman body with the game_engine rig).

    Stages: clean -> correspondence -> weights (``method``) -> skeleton -> rest pose.
    ``skeleton_method``: ``auto`` (default, :func:`skeleton_joints`: ``functional`` for a map known vertex for
    vertex, else ``registration``), ``functional`` (the seed's ring regressor carried through the functional map,
    ~0.5 s on a 60k-point cloud), ``p2p`` (the regressor through the point-to-point map) or ``registration``
    (the registered, body-adapted template's own joints, free); errors of each in docs/benchmarks_rig.md.
    ``shared_topology``: a mesh with the template's own vertices and triangles is mapped vertex for vertex
    (:func:`o3dskin.correspondence.correspond`); ``False``: the automatic map for it too. ``hand_search``
    (default on here, off in :func:`o3dskin.correspondence.correspond`): each registered hand tried turned about
    its wrist and kept turned where the target says so (better hands and fingers on scans; ~0.3-0.6 s), and
    an arm that leaves the target near its shoulder unexplained posed afresh.
    ``cleaned``: ``target`` already cleaned (:func:`o3dskin.geometry.clean` of it, defaults), e.g. while other
    start-up work ran (the command line cleans a point cloud in a forked process while Open3D loads).
    ``progress(stage_index, n_stages, name)`` is called between stages. An automatic correspondence whose
    registered template explains the target poorly (:attr:`o3dskin.correspondence.Correspondence.reliable`),
    or one whose head, arm or leg it explains poorly (``doubtful_parts``), raises an
    :class:`UnreliableCorrespondenceWarning` naming the doubtful limbs; the rig is returned all the same.
    """
    from .basis import _blas_single_thread
    from .correspondence import DOUBTFUL_PART_CONFIDENCE, RELIABLE_CONFIDENCE, correspond
    from .geometry import Shape, as_shape, clean, load_geometry
    from .restpose import recover_rest_pose, scaled_rest_joints, unpose
    from .skeleton_transfer import surface_markers
    from .template import Template, load_template
    from .weights import METHODS, transfer_weights

    if skeleton_method not in SKELETON_METHODS:
        raise ValueError(f"unknown skeleton method {skeleton_method!r}; choose one of {', '.join(SKELETON_METHODS)}")
    if method not in METHODS:
        raise ValueError(f"unknown weight-transfer method {method!r}; choose one of {', '.join(METHODS)}")
    tpl = template if isinstance(template, Template) else load_template(template or "makehuman")
    stages = ("clean", "correspondence", "weights", "skeleton", "rest pose")

    def step(i):
        if progress:
            progress(i, len(stages), stages[i - 1] if i else "")

    if isinstance(target, (str, os.PathLike)):
        raw = load_geometry(target)
    else:
        raw = as_shape(target)
    if cleaned is None:
        shape = clean(raw)
    else:
        shape = cleaned
        im = getattr(shape, "index_map", None)
        if not isinstance(shape, Shape) or shape.normals is None or im is None or \
                (len(im) and int(np.max(im)) >= raw.n_points) or shape.is_mesh != raw.is_mesh:
            raise ValueError("cleaned: expected o3dskin.geometry.clean(target) (a cleaned Shape of this target)")
    step(1)
    corr = correspond(tpl, shape, landmarks=landmarks, seed=seed, shared_topology=shared_topology,
                      hand_search=hand_search)
    doubts = corr.describe_doubts()
    advice = "check the result (o3dskin render / view) or pass landmarks"
    if not corr.reliable:
        warnings.warn(UnreliableCorrespondenceWarning(
            f"the automatic correspondence looks unreliable (mean confidence {corr.mean_confidence:.2f} < "
            f"{RELIABLE_CONFIDENCE}): a limb may be labelled wrong or the body mapped upside down"
            + (f"; doubtful: {doubts}" if doubts else "") + f"; {advice}"), stacklevel=2)
    elif doubts:
        warnings.warn(UnreliableCorrespondenceWarning(
            f"part of the automatic correspondence looks unreliable: {doubts} (confidence < "
            f"{DOUBTFUL_PART_CONFIDENCE}, or a pose that fits poorly) may be labelled or placed wrong; {advice}"),
            stacklevel=2)
    step(2)
    # the weights are needed only to un-pose: they are transferred on a second thread while the skeleton and
    # rest pose are solved (numpy, SciPy and the KD-trees release the GIL; BLAS kept to one thread each)
    with _blas_single_thread(), ThreadPoolExecutor(max_workers=1) as pool:
        weights = pool.submit(transfer_weights, tpl, shape, corr, method=method)
        joints = skeleton_joints(tpl, shape, corr, skeleton_method)
        # start from the registration's pose; its translation is re-expressed for the fit's bone-length-scaled
        # skeleton (the registration's own is in the frame of its global scale)
        trans0 = joints[0] - scaled_rest_joints(tpl.skeleton, joints)[0]
        # surface markers (the target grouped by the template region it maps to) pin the twists the joints
        # leave free
        markers = surface_markers(tpl, shape.points, corr)
        pose, trans, info = recover_rest_pose(tpl, joints, mode=rest_mode, init=(corr.pose, trans0),
                                              markers=markers)
        W = weights.result()
    step(3)
    step(4)
    # the fitted joints: the weightless placement handle (game_engine's floor "Root") then agrees with the pose
    joints = np.asarray(info.get("joints", joints))
    rest_points, rest_joints = unpose(shape.points, W, tpl.skeleton, pose, trans, joints=joints)
    step(5)
    rest_skel = tpl.skeleton.with_joints(rest_joints)
    return RiggedTarget(points=raw.points, faces=raw.faces if raw.is_mesh else np.zeros((0, 3)),
                        weights=_scatter(shape, sp.csr_matrix(W)),
                        bone_names=tpl.bone_names, parents=tpl.parents, joints=joints,
                        rest_points=_scatter(shape, rest_points), rest_joints=rest_joints, pose=pose, trans=trans,
                        template_points=_scatter(shape, corr.template_points),
                        confidence=_scatter(shape, corr.confidence), rest_tails=rest_skel.tails,
                        rest_frames=rest_skel.frames, template=tpl.name,
                        info=dict(correspondence=corr.info, rest_pose=info))
