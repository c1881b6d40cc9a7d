"""Automatic template -> target correspondence: point-to-point map, surface embedding, functional map.

No user input needed (optional landmark pairs). In order (details in :func:`correspond`):

1. geodesic extremities of the target (heat method, potpourri3d, on meshes; on point clouds shortest paths in
   a neighbourhood graph cut between touching sheets) labelled head / hands / feet by their geodesic distance
   matrix and area profiles, as several hypotheses (left/right mirrors, feet sided independently, one tip
   allowed to be wrong, head and feet only, head and hands only);
2. for each hypothesis, geodesic *rings* around the tips (level sets of the distance, measured in each limb's
   own length) paired with the template's: their centroids lie on the limb axes, so an LBS pose + scale fit to
   them places every limb without front/back ambiguity;
3. a quick surface registration ranks the hypotheses (a mirrored labelling is a body facing backwards: it
   cannot fit), the best are registered in full (:class:`o3dskin.fitting.LBSRegistration`: pose, global
   scale, low-frequency rest-shape displacement with joints that follow it);
   the winner meets its relatives (mirror, feet or hands swapped) in a facing test with a plausible body shape
   only;
4. every target point is embedded on the template's rest surface through the closest point of the registered
   template (triangle + barycentric), with a confidence; the functional map ``C`` is that point map's,
   ``Phi_S^T M_S Phi_T[p2p]``, in the bases computed on first access;
5. second looks: labellings that dropped a hand (started hanging down) registered again with it kept; a
   doubtfully explained map's three runner-ups; for a map that explains hardly anything, a labelling read off a
   registration started from the principal axes alone. The best explained target (mean confidence) wins;
6. the winner's registration gets a few last steps pairing target points with the template only (no template
   vertex pulled into a hole of the scan), and the target is embedded again.

A mesh that shares the template's triangulation skips all of it: its vertex i is the template's vertex i.
"""
from __future__ import annotations

import itertools
import os
from dataclasses import dataclass, field
from functools import partial

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ._parallel import call as _call
from ._parallel import fork_chain, fork_map, fork_map_ahead
from .fitting import LBSRegistration
from .geometry import _cross, _lo_hi, _query_self, _rowdot, _rownorm
from .template import Template

TIP_ROLES = ("head", "hand_l", "hand_r", "foot_l", "foot_r")
# mean confidence below which a correspondence is reported unreliable: the benchmark's 72 maps score 0.82-0.98
# where they are right (mean error below 3.5 cm), 0.70-0.75 where 5-7 cm off; earlier code's upside-down or
# 8+ cm maps scored 0.07-0.54
RELIABLE_CONFIDENCE = 0.6
# mean confidence of a limb (head, an arm, a leg) below which it is reported doubtful: on the benchmark's 72
# cases 2 limbs scored below it, both more than 5 cm off (11 limbs were; at 0.5: 4 below, all of them off, and a
# right one at 0.50; the second look at each dropped hand has since fixed one of the two); the reliable real characters' heads score 0.48-0.49 (stylised hair: mapped right). Hands
# are not judged: fingers explain less even where they are mapped right
DOUBTFUL_PART_CONFIDENCE = 0.45
# the arm search's rigid score (x the target's diagonal) of a registered arm above which it is reported doubtful:
# of 84 remeshes and clouds mapped with the hand search 6 arms scored above it, 5 of them (or their hands) 9-57 cm
# off where their part confidence (>= 0.48) named none (the sixth, 1 cm off, has its hand 5 cm off); none of the
# other arms did
DOUBTFUL_ARM_POSE = 0.035
JUDGED_PARTS = ("head", "arm_l", "arm_r", "leg_l", "leg_r")
_PART_NAMES = {"head": "the head", "arm_l": "the left arm", "arm_r": "the right arm", "leg_l": "the left leg",
               "leg_r": "the right leg", "hand_l": "the left hand", "hand_r": "the right hand", "torso": "the torso"}


class HeatGeodesics:
    """Geodesic distances from sources by the heat method (precomputed once per shape)."""

    def __init__(self, points: np.ndarray, faces: np.ndarray | None):
        import potpourri3d as pp3d

        self.is_mesh = faces is not None and len(faces) > 0
        self.solver = pp3d.MeshHeatMethodDistanceSolver(points, faces) if self.is_mesh else \
            pp3d.PointCloudHeatSolver(points)

    def __call__(self, src: int) -> np.ndarray:
        return self.solver.compute_distance(int(src))


class SheetGeodesics:
    """Geodesic distances on a point cloud as shortest paths in its k-nearest-neighbour graph, without the edges
    that join two sheets of surface.

    Where a hand rests on a thigh the two surfaces are a few millimetres apart: every neighbourhood-based
    operator (the point-cloud Laplacian of the heat method included) joins them, the hand stops being an
    extremity and the distances shortcut through it.  An edge between two points of *different* sheets either
    joins normals that disagree (palm facing thigh) or leaves the tangent plane (the back of the hand above the
    thigh), so keeping only edges with ``n_i . n_j > min_cos`` and ``|n . e| / |e| < max_offset`` at both ends
    separates them.  Shortest paths in that graph are within a few percent of the heat method's distances.
    ``keep``: the points of the graph's largest connected component (the others get no distances).
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray, k: int = 12, min_cos: float = -0.2,
                 max_offset: float = 0.8):
        from scipy.sparse.csgraph import connected_components

        P = np.asarray(points, float)
        N = np.asarray(normals, float)
        k = int(min(k, len(P) - 1))
        d, nb = _query_self(P, k + 1)
        i = np.repeat(np.arange(len(P)), k)
        j = nb[:, 1:].ravel()
        w = d[:, 1:].ravel()
        e = (P[j] - P[i]) / np.maximum(w, 1e-12)[:, None]
        ok = ((np.einsum("ij,ij->i", N[i], N[j]) > min_cos) & (np.abs(np.einsum("ij,ij->i", e, N[i])) < max_offset)
              & (np.abs(np.einsum("ij,ij->i", e, N[j])) < max_offset) & (w > 0))
        G = sp.csr_matrix((w[ok], (i[ok], j[ok])), shape=(len(P), len(P)))
        G = G.maximum(G.T).tocsr()
        _, lab = connected_components(G, directed=False)
        self.keep = np.flatnonzero(lab == np.argmax(np.bincount(lab)))
        self.graph = G[self.keep][:, self.keep].tocsr()

    def __call__(self, src: int) -> np.ndarray:
        """Distances from ``src`` (an index into ``keep``) to every kept point."""
        from scipy.sparse.csgraph import dijkstra

        return dijkstra(self.graph, directed=False, indices=int(src))


class MeshGraphGeodesics:
    """Geodesic distances between a sample of a large mesh's vertices, along the mesh: every vertex joins the
    region of the sample vertex nearest it along the mesh's edges (one multi-source Dijkstra), and the sample
    points of regions that meet (or meet a common region) are joined by their straight distance. The mesh's
    connectivity decides which regions meet — limbs that touch stay apart, as on the mesh itself — and each source
    then costs a Dijkstra on the sample's small graph. For meshes whose quadric decimation (Open3D) would take
    seconds: 1.4 s for a 54k-vertex body, 7 s for a 214k one."""

    def __init__(self, points: np.ndarray, faces: np.ndarray, sample: np.ndarray):
        from scipy.sparse.csgraph import dijkstra

        from .geometry import _unique_edges

        n, m = len(points), len(sample)
        e = _unique_edges(faces, n)[0]
        w = np.maximum(np.linalg.norm(points[e[:, 0]] - points[e[:, 1]], axis=1), 1e-12)
        G = sp.csr_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n))
        sample = np.asarray(sample, np.int64)
        _, _, src = dijkstra(G, directed=False, indices=sample, return_predecessors=True, min_only=True)
        pos = np.full(n, -1, np.int64)
        pos[sample] = np.arange(m)
        self.region = pos[src]  # (n,) the sample point each vertex is nearest along the mesh
        ra, rb = self.region[e[:, 0]], self.region[e[:, 1]]
        cross = ra != rb
        meet = sp.csr_matrix((np.ones(int(cross.sum())), (ra[cross], rb[cross])), shape=(m, m))
        meet = ((meet + meet.T) > 0).astype(np.float64)
        # the regions that meet and those one region apart, joined by the straight distance of their sample points
        # (paths along a regular grid's edges, or between its regions alone, run up to 41% long on its diagonals)
        near = sp.triu(meet + meet @ meet, k=1).tocoo()
        lo, hi = near.row, near.col
        chord = np.maximum(np.linalg.norm(points[sample[lo]] - points[sample[hi]], axis=1), 1e-12)
        self.graph = sp.csr_matrix((chord, (lo, hi)), shape=(m, m))

    def __call__(self, src: int) -> np.ndarray:
        """Distances from sample point ``src`` (an index into the sample) to every sample point."""
        from scipy.sparse.csgraph import dijkstra

        return dijkstra(self.graph, directed=False, indices=int(src))


def geodesic_tips(geo, n_points: int, n_tips: int = 5, seed: int = 0):
    """Extremities by geodesic farthest-point sampling (``geo``: a :class:`HeatGeodesics` or
    :class:`SheetGeodesics`); returns (indices, (n_tips, n) distance fields)."""
    rng = np.random.default_rng(seed)
    d0 = geo(int(rng.integers(n_points)))
    first = int(np.argmax(d0))
    tips = [first]
    fields = [geo(first)]
    mind = fields[0].copy()
    while len(tips) < n_tips:
        nxt = int(np.argmax(mind))
        tips.append(nxt)
        f = geo(nxt)
        fields.append(f)
        mind = np.minimum(mind, f)
    return np.array(tips), np.array(fields)


def settled_head(head_field: np.ndarray, feet_fields: np.ndarray, extent: float, reach: float = 0.15) -> int:
    """The point of the head farthest (geodesically) from the feet, within ``reach`` x ``extent`` (the largest
    tip-to-tip distance) of the head tip found: where farthest-point sampling lands on the head depends on the
    pose (with the hands raised by it, the chin or a pocket of the face), the top of the head does not."""
    near = np.flatnonzero(head_field < reach * extent)
    score = np.min(feet_fields[:, near], axis=0)
    return int(near[np.argmax(np.where(np.isfinite(score), score, -np.inf))])


def template_tips(template: Template) -> dict[str, int]:
    """Template vertex at each tip: the vertex farthest along the bone chain's end (head top, hands, feet)."""
    s = template.skeleton
    names = [n.lower() for n in s.names]
    W = template.weights
    out = {}

    def find(pred):
        return [q for q, n in enumerate(names) if pred(n)]

    def tip_for(bones, direction_from):
        cols = np.asarray(W[:, bones].sum(1)).ravel()
        cand = np.flatnonzero(cols > 0.5)
        if len(cand) == 0:
            return None
        d = np.linalg.norm(template.vertices[cand] - direction_from, axis=1)
        return int(cand[np.argmax(d)])

    pelvis = s.heads[[q for q in range(s.n_bones) if len(s.children[q]) >= 3][0]] if any(
        len(c) >= 3 for c in s.children) else s.heads[0]
    head = find(lambda n: "head" in n and "end" not in n)
    if head:
        out["head"] = tip_for(s.descendants(head[0]).tolist(), pelvis)
    for side, sgn in (("l", 1), ("r", -1)):
        hands = [q for q in find(lambda n: "hand" in n and not any(f in n for f in ("index", "thumb", "finger", "middle", "ring", "pinky"))) if np.sign(s.heads[q, 0]) == sgn]
        feet = [q for q in find(lambda n: "foot" in n) if np.sign(s.heads[q, 0]) == sgn]
        if hands:
            out[f"hand_{side}"] = tip_for(s.descendants(hands[0]).tolist(), pelvis)
        if feet:
            out[f"foot_{side}"] = tip_for(s.descendants(feet[0]).tolist(), pelvis)
    missing = [r for r in TIP_ROLES if out.get(r) is None]
    if missing:
        raise ValueError(f"template: cannot find the tip bones {missing} by name (head, hand, foot)")
    return {r: out[r] for r in TIP_ROLES}


_PROFILE_RADII = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3)


def tip_areas(fields: np.ndarray, mass: np.ndarray, radii=_PROFILE_RADII) -> np.ndarray:
    """Area profile of each tip: the share of the surface within geodesic ``r * sqrt(area)`` of it, for each
    ``r`` in ``radii`` -> (n_tips, len(radii)). The head is the big round blob at every radius; a hand fused with
    a thigh looks like a hand close to it and gains area fast farther out."""
    A = mass.sum()
    return np.array([[mass[f < r * np.sqrt(A)].sum() / A for r in radii] for f in fields])


def _profile_cost(aS: np.ndarray, aT: np.ndarray) -> np.ndarray:
    """Mismatch of area profiles (..., R) vs (R,): mean log-ratio over the radii, an excess counted half (touching
    limbs only add area: a true tip can have too much, hardly too little); each radius' term at most 1 (a tip
    on the rim of a scan's hole has almost nothing near it)."""
    c = np.clip(np.log(np.maximum(aS, 1e-9) / np.maximum(aT, 1e-9)), -1.0, 1.0)
    return np.mean(np.maximum(-c, 0.0) + 0.5 * np.maximum(c, 0.0), axis=-1)


_LAB_Q, _LAB_NEG, _LAB_BLOB = 0.75, 0.5, 2.0


def label_hypotheses(DT, DS, aT, aS, n_keep: int = 2, sides: bool = False) -> list[np.ndarray]:
    """Labellings of target tip candidates (>= 5) to the template's 5 tip roles, best first, each followed by its
    left/right mirror: the cheapest ``n_keep`` distinct 5-subsets x permutations (robust L1 of log-ratios of the
    geodesic distance matrices, plus an area-profile term: the head is the big blob; ``aT``, ``aS``: the
    template's and the candidates' :func:`tip_areas`)."""
    m = len(DS)
    iu = np.triu_indices(5, 1)
    lt = np.log(np.maximum(DT[iu], 1e-9))
    perms = np.array([p for subset in itertools.combinations(range(m), 5) for p in itertools.permutations(subset)])
    dS = np.log(np.maximum(DS[perms[:, iu[0]], perms[:, iu[1]]], 1e-9)) - lt  # (P, 10)
    x = dS - np.quantile(dS, _LAB_Q, axis=1, keepdims=True)
    dev = np.where(x > 0, x, -_LAB_NEG * x)
    blob = _LAB_BLOB * _profile_cost(aS[perms], aT)  # (P, 5)
    full = dev.sum(1) + blob.sum(1)
    # the same with one tip allowed to be wrong (a hand fused with a thigh is no extremity: its candidate is
    # some other point): its 4 distances and its blob term left out, whichever tip that is
    inc = np.zeros((5, 10), bool)
    for e, (a, b) in enumerate(zip(*iu)):
        inc[a, e] = inc[b, e] = True
    trimmed = np.min(dev.sum(1)[:, None] - dev @ inc.T.astype(float) + blob.sum(1)[:, None] - blob, axis=1) * 10 / 6
    out, seen = [], set()
    # alternate the two rankings: the best labelling of each, then the next, ...
    rankings = [iter(np.argsort(full, kind="stable")), iter(np.argsort(trimmed, kind="stable"))]
    turn = 0
    while len(out) < (4 if sides else 2) * n_keep:
        try:
            p = perms[next(rankings[turn % 2])]
        except StopIteration:
            break
        key = tuple(sorted([tuple(p[[1, 2]]), tuple(p[[2, 1]])])) + (p[0],) + tuple(sorted(p[[3, 4]]))
        if key in seen:
            continue
        turn += 1
        seen.add(key)
        mirrored = p.copy()
        mirrored[[1, 2]] = mirrored[[2, 1]]
        mirrored[[3, 4]] = mirrored[[4, 3]]
        out += [p, mirrored]
        if sides:
            # hands and feet sided independently: touching limbs (hands on thighs) shortcut the hand-foot
            # distances, so the labels cannot always tell which foot is on the hands' side
            for q in (p, mirrored):
                v = q.copy()
                v[[3, 4]] = v[[4, 3]]
                out.append(v)
    return out


def _best_triple(DT, DS, rootT: float, rootS: float, aT, aS, roles: tuple) -> np.ndarray:
    """The triple of candidates for the tip ``roles`` (head first) whose geodesic distances (in units of
    sqrt(area), a shortcut only shortens them: counted half) and area profiles best match the template's."""
    m = len(DS)
    a, b, c = roles
    trip = np.array(list(itertools.permutations(range(m), 3)))
    ref = np.log(np.array([DT[a, b], DT[a, c], DT[b, c]]) / rootT)
    x = np.log(np.maximum(np.stack([DS[trip[:, 0], trip[:, 1]], DS[trip[:, 0], trip[:, 2]],
                                    DS[trip[:, 1], trip[:, 2]]], 1), 1e-9) / rootS) - ref
    cost = np.where(x > 0, x, -_LAB_NEG * x).sum(1) + _LAB_BLOB * _profile_cost(aS[trip], aT[list(roles)]).sum(1)
    return trip[int(np.argmin(cost))]


def core_labellings(DT, DS, rootT: float, rootS: float, aT, aS) -> list[np.ndarray]:
    """Head and feet only, for bodies whose hands are no extremities (resting on the thighs, on the hips): the
    (head, foot, foot) triple of candidates whose geodesic distances (in units of sqrt(area), a shortcut only
    shortens them: counted half) and area profiles best match the template's, and the same with the feet
    swapped. Hands are -1. Head and feet are the tips that touching limbs hardly spoil."""
    h, f1, f2 = _best_triple(DT, DS, rootT, rootS, aT, aS, (0, 3, 4))
    return [np.array([h, -1, -1, f1, f2]), np.array([h, -1, -1, f2, f1])]


def upper_labellings(DT, DS, rootT: float, rootS: float, aT, aS) -> list[np.ndarray]:
    """Head and hands only, for bodies whose feet are no two extremities (standing feet together, a walk frame
    with the feet passing each other: one tip for both): the (head, hand, hand) triple of candidates that best
    matches the template's, as :func:`core_labellings` does for head and feet, and the same with the hands
    swapped. Feet are -1: the legs start straight and the surface registration places them."""
    h, h1, h2 = _best_triple(DT, DS, rootT, rootS, aT, aS, (0, 1, 2))
    return [np.array([h, h1, h2, -1, -1]), np.array([h, h2, h1, -1, -1])]


def orientation_score(P: np.ndarray, N: np.ndarray, p2p: np.ndarray, V: np.ndarray, NV: np.ndarray,
                      n_samples: int = 4000, k: int | None = None, seed: int = 0) -> float:
    """Does the point map keep the surface's orientation? Mean over random local triangles (i, j1, j2) of the
    product of the signs of their orientations on the target (against its outward normal) and of their images
    on the template: +1 orientation-preserving, -1 a mirror map. Works for meshes and point clouds alike."""
    rng = np.random.default_rng(seed)
    # triangles of a few percent of the body's area: large enough that a map's local noise cannot flip them
    k = int(np.clip(0.04 * len(P), 60, 600)) if k is None else int(k)
    k = min(k, len(P) - 1)
    i = rng.choice(len(P), min(n_samples, len(P)), replace=False)
    _, nb = cKDTree(P).query(P[i], k=k + 1)
    j1 = nb[np.arange(len(i)), rng.integers(k // 4, k + 1, len(i))]
    j2 = nb[np.arange(len(i)), rng.integers(k // 4, k + 1, len(i))]
    s_t = np.einsum("ij,ij->i", np.cross(P[j1] - P[i], P[j2] - P[i]), N[i])
    a, b, c = p2p[i], p2p[j1], p2p[j2]
    s_m = np.einsum("ij,ij->i", np.cross(V[b] - V[a], V[c] - V[a]), NV[a])
    ok = (np.abs(s_t) > 1e-12) & (np.abs(s_m) > 1e-12)
    if not np.any(ok):
        return 0.0
    return float(np.mean(np.sign(s_t[ok]) * np.sign(s_m[ok])))


@dataclass
class Correspondence:
    """Template -> target correspondence (target arrays follow the cleaned target's point order).

    Attributes:
        C: (k, k) functional map, template spectral coefficients -> target coefficients (``basis_*`` bases);
            ``None`` until ``basis_target`` is first accessed (it is the point map's, ``Phi_S^T M_S Phi_T[p2p]``).
        p2p: (n,) for each target point, a template vertex.
        template_tri, template_bary: (n,), (n, 3) the point of the template's rest surface each target point maps
            to, as a triangle and barycentric coordinates; ``template_points`` (n, 3) is that point.
        confidence: (n,) in [0, 1] (distance and normal agreement with the registered template).
        pose, trans: the template pose that registers it onto the target (library convention).
        adapted_vertices: (n_template, 3) the template's rest shape adapted to the target's body during
            registration: posing it with ``pose``/``trans`` and its own joints (the template's joint regressor,
            :func:`o3dskin.skeleton_transfer.joint_regressor`, applied to it), then multiplying by ``scale`` (about
            the origin), overlays the target.
        scale: global size of the target relative to the template (see ``adapted_vertices``).
        registered_vertices, registered_joints: (n_template, 3), (B, 3) the registered template (adapted shape,
            posed, scaled) and its joints, in the target's frame.
        k: number of eigenfunctions of the lazily computed bases and ``C``.
        info: diagnostics (hypothesis residuals, timings, landmark indices).
    ``basis_template`` / ``basis_target`` (:class:`o3dskin.basis.SpectralBasis` over all points) are computed on
    first access and cached; ``C`` is expressed in them.
    """

    C: np.ndarray
    p2p: np.ndarray
    template_tri: np.ndarray
    template_bary: np.ndarray
    confidence: np.ndarray
    pose: np.ndarray
    trans: np.ndarray
    template_points: np.ndarray
    info: dict = field(default_factory=dict)
    adapted_vertices: np.ndarray | None = None
    scale: float = 1.0
    k: int = 50
    registered_vertices: np.ndarray | None = None
    registered_joints: np.ndarray | None = None
    _template: Template | None = field(default=None, repr=False)
    _target: object = field(default=None, repr=False)
    _bases: dict = field(default_factory=dict, repr=False)

    @property
    def mean_confidence(self) -> float:
        """Mean of :attr:`confidence` over the target's points."""
        return float(np.mean(self.confidence)) if np.size(self.confidence) else 0.0

    @property
    def reliable(self) -> bool:
        """False when the registered template explains the target poorly (:attr:`mean_confidence` below
        :data:`RELIABLE_CONFIDENCE`): most often a wrongly labelled limb or a body mapped upside down."""
        return self.mean_confidence >= RELIABLE_CONFIDENCE

    @property
    def part_confidence(self) -> dict:
        """Mean :attr:`confidence` of the target points embedded on each body part of the template
        (:func:`o3dskin.posing.bone_parts`: the part of the bone that weighs most on the embedded point): tells
        which limb of a doubtful map is wrong."""
        from .lbs import dominant_bones
        from .posing import bone_parts

        part = bone_parts(self._template.skeleton)[dominant_bones(self._template.weights)[self.p2p]]
        return {p: float(self.confidence[part == p].mean()) for p in _PART_NAMES if np.any(part == p)}

    def _posed_doubts(self) -> list:
        """The arms the arm search scored (``hand_search``) whose registered pose leaves the target near them
        unexplained (rigid score above :data:`DOUBTFUL_ARM_POSE` x the target's diagonal) and that it did not
        move."""
        moved = str(self.info.get("arms_moved", "")).split(",")
        return [f"arm_{s}" for s in ("l", "r") if f"arm_{s}" not in moved
                and (self.info.get(f"arm_{s}_rigid") or [0.0])[0] > DOUBTFUL_ARM_POSE]

    def _doubtful(self, pc: dict, posed: list) -> list:
        return [p for p in JUDGED_PARTS if (p in pc and pc[p] < DOUBTFUL_PART_CONFIDENCE) or p in posed]

    @property
    def doubtful_parts(self) -> list:
        """The head, arms and legs whose :attr:`part_confidence` is below :data:`DOUBTFUL_PART_CONFIDENCE`, and
        (after the hand search) the arms whose registered pose leaves the target near them unexplained: most often
        a limb labelled or placed wrong, even where the whole map is :attr:`reliable`."""
        return self._doubtful(self.part_confidence, self._posed_doubts())

    def describe_doubts(self) -> str:
        """The :attr:`doubtful_parts` in words, with their confidences ('' if none)."""
        pc = self.part_confidence
        posed = self._posed_doubts()

        def why(p):
            low = p in pc and pc[p] < DOUBTFUL_PART_CONFIDENCE
            return (f"{pc[p]:.2f}" if low or p not in posed else f"confidence {pc[p]:.2f}, its pose leaves the "
                    f"target near it unexplained")

        return ", ".join(f"{_PART_NAMES[p]} ({why(p)})" for p in self._doubtful(pc, posed))

    @property
    def basis_template(self):
        if "T" not in self._bases:
            from .basis import template_basis

            self._bases["T"] = template_basis(self._template, self._k())
        return self._bases["T"]

    @property
    def basis_target(self):
        if "S" not in self._bases:
            from .basis import compute_basis

            self._bases["S"] = compute_basis(self._target, k=self._k())
            self._refit_C()
        return self._bases["S"]

    def _k(self) -> int:
        return int(self.C.shape[0]) if self.C is not None else int(self.k)

    def _refit_C(self) -> None:
        """C from the point map, in the cached bases: C = Phi_S^T M_S Phi_T[p2p]."""
        S, T = self._bases["S"], self.basis_template
        self.C = S.evecs.T @ (S.mass[:, None] * T.evecs[self.p2p])


def closest_surface(V: np.ndarray, F: np.ndarray, Q: np.ndarray):
    """Closest point of the mesh (V, F) to each query: (points, triangle ids, barycentric)."""
    from .synth import closest_on_mesh

    return closest_on_mesh(V, F, Q)


# ------------------------------------------------------------------------------------------------ geodesic rings
# levels (in units of sqrt(body area)) of the geodesic rings around each tip: head to the neck, hands to the
# shoulders, feet to the hips.  A ring's centroid lies inside the limb, on its axis: it does not care which
# side of the limb the surface faces, so front/back cannot be confused, and it follows the limb in any pose.
_RING_LEVELS = (np.arange(0.03, 0.21, 0.025), np.arange(0.02, 0.46, 0.025), np.arange(0.02, 0.46, 0.025),
                np.arange(0.02, 0.61, 0.025), np.arange(0.02, 0.61, 0.025))
_TORSO_LEVELS = np.arange(0.22, 0.9, 0.025)


def ring_units(tip_distances: np.ndarray, root_area: float, reference: np.ndarray | None = None) -> np.ndarray:
    """Length unit of each ring family (head, hand_l, hand_r, foot_l, foot_r, torso).

    The template (``reference=None``) measures every family in sqrt(area); another body measures each limb in
    proportion to its own length — hand to hand for the arms, foot to foot for the legs, head to feet for the
    torso — so a ring half-way up the thigh is half-way up the thigh on both, whatever the proportions.
    ``reference``: the template's (role lengths / sqrt(area)) from :func:`_limb_lengths`."""
    base = np.full(6, float(root_area))
    if reference is None:
        return base
    ratio = _limb_lengths(tip_distances) / root_area / reference
    ratio[0] = 1.0
    # geodesic shortcuts (hands clasped, feet touching) must not wreck a family: stay near the area's measure
    return base * np.clip(ratio, 0.8, 1.25)


def _limb_lengths(D: np.ndarray) -> np.ndarray:
    return np.array([1.0, D[1, 2], D[1, 2], D[3, 4], D[3, 4], 0.5 * (D[0, 3] + D[0, 4])])


def geodesic_rings(fields: np.ndarray, mass: np.ndarray, units, band: float = 0.012,
                   orders: np.ndarray | None = None):
    """Ring-averaging matrix (m, n) — row = area-weighted mean over the points whose geodesic distance to one tip
    is within ``band`` of a level (distances in the family's unit, :func:`ring_units`) — and the (role, level)
    key of each row. ``orders``: each field's ascending order (``np.argsort`` of the rows of ``fields``), if
    known already (the labellings of one target share their tips' fields): the same rings."""
    rows, cols, vals, keys = [], [], [], []
    units = np.broadcast_to(np.asarray(units, float), (6,))
    F = fields / units[:5, None]
    # the torso: level sets of the distance to the head, beyond the limbs' own rings (rings of the torso
    # alone — arm and leg points excluded intrinsically — so their centroids do not move with the limbs)
    limbs = np.zeros(F.shape[1], bool)
    for r in range(1, 5):
        limbs |= F[r] < _RING_LEVELS[r][-1] + 0.02
    torso = np.where(limbs, np.inf, fields[0] / units[5])
    sets = [(r, lev, F[r]) for r, levels in enumerate(_RING_LEVELS) for lev in levels]
    sets += [(5, lev, torso) for lev in _TORSO_LEVELS]
    # each field sorted once: a level's band is then a slice of it (widened by far more than any rounding, the
    # band's own test on the slice alone), its points in index order: the same points as testing every point
    ordered: dict = {}
    for r, lev, f in sets:
        if r not in ordered:
            # (a field's order is its scaled copy's: a positive unit keeps it ascending)
            o = orders[r] if orders is not None and r < 5 else np.argsort(f, kind="stable")
            ordered[r] = (o, f[o])
        o, fs = ordered[r]
        a, b = np.searchsorted(fs, (lev - band - 1e-6, lev + band + 1e-6))
        cand = o[a:b]
        idx = np.sort(cand[np.abs(f[cand] - lev) < band])
        if len(idx) < 4 or mass[idx].sum() <= 0:
            continue
        rows.append(np.full(len(idx), len(keys)))
        cols.append(idx)
        vals.append(mass[idx] / mass[idx].sum())
        keys.append((r, round(float(lev), 3)))
    if not keys:
        return sp.csr_matrix((0, len(mass))), []
    R = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(len(keys), len(mass)))
    return R, keys


_ANCHOR_WEIGHT = 0.1  # weight of the ring anchors in the hypotheses' registrations (none in the refinement)
_ENERGY_WEIGHT = 1e-3  # metres of surface residual per rad^2 of pose (sum over bones): the hypotheses' tie-break
# the refinement's Gauss-Newton steps: (max pair distance, min cos of the normals, pairs both ways)
_REFINE = ((0.03, 0.5, True), (0.02, 0.6, True), (0.02, 0.6, True)) + ((0.015, 0.6, True),) * 7
_LAM_SHAPE_FINAL = 1e-3
# the refinement's damping of the bone rotations (the hypotheses' registrations use 1e-3): less lets the small
# bones (fingers, toes, neck) follow the surface once the labelling is settled
_LAM_POSE_FINAL = 3e-5
# once every choice is made, the chosen registration is converged further with the bone rotations damped far
# less: the refinement above stops well short of its optimum (five more runs of it took a cloud from 5.0 to
# 1.3 cm), but damped that little in the refinement of every candidate it lets a wrong labelling explain the
# target well enough to win (a walk frame turned backwards, 5 -> 36 cm). Its last steps pair every target point
# with the template but no template vertex with the target: where the target has no data for a template part (a
# hole in a scan, a foot merged with the other, a hand fused with the body) its vertices are otherwise pulled to
# whatever lies nearest, and the rest shape bends or slides to reach it (a walk frame's whole map sat 4 cm too
# high). Only after the choices too: labellings are judged by how well their registration explains the target,
# which is what these steps optimise
_POST = ((0.03, 0.5, True), (0.02, 0.6, True), (0.02, 0.6, True)) + ((0.015, 0.6, True),) * 3 \
    + ((0.015, 0.6, False),) * 4
_LAM_POSE_POST = 1e-6
# the screening's quick registration of every labelling (few points): the full registration's first steps
_SCREEN_STEPS = ((0.1, 0.0), (0.06, 0.2), (0.04, 0.4))
_REG_POINTS = 2000  # target (and template) points sampled for the hypotheses' registration ...
_REFINE_POINTS = 3000  # ... and for the final refinement
_CLEAR_WIN = 0.7  # screening score ratio below which the best labelling is registered alone
# the refinement's prior on the rest-shape displacement itself: without it shape and global scale trade freely
# (a uniformly inflated shape at a smaller scale fits as well) and the displacement drifts tangentially, which
# slides the surface embedding; the hypotheses' registrations go without (their choice does not gain from it)
_SHAPE_PRIOR_FINAL = 1e-3
# the refinement also fits the template's own body-shape model (when it has one: the embedded body has
# MakeHuman's macro morphs), each whitened coefficient under a unit Gaussian prior of this weight per unit of
# surface-pair weight; the hypotheses' registrations go without (in them, alone or with the free-form shape, it
# changed which labelling wins on as many targets for the better as for the worse)
_MORPH_PRIOR = 1e-7
# the facing test: the chosen labelling against its mirror, feet-swapped and hands-swapped relatives, each fitted
# with a plausible body shape only (points of the target sample; how much better a relative must fit to win)
_FACING_POINTS = 1000
_FACING_KINDS = ("mirror", "feet", "hands")
_FACING_MARGIN = 0.05
_FACING_BESIDE = True  # the facing tests beside the full registrations where they cost no extra fit (tests: off)
# a chosen labelling whose refined registration explains the target doubtfully (mean confidence) is compared with
# a few others (the runner-up, the facing test's relatives): the best explained target wins
_SECOND_OPINION_BELOW = 0.75  # mean confidence below which a map is doubtful: its alternatives are looked at ...
_FULL_OPINION_BELOW = RELIABLE_CONFIDENCE  # ... and below which they are all refined in full
_SECOND_OPINIONS = 3
_LOOKS_AHEAD = 2  # second opinions registered beside the choice's refinement (stopped if the map is not doubtful) ...
# ... when the choice, not yet refined, explains the look sample less than this (refined, it explained the target
# from ~0.05 less to ~0.15 more on the benchmarks' targets)
_AHEAD_BELOW = _SECOND_OPINION_BELOW + 0.05
_OPINION_ROUNDS = 2  # rounds of second opinions while the map stays doubtful
# a second opinion whose look beats the choice (both refined and as registered, as far as known when it is
# looked at) is refined at once, in whichever process looked at it, beside the other looks (tests: off — the
# same choices, refined after all looks)
_REFINE_AT_ONCE = True
# an alternative replaces the choice only where it explains the target better by this much (mean confidence): a
# jointed mannequin's fighting stance took a crossed-legs labelling on 0.4997 against 0.4964
_OPINION_MARGIN = 0.005
# mean confidence below which the tips are labelled afresh from an axes-only registration (every map of 108
# dense benchmark targets was judged >= 0.70; a raised-arms scan whose left hand is lost in a hole and whose right
# hand rests on the head, 0.55 at 57 cm off, is 8 cm off relabelled)
_RELABEL_BELOW = 0.6
# ... and the relabelled map replaces the choice only where it explains the target better by this much: a labelling
# from the axes alone is a drastic change (the relabellings that fix a map gain 0.1-0.3; a mannequin's cloud whose
# map was right took one with its left arm 82 cm off on 0.5903 against 0.5826)
_RELABEL_MARGIN = 0.02
_HAND_LOOKS = 2  # labellings looked at again with the hand they dropped kept ...
_LOOK_POINTS = 4000  # ... judged on this many target points
_PROBE_POINTS = 200_000  # targets with more points: their looks' points drawn from this many ...
_COMPARE_POINTS = 20_000  # ... and the candidates' confidences compared on this many (the choice's on all)
# the registrations' normal equations in single precision (:class:`~o3dskin.fitting.LBSRegistration`): every step
# here is damped, and moves the template the same to ~1e-3 of its size (0.06 mm at most, a 60k cloud's steps
# compared one by one); maps the same to ~0.04 cm on the benchmark's 36 targets; the steps ~1.2x faster
_SINGLE_PRECISION = True
_EXPLAIN_REACH = 0.1  # (x the target's diagonal) how far a triangle can be from a point it explains (e^-25) ...
_EXPLAIN_LOCAL = 0.6  # ... and the share of the triangles below which points get a search structure of their own
# meshes with more vertices than this get their geodesics on a sample graph built along them
# (:class:`MeshGraphGeodesics`), smaller ones on a quadric decimation (~0.4 s at 19k vertices, 1.4 s at 54k)
_GRAPH_GEODESICS_FROM = 24_000
_WORKERS = max(1, min(2, os.cpu_count() or 1))  # threads for the independent hypotheses
SHAPE_K = 40  # low-frequency rest-shape displacement of the registration (template eigenfunctions)


# the hands' search (step 7): a registered hand can settle turned 30-50 degrees from the truth (its fingers 8-16 cm
# off) although the target's hand is fully sampled and free: the refinement's pairs cannot turn it back. Started
# from their true rotation, the worst clouds' hands gave the whole target a higher confidence: the energy prefers
# the right hand, its basin is the problem. So each hand, held rigid, is scored turned about its wrist over a grid
# of rotations (every 20 degrees, up to 80 from where it is: 257 turns); the best few turns (_HAND_PROPOSALS, at
# least _HAND_PROPOSAL_APART from it and from each other) and the hand as it is are refitted with only the hand's
# bones free on the target points near the wrist (within _HAND_RADIUS x the hand's reach); a turn that explains
# those points better by _HAND_MARGIN is kept. (The rigid score alone cannot choose: the right turn of a hand whose
# fingers were fitted in the wrong one scores a little worse than no turn; it ranks first or second among the
# turns. Fixed turns of +-35 degrees about three axes, the search until session 14, found fewer hands at a higher
# cost, and a second round of either changed nothing.)
_HAND_GRID_STEP, _HAND_GRID_RADIUS = np.radians(20.0), np.radians(80.0)
_HAND_PROPOSALS = 2
_HAND_PROPOSAL_APART = np.radians(25.0)
_HAND_SCORE_POINTS = (150, 200)  # hand vertices, target points per turn's rigid score
_HAND_RADIUS = 0.8
_HAND_MARGIN = 0.01
_HAND_POINTS = 1500
_HAND_STEPS = ((0.03, 0.5, True), (0.02, 0.6, True), (0.015, 0.6, True), (0.015, 0.6, True), (0.015, 0.6, True))
_ARM_STEPS = ((0.06, 0.3, True), (0.04, 0.5, True), (0.03, 0.5, True), (0.02, 0.6, True), (0.015, 0.6, True),
              (0.015, 0.6, True))  # an arm's refit: from farther, the pose it starts from being rigid


def _hand_grid() -> np.ndarray:
    """(257, 3, 3) rotations on a cubic grid of rotation vectors within _HAND_GRID_RADIUS, nearest the identity
    first."""
    from .skeleton import axis_angle_to_matrix

    g = np.arange(-_HAND_GRID_RADIUS, _HAND_GRID_RADIUS + 1e-9, _HAND_GRID_STEP)
    G = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    G = G[np.linalg.norm(G, axis=1) <= _HAND_GRID_RADIUS + 1e-9]
    return axis_angle_to_matrix(G[np.argsort(np.linalg.norm(G, axis=1), kind="stable")])


def _hand_proposals(hand: np.ndarray, around: np.ndarray, own: np.ndarray, cap: float, rng) -> list:
    """Rigid turns of a registered hand about its wrist (every array relative to the wrist) that fit the target
    near it best: ``hand`` the hand's posed template vertices, ``around`` every target point near the wrist,
    ``own`` those of them nearest the registered arm or hand. Each turn of the grid is scored by the mean
    distance, capped at ``cap``, both ways (the turned hand to ``around``; ``own`` to the turned hand); returns
    the best _HAND_PROPOSALS turns at least _HAND_PROPOSAL_APART from the identity and from each other."""
    Rs = _hand_grid()
    nh, no = _HAND_SCORE_POINTS
    h = hand[rng.choice(len(hand), min(nh, len(hand)), replace=False)]
    o = own[rng.choice(len(own), min(no, len(own)), replace=False)]
    # (a query bounded by the cap is ~3x faster: the turns that throw the hand far are most of the work)
    d1 = cKDTree(around).query(np.einsum("rij,nj->rni", Rs, h).reshape(-1, 3), distance_upper_bound=cap,
                               workers=1)[0]
    d2 = cKDTree(hand).query(np.einsum("rji,nj->rni", Rs, o).reshape(-1, 3), distance_upper_bound=cap,
                             workers=1)[0]  # o turned back
    score = np.minimum(d1, cap).reshape(len(Rs), -1).mean(1) + np.minimum(d2, cap).reshape(len(Rs), -1).mean(1)
    kept = [np.eye(3)]
    for j in np.argsort(score, kind="stable"):
        if len(kept) > _HAND_PROPOSALS:
            break
        cos = np.clip((np.einsum("kij,ij->k", np.array(kept), Rs[j]) - 1.0) / 2.0, -1.0, 1.0)
        if np.arccos(cos).min() >= _HAND_PROPOSAL_APART:
            kept.append(Rs[j])
    return kept[1:]


def _clear_gain(d: np.ndarray) -> bool:
    """Whether per-point gains ``d`` (of how well a turned hand explains the points near it) make a turn worth
    keeping: a mean gain above _HAND_MARGIN and above twice its standard error (a sparse scan's hand has few
    points, and its turns' scores are noisy: 3k-point clouds had hands turned the wrong way on a gain of 0.01)."""
    return bool(len(d) and d.mean() > max(_HAND_MARGIN, 2.0 * d.std() / np.sqrt(len(d))))


_WINDOW_MARGIN = 0.02  # (m) beyond the steps' largest pair distance: what a held vertex may move in a limb's refit


def _refit_limb(base, T, Tn, tv, Rw, trans, lam_bones, steps):
    """A copy of registration ``base`` fitted to target points ``T`` (normals ``Tn``) and template vertices ``tv``
    only, the bones whose ``lam_bones`` is large and the translation held still, over ``steps`` ((max distance,
    min cosine, both ways) each); returns (world rotations, posed points).

    The copy is a :meth:`~o3dskin.fitting.LBSRegistration.window` of the vertices that can take part: those the
    free bones move, and those within the largest pair distance (plus _WINDOW_MARGIN for the held bones' small
    moves) of a target point — a nearer one is no vertex's pair. The same steps at a fraction of the cost."""
    tree = cKDTree(T)
    free = np.flatnonzero(np.asarray(lam_bones) < 1e3)
    moving = np.asarray(base.W[: base.ns][:, free].sum(1)).ravel() > 0
    reach = max(st[0] for st in steps) + _WINDOW_MARGIN
    d = tree.query(base.posed(Rw, trans)[0][: base.ns], distance_upper_bound=reach, workers=1)[0]
    r = base.window(np.flatnonzero(moving | (d <= reach)) if len(free) else np.arange(base.ns), tv)
    r.T, r.Tn = T, Tn
    r.tree_T = tree
    R, t2 = Rw, trans
    for max_d, cmin, both in steps:
        R, t2, _ = r.step(R, t2, max_d, cmin, lam_pose=_LAM_POSE_FINAL, both_ways=both, lam_bones=lam_bones,
                          lam_trans=1e6)
    return R, base.posed(R, t2)[0]


def _beats_registered(q: np.ndarray, e0: np.ndarray, q0: np.ndarray) -> bool:
    """The hand and arm searches' rule: a refit limb whose per-point explanation ``q`` clearly gains over the
    better of the registered limb as it is (``e0``) and refitted as it is (``q0``)."""
    return _clear_gain(q - (e0 if e0.mean() > q0.mean() else q0))


def _reposed(fin: dict, base, R_out: np.ndarray, changed: list) -> tuple:
    """(registration ``fin`` with world rotations ``R_out`` and its posed vertices and joints, if any limb
    ``changed``; the limbs changed)."""
    out = dict(fin)
    if changed:
        posed_all, _, G = base.posed(R_out, fin["trans"])
        out.update(Rw=R_out, posed=posed_all[: base.ns], joints=base.scale * G[:, :3, 3])
    return out, tuple(changed)


def _refit_hands(fin, base, P, nrm, skel, weights, explained, info, seed):
    """---- 7. the hands' search on the finished registration ``fin`` (its registration ``base``); returns the
    registration (its embedding not yet redone) and the hands it turned."""
    from .posing import bone_parts

    parts = bone_parts(skel)
    nv = base.ns
    W = sp.csr_matrix(weights)
    posed, joints, Rw = fin["posed"], fin["joints"], fin["Rw"]
    tree = cKDTree(posed)  # which registered vertex each target point near a wrist is nearest
    hands = []
    for side in ("hand_l", "hand_r"):
        chain = np.flatnonzero(parts == side)
        if len(chain) == 0:
            continue
        hb = int(chain[~np.isin(skel.parents[chain], chain)][0])  # the hand bone itself: its parent is the forearm
        tv = np.flatnonzero(np.asarray(W[:, chain].sum(1)).ravel() > 0.5)
        if len(tv) < 20:  # a rig without a skinned hand there
            continue
        wrist = joints[hb]
        dist = _rownorm(P - wrist)
        reach = float(np.max(np.linalg.norm(posed[tv] - wrist, axis=1)))
        local = np.flatnonzero(dist < _HAND_RADIUS * reach)
        if len(local) < 50:
            continue
        rng = np.random.default_rng(seed + 11)
        sel = local if len(local) <= _HAND_POINTS else np.sort(rng.choice(local, _HAND_POINTS, replace=False))
        near = np.flatnonzero(dist < reach)
        armv = np.asarray(W[:, np.isin(parts, (side.replace("hand", "arm"), side))].sum(1)).ravel() > 0.5
        own = near[armv[tree.query(P[near], workers=1)[1]]]
        if len(own) < 50:
            continue
        lam_bones = np.full(skel.n_bones, 1e6)  # only the hand's bones free
        lam_bones[chain] = 1.0
        hands.append(dict(side=side, chain=chain, tv=tv, wrist=wrist, reach=reach, local=local, sel=sel, near=near,
                          own=own, rng=rng, lam_bones=lam_bones))

    def propose(h):
        """The hand's turns to try, and how well the registered hand explains the points near it (the
        refits' yardstick: computed here, beside the other hand's)."""
        w = h["wrist"]
        return (_hand_proposals(posed[h["tv"]] - w, P[h["near"]] - w, P[h["own"]] - w, 0.15 * h["reach"], h["rng"]),
                explained(posed, h["local"])[0])

    def fit(job):
        h, Q = job
        R = Rw.copy()
        R[h["chain"]] = Q @ R[h["chain"]]  # the hand turned about its wrist
        R, posed_h = _refit_limb(base, P[h["sel"]], nrm[h["sel"]], h["tv"], R, fin["trans"], h["lam_bones"],
                                 _HAND_STEPS)
        return explained(posed_h[:nv], h["local"])[0], R[h["chain"]]

    proposed = fork_map(propose, hands, _WORKERS)
    keep = [j for j, (hq, _) in enumerate(proposed) if hq]  # (nothing to try)
    hands, turns, e0s = [hands[j] for j in keep], [proposed[j][0] for j in keep], [proposed[j][1] for j in keep]
    jobs = [(h, Q) for h, hq in zip(hands, turns) for Q in [np.eye(3)] + hq]
    done = iter(fork_map(fit, jobs, _WORKERS))
    R_out, changed = Rw.copy(), []
    for h, hq, e0 in zip(hands, turns, e0s):
        cands = [next(done) for _ in range(1 + len(hq))]  # the identity turn first
        qs = [float(c_[0].mean()) for c_ in cands]
        info[f"{h['side']}_search"] = [round(float(e0.mean()), 4)] + [round(q, 4) for q in qs]
        j = int(np.argmax(qs))
        if j > 0 and _beats_registered(cands[j][0], e0, cands[0][0]):
            R_out[h["chain"]] = cands[j][1]
            changed.append(h["side"])
    return _reposed(fin, base, R_out, changed)


_ARM_SEARCH = True  # the arm search runs with the hand search (the tests switch it off to see what it changes)
_ARM_DIRS = 40  # directions of the upper arm and of the forearm tried (a Fibonacci sphere)
_ARM_MAX_BEND = np.radians(150.0)  # the elbow's largest bend
_ARM_SCORE_POINTS = (150, 300)  # arm vertices, orphaned target points per pose's rigid score
_ARM_DOUBT = 0.025  # (x the target's diagonal) a registered arm's rigid score above which it is searched ...
_ARM_GAIN = 0.7  # ... and the share of it the best rigid pose must be below for its refits to be tried
_ARM_PROPOSALS = 3  # rigid poses refitted ...
_ARM_APART = 25.0  # ... at least this far apart (degrees, the upper arm's or the forearm's direction)
_ARM_POINTS = 2000  # target points near the shoulder each refit is fitted to ...
_ARM_JUDGE_POINTS = 4000  # ... and judged (and the rigid poses scored) on


def _sphere_dirs(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly on the sphere (Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5 ** 0.5) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def _segment_distance(X: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(n, m) distances of points ``X`` (n, 3) to segments ``A[j]``-``B[j]`` ((m, 3) each)."""
    d = B - A
    L2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-18)
    t = np.clip(((X @ d.T) - np.einsum("ij,ij->i", A, d)[None]) / L2[None], 0.0, 1.0)  # (n, m)
    Y = A[None] + t[:, :, None] * d[None]
    return np.linalg.norm(X[:, None] - Y, axis=2)


def _refit_arms(fin, base, P, nrm, skel, weights, explained, info, seed):
    """---- 7a. each arm posed afresh where the registered one leaves the target near its shoulder unexplained (a
    hand on the head whose arm started hanging down): rigid poses of the upper arm and forearm (directions on a
    sphere) scored against the orphaned target points, the best few refitted with only the arm free; returns the
    registration (its embedding not yet redone) and the arms it moved."""
    from .fitting import minimal_rotations
    from .posing import bone_parts

    parts = bone_parts(skel)
    nv = base.ns
    W = sp.csr_matrix(weights)
    posed, joints, Rw = fin["posed"], fin["joints"], fin["Rw"]
    diag = float(np.linalg.norm(P.max(0) - P.min(0)))
    cap = 0.05 * diag
    dirs = _sphere_dirs(_ARM_DIRS)
    R_out, changed = Rw.copy(), []
    jobs = []
    for side in ("l", "r"):
        arm = np.flatnonzero(parts == f"arm_{side}")
        hand = np.flatnonzero(parts == f"hand_{side}")
        if len(arm) < 2 or len(hand) == 0:
            continue
        up = int(arm[~np.isin(skel.parents[arm], arm)][0])
        fore = [q for q in arm if skel.parents[q] == up]
        hb = [q for q in hand if skel.parents[q] in arm]
        if not fore or not hb:
            continue
        fore, hb = int(fore[0]), int(hb[0])
        low = skel.descendants(fore)  # the forearm and the hand
        wu = np.asarray(W[:, np.setdiff1d(arm, low)].sum(1)).ravel()
        wl = np.asarray(W[:, low].sum(1)).ravel()
        tv = np.flatnonzero(wu + wl > 0.5)
        if len(tv) < 50:
            continue
        S, E, H = joints[up], joints[fore], joints[hb]
        reach = float(np.max(np.linalg.norm(posed[tv] - S, axis=1)))
        near = np.flatnonzero(np.einsum("ij,ij->i", P - S, P - S) < (1.1 * reach) ** 2)
        rng = np.random.default_rng(seed + 13)
        # (capped scores and means: a few thousand of the target points near the shoulder are enough)
        sub = near if len(near) <= _ARM_JUDGE_POINTS else np.sort(rng.choice(near, _ARM_JUDGE_POINTS, replace=False))
        rest_v = np.setdiff1d(np.arange(nv), tv)
        orphan = sub[cKDTree(posed[rest_v]).query(P[sub], workers=1)[0] > 0.02 * diag]
        if len(orphan) < 20:
            continue
        A = tv[rng.choice(len(tv), min(_ARM_SCORE_POINTS[0], len(tv)), replace=False)]
        O = P[orphan[rng.choice(len(orphan), min(_ARM_SCORE_POINTS[1], len(orphan)), replace=False)]]
        lower = wl[A] > wu[A]
        X = posed[A]
        tree_n = cKDTree(P[sub])
        F = posed[tv[np.argmax(np.linalg.norm(posed[tv] - E, axis=1))]]  # the fingertip
        isl = wl[tv] > wu[tv]
        r_u = float(np.median(_segment_distance(posed[tv[~isl]], S[None], E[None])[:, 0])) if np.any(~isl) else 0.0
        r_l = float(np.median(_segment_distance(posed[tv[isl]], E[None], F[None])[:, 0])) if np.any(isl) else 0.0

        def rigid_scores(Q1a, Q2):
            """Each pose's (upper arm turned by ``Q1a`` about the shoulder, then the forearm by ``Q2`` about the
            elbow) mean capped distances: the arm's vertices to the target, and the orphans to the arm (as two
            capsules: upper arm, forearm to the fingertips)."""
            E2 = S + np.einsum("pij,j->pi", Q1a, E - S)
            X1 = S + np.einsum("pij,nj->pni", Q1a, X - S)  # (p, n, 3)
            X2 = np.where(lower[None, :, None], E2[:, None] + np.einsum("pij,pnj->pni", Q2, X1 - E2[:, None]), X1)
            dA = np.minimum(tree_n.query(X2.reshape(-1, 3), distance_upper_bound=cap, workers=1)[0], cap)
            F2 = E2 + np.einsum("pij,pj->pi", Q2, np.einsum("pij,j->pi", Q1a, F - E))
            dO = np.minimum(np.maximum(_segment_distance(O, np.broadcast_to(S, E2.shape), E2) - r_u, 0.0),
                            np.maximum(_segment_distance(O, E2, F2) - r_l, 0.0))
            return dA.reshape(len(X2), -1).mean(1) + np.minimum(dO, cap).mean(0)

        score0 = float(rigid_scores(np.eye(3)[None], np.eye(3)[None])[0])
        info[f"arm_{side}_rigid"] = [round(score0 / diag, 4)]
        if score0 < _ARM_DOUBT * diag:  # the registered arm covers its target and lies on it
            continue
        du, df = (E - S) / np.linalg.norm(E - S), (H - E) / np.linalg.norm(H - E)
        # every (upper, forearm) direction pair within the elbow's bend
        ia, ib = np.nonzero(np.arccos(np.clip(dirs @ dirs.T, -1, 1)) <= _ARM_MAX_BEND)
        Q1a = minimal_rotations(du, dirs)[ia]
        Q2 = minimal_rotations(np.einsum("pij,j->pi", Q1a, df), dirs[ib])
        score = rigid_scores(Q1a, Q2)
        info[f"arm_{side}_rigid"].append(round(float(score.min()) / diag, 4))
        if score.min() > _ARM_GAIN * score0:
            continue
        kept = []
        for j in np.argsort(score, kind="stable"):
            if len(kept) >= _ARM_PROPOSALS:
                break
            if all(np.degrees(np.arccos(np.clip(dirs[ia[j]] @ dirs[ia[k]], -1, 1))) > _ARM_APART
                   or np.degrees(np.arccos(np.clip(dirs[ib[j]] @ dirs[ib[k]], -1, 1))) > _ARM_APART for k in kept):
                kept.append(j)
        chain = np.concatenate([arm, hand])
        lam_bones = np.full(skel.n_bones, 1e6)
        lam_bones[chain] = 1.0
        sel = near if len(near) <= _ARM_POINTS else np.sort(rng.choice(near, _ARM_POINTS, replace=False))
        whole = skel.descendants(up)  # the upper arm and everything below it
        for j in kept:
            R = Rw.copy()
            R[whole] = Q1a[j] @ R[whole]
            R[low] = Q2[j] @ R[low]
            jobs.append(dict(side=side, R=R, chain=chain, tv=tv, judge=sub, sel=sel, lam_bones=lam_bones))
        # the registered arm refitted the same way: what a new pose must beat
        jobs.append(dict(side=side, R=Rw.copy(), chain=chain, tv=tv, judge=sub, sel=sel, lam_bones=lam_bones,
                         current=True))

    def fit(job):
        R, posed_a = _refit_limb(base, P[job["sel"]], nrm[job["sel"]], job["tv"], job["R"], fin["trans"],
                                 job["lam_bones"], _ARM_STEPS)
        return explained(posed_a[:nv], job["judge"])[0], R[job["chain"]]

    done = fork_map(fit, jobs, _WORKERS) if jobs else []
    for side in ("l", "r"):
        js = [(jb, d) for jb, d in zip(jobs, done) if jb["side"] == side]
        if not js:
            continue
        base_q = [d[0] for jb, d in js if jb.get("current")][0]
        e0 = explained(posed, js[0][0]["judge"])[0]
        qs = [float(d[0].mean()) for jb, d in js]
        info[f"arm_{side}_search"] = [round(float(e0.mean()), 4)] + [round(q, 4) for q in qs]
        j = int(np.argmax(qs))
        if not js[j][0].get("current") and _beats_registered(js[j][1][0], e0, base_q):
            R_out[js[j][0]["chain"]] = js[j][1][1]
            changed.append(f"arm_{side}")
    return _reposed(fin, base, R_out, changed)


_TEMPLATE_GEODESICS_VERSION = "2"


def _template_geodesics(template: Template) -> tuple[np.ndarray, np.ndarray]:
    """The template's 5 tip vertices and their geodesic distance fields, cached on disk by the template's
    content hash (about a second of heat-method solves that every fresh process would repeat)."""
    from .basis import default_cache_dir
    from ._io import atomic_savez

    path = default_cache_dir() / f"tips-{_TEMPLATE_GEODESICS_VERSION}-{template.content_hash()[:20]}.npz"
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                tip_idx, fields = z["tips"].astype(np.int64), z["fields"]
            if tip_idx.shape == (5,) and fields.shape == (5, template.n_vertices):
                return tip_idx, fields
        except Exception:  # noqa: BLE001 - a corrupt cache file is recomputed
            pass
    V, F = template.vertices, template.faces
    geo = HeatGeodesics(V, F)
    tips = template_tips(template)
    # the tips the target side will find are geodesic extremities: take the template's own (same method),
    # each role the extremity nearest its bone-based guess (e.g. the big toe, not the foot's outer edge)
    ext, _ = geodesic_tips(geo, template.n_vertices, 8)
    guess = V[[tips[r] for r in TIP_ROLES]]
    dd = np.linalg.norm(V[ext][None] - guess[:, None], axis=2)
    tip_idx = np.array([ext[np.argmin(dd[r])] if dd[r].min() < 0.15 else tips[TIP_ROLES[r]] for r in range(5)])
    fields = np.array([geo(i) for i in tip_idx])
    # the head tip as the target side will settle it (the same rule on both)
    tip_idx[0] = settled_head(fields[0], fields[3:5], _tip_extent(fields[:, tip_idx]))
    fields[0] = geo(tip_idx[0])
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_savez(path, dict(tips=tip_idx, fields=fields))
    except OSError:  # a read-only cache folder only costs the time
        pass
    return tip_idx, fields


def _tip_extent(tip_fields: np.ndarray) -> float:
    """The largest finite tip-to-tip geodesic distance."""
    return float(np.max(np.where(np.isfinite(tip_fields), tip_fields, 0.0)))


def _template_data(template: Template):
    key = "corr_v2"
    if key not in template._cache:
        from .basis import template_basis
        from .geometry import vertex_areas

        mass = vertex_areas(template.vertices, template.faces)
        tip_idx, fields = _template_geodesics(template)
        rootA = float(np.sqrt(mass.sum()))
        rings, keys = geodesic_rings(fields, mass, rootA)
        lengths = _limb_lengths(fields[:, tip_idx]) / rootA
        basis = template_basis(template, SHAPE_K + 1)
        template._cache[key] = dict(tips=tip_idx, fields=fields, rootA=rootA, areas=tip_areas(fields, mass),
                                    lengths=lengths,
                                    rings=rings, ring_keys={kk: i for i, kk in enumerate(keys)},
                                    Phi=basis.evecs[:, :SHAPE_K + 1], evals=basis.evals[:SHAPE_K + 1])
    return template._cache[key]


def _geodesic_domain(shape, max_points: int, seed: int):
    """Where the target's geodesics are computed: the mesh itself, a quadric decimation of it (a mesh keeps
    limbs that touch apart), or an even sample of a point cloud whose neighbourhood graph is cut between
    sheets (:class:`SheetGeodesics`). Returns (points, faces or None, mass, geodesic solver)."""
    from .geometry import _voxel_representatives, mesh_components, vertex_areas

    P = shape.points
    if shape.is_mesh and mesh_components(shape.faces, shape.n_points)[0] > 1:
        # several parts (a jointed mannequin, clothes over a body): geodesics cannot cross between the parts of
        # a mesh; on an even sample of its surface the point-cloud solver's neighbourhoods bridge the seams
        from .basis import surface_samples

        from .geometry import face_normals

        # (with their faces' normals: the sheet-cut graph keeps a limb's parts touching another part apart, as
        # for a raw cloud; the heat method's neighbourhoods joined a mannequin's legs and its raised hands)
        P, tri = surface_samples(P, shape.faces, max_points, seed=seed, with_faces=True)
        return _sample_domain(P, face_normals(shape.points, shape.faces[tri]))
    elif shape.is_mesh:
        if shape.n_points <= max_points:
            return P, shape.faces, vertex_areas(P, shape.faces), HeatGeodesics(P, shape.faces)
        if shape.n_points > _GRAPH_GEODESICS_FROM:
            # a large mesh (a scan's): an even sample of its vertices, the distances between them along the mesh,
            # each sample point's area that of the vertices of its region
            idx = _voxel_representatives(P, max_points)
            geo = MeshGraphGeodesics(P, shape.faces, idx)
            return P[idx], None, np.bincount(geo.region, weights=vertex_areas(P, shape.faces), minlength=len(idx)), geo
        from ._lazy import open3d
        o3d = open3d()
        from .basis import _compact_mesh

        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(P),
                                         o3d.utility.Vector3iVector(shape.faces.astype(np.int32)))
        dec = mesh.simplify_quadric_decimation(int(2 * max_points))
        V2, F2 = _compact_mesh(np.asarray(dec.vertices), np.asarray(dec.triangles).astype(np.int64))
        if len(F2) and len(V2) > 100 and mesh_components(F2, len(V2))[0] == 1:
            a = vertex_areas(V2, F2)
            if np.all(np.isfinite(a)) and a.sum() > 0:
                return V2, F2, a, HeatGeodesics(V2, F2)
    # an even sample (one point per voxel) is enough for geodesics, and ~linear in n
    idx = _voxel_representatives(P, max_points) if len(P) > max_points else np.arange(len(P))
    return _sample_domain(P[idx], None if shape.normals is None else shape.normals[idx])


def _sample_domain(Ps: np.ndarray, normals: np.ndarray | None):
    """A point sample as geodesic domain: sheet-cut graph distances when normals are known (raw clouds),
    the heat method otherwise; each point's area share from its neighbours."""
    geo = None
    if normals is not None:
        geo = SheetGeodesics(Ps, normals)
        if len(geo.keep) >= 0.5 * len(Ps):
            Ps = Ps[geo.keep]
        else:  # normals too noisy to trust the cut graph
            geo = None
    if geo is None:
        geo = HeatGeodesics(Ps, None)
    # each point's share of the surface area from its k-nearest-neighbour disc (ring centroids are area-weighted
    # and the head's rings are measured in sqrt(area); the limbs' in their own geodesic lengths)
    # (within ~7% of robust-laplacian's lumped mass in total on the generated clouds, at a tenth of the cost)
    k = 6
    d, _ = _query_self(Ps, k + 1)
    return Ps, None, np.pi * d[:, -1] ** 2 / k, geo


def _trimmed_centroids(R: sp.csr_matrix, X: np.ndarray, factor: float = 2.0) -> np.ndarray:
    """Ring centroids without the ring's outliers: members farther than ``factor`` x the ring's mean distance from
    its centroid are dropped (where touching limbs bridge the surface, a level set picks up a stray arc on the
    other limb) and the centroid is recomputed."""
    R = sp.csr_matrix(R)
    c = R @ X
    rows = np.repeat(np.arange(R.shape[0]), np.diff(R.indptr))
    d = _rownorm(X[R.indices] - c[rows])
    mean_d = np.bincount(rows, weights=R.data * d, minlength=R.shape[0])
    keep = d <= factor * mean_d[rows] + 1e-12
    w = np.where(keep, R.data, 0.0)
    tot = np.bincount(rows, weights=w, minlength=R.shape[0])
    out = np.zeros_like(c)
    for a in range(3):
        out[:, a] = np.bincount(rows, weights=w * X[R.indices, a], minlength=R.shape[0])
    ok = tot > 0
    out[ok] /= tot[ok, None]
    out[~ok] = c[~ok]
    return out


def _relatives(c: dict, cands: list, kinds=("mirror",)) -> list[dict]:
    """Among ``cands``, the best-screened relative of labelling ``c`` of each kind: ``mirror`` (hands and feet
    swapped: the body turned to face the other way), ``feet`` (feet swapped only), ``hands`` (hands swapped
    only); same head, hands compared only where both labellings use them."""
    def used(x):
        return [int(x["perm"][q]) if np.any(x["roles"] == q) else -1 for q in range(5)]

    def same(a, b):
        return a < 0 or b < 0 or a == b

    u = used(c)
    out = []
    for kind in kinds:
        best = None
        for o in cands:
            v = used(o)
            if o is c or v[0] != u[0]:
                continue
            swap_h, swap_f = kind in ("mirror", "hands"), kind in ("mirror", "feet")
            hands_ok = (same(u[1], v[2]) and same(u[2], v[1]) and (u[1] >= 0 or u[2] >= 0)
                        and (v[1] >= 0 or v[2] >= 0)) if swap_h else (same(u[1], v[1]) and same(u[2], v[2]))
            feet_ok = (v[3] == u[4] and v[4] == u[3]) if swap_f else (v[3] == u[3] and v[4] == u[4])
            if u[3] == u[4] == -1 or not (hands_ok and feet_ok) or (swap_h and u[1] == u[2] == -1):
                continue
            if best is None or o["screen"] < best["screen"]:
                best = o
        if best is not None and all(best is not x for x in out):
            out.append(best)
    return out


def _look_bar(q_ref: float, q_reg: float | None) -> float:
    """What an alternative's look must beat to be refined: the choice's look refined (``q_ref``) and, if known,
    as registered (``q_reg``)."""
    return q_ref if q_reg is None else max(q_ref, q_reg)


def _pose_energy(skel, Rw: np.ndarray) -> float:
    """Sum over the non-root bones of their squared relative rotation angle (rad^2)."""
    from .fitting import relative_from_world
    from .skeleton import matrix_to_axis_angle

    return float(np.sum(matrix_to_axis_angle(relative_from_world(skel.parents, Rw))[1:] ** 2))


def _bones(skel, role: str, side: float | None = None) -> list:
    """The bones of ``role`` (:func:`o3dskin.posing.bone_role`), on ``side`` (+1 left, -1 right) if given."""
    from .posing import bone_role, bone_side

    return [q for q, nm in enumerate(skel.names)
            if bone_role(nm) == role and (side is None or bone_side(skel.heads[q, 0]) == side)]


def _swing(skel, Rw: np.ndarray, q: int, direction: np.ndarray) -> np.ndarray:
    """World rotations with bone ``q`` turned (smallest rotation, its whole subtree with it) to point along
    ``direction``."""
    from .fitting import minimal_rotation

    Q = minimal_rotation(Rw[q] @ (skel.tails[q] - skel.heads[q]), direction)
    Rw = Rw.copy()
    sub = skel.descendants(q)
    Rw[sub] = Q[None] @ Rw[sub]
    return Rw


def _arm_down(skel, Rw: np.ndarray, side: float, chest: bool = False) -> np.ndarray:
    """World rotations with the ``side`` (+1 left, -1 right) upper arm turned (:func:`_swing`) to hang along
    the pelvis' down direction (``chest``: the chest's, the bone that carries the shoulders)."""
    arm, pelvis = _bones(skel, "upperarm", side), _bones(skel, "pelvis")
    if not arm:
        return Rw
    q = arm[0]
    ref = skel.parents[skel.parents[q]] if chest and skel.parents[q] >= 0 else (pelvis[0] if pelvis else 0)
    # hang slightly outwards, clear of the hip
    return _swing(skel, Rw, q, Rw[ref] @ np.array([0.15 * side, -1.0, 0.0]))


def _leg_down(skel, Rw: np.ndarray, side: float) -> np.ndarray:
    """World rotations with the ``side`` (+1 left, -1 right) thigh turned (:func:`_swing`) to its rest
    direction in the frame of the lowest spine bone: a leg without pairs follows the pelvis, which only the
    other leg and the spine place, and can be swung far out of any plausible pose."""
    leg, spine = _bones(skel, "thigh", side), _bones(skel, "spine")
    if not leg or not spine:
        return Rw
    q = leg[0]
    return _swing(skel, Rw, q, Rw[spine[0]] @ (skel.tails[q] - skel.heads[q]))


_CHEST_TURN_MAX = np.radians(45.0)  # chest vs pelvis rotation beyond which the chest frame is not trusted


def _limbs_down(skel, Rw: np.ndarray, dropped: list) -> np.ndarray:
    """:func:`_arm_down` for each hand among the ``dropped`` tip roles, :func:`_leg_down` for a foot dropped
    alone.  A limb without pairs follows its parent's frame, placed well only by what still has pairs: the
    arms hang from the chest (the bone carrying the shoulders), unless both hands were dropped and the chest is
    turned from the pelvis further than a spine turns (its twist is then free: on an action pose the upper
    body came out backwards), then from the pelvis; a foot dropped alone starts below the spine, both feet keep
    the pose they were fitted with (which measured better: on a walk frame facing backwards straightened legs
    fitted the target better than the right facing did)."""
    from .skeleton import matrix_to_axis_angle

    feet = [role for role in dropped if role.startswith("foot")]
    hands = [role for role in dropped if role.startswith("hand")]
    chest = len(hands) == 1
    pelvis, spine = _bones(skel, "pelvis"), _bones(skel, "spine")
    if len(hands) == 2 and pelvis and spine:
        chest = float(np.linalg.norm(matrix_to_axis_angle(Rw[pelvis[0]].T @ Rw[spine[-1]]))) < _CHEST_TURN_MAX
    for role in hands:
        Rw = _arm_down(skel, Rw, +1.0 if role == "hand_l" else -1.0, chest=chest)
    if len(feet) == 1:
        Rw = _leg_down(skel, Rw, +1.0 if feet[0] == "foot_l" else -1.0)
    return Rw


def _axis_starts(V: np.ndarray, P: np.ndarray, skel, scale: float | None = None) -> list:
    """Registration starts of the template (rest vertices ``V``) on the target points ``P`` from their principal
    axes alone: long axes matched either way, then the body turned about it four ways; each as (world rotations,
    translation, scale) for :class:`o3dskin.fitting.LBSRegistration`. ``scale``: the target's size relative to
    the template's (default: the ratio of their spreads along the long axes, which a crouch shortens)."""
    from .fitting import world_from_relative
    from .skeleton import axis_angle_to_matrix, matrix_to_axis_angle

    def axes(X):
        mu = X.mean(0)
        w, U = np.linalg.eigh(np.cov((X - mu).T))
        o = np.argsort(w)[::-1]
        return mu, U[:, o], np.sqrt(np.maximum(w[o], 1e-12))

    mu_t, A_t, sd_t = axes(V)
    mu_s, A_s, sd_s = axes(P)
    s0 = float(sd_s[0] / sd_t[0]) if scale is None else float(scale)
    j0 = skel.heads[0]
    out = []
    for up in (1.0, -1.0):
        for k in range(4):
            ca, sa = np.cos(np.pi / 2 * k), np.sin(np.pi / 2 * k)
            B = np.stack([up * A_s[:, 0], ca * A_s[:, 1] + sa * A_s[:, 2], -sa * A_s[:, 1] + ca * A_s[:, 2]], 1)
            if np.linalg.det(B) * np.linalg.det(A_t) < 0:
                B[:, 2] *= -1.0
            R = B @ A_t.T
            poses = np.zeros((skel.n_bones, 3))
            poses[0] = matrix_to_axis_angle(R)
            Rw = world_from_relative(skel.parents, axis_angle_to_matrix(poses))
            t = mu_s - s0 * R @ mu_t
            out.append((Rw, t / s0 - j0 + R @ j0, s0))
    return out


def _similarity(A: np.ndarray, B: np.ndarray):
    """Scale s, rotation R, translation t minimising ||s R a + t - b||^2 (Umeyama)."""
    from .fitting import kabsch

    R, _ = kabsch(A, B)
    ca, cb = A.mean(0), B.mean(0)
    s = float(np.sum((B - cb) * ((A - ca) @ R.T)) / max(np.sum((A - ca) ** 2), 1e-12))
    s = float(np.clip(s, 0.2, 5.0))
    return s, R, cb - s * R @ ca


# a target that shares the template's triangulation is taken vertex for vertex when its vertices, posed onto by
# the template's own, sit within this fraction of the body's size (median; a mirrored copy or an unrelated shape
# with the same faces sits 10+ cm off) and its surface faces outward like the template's
_KNOWN_MAP_MAX_RESIDUAL = 0.02
_KNOWN_MAP_PAIRS = 3000  # vertex pairs the pose and body shape are fitted to


def _shares_triangulation(template: Template, shape) -> bool:
    """Whether the cleaned target is a mesh with the template's own vertices and triangles (any positions)."""
    F = getattr(shape, "faces", None)
    return (bool(getattr(shape, "is_mesh", False)) and len(shape.points) == template.n_vertices
            and F is not None and F.shape == template.faces.shape and np.array_equal(F, template.faces))


def _signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b - a, c - a)).sum() / 6.0)


def _known_map(template, shape, reg, info, seed, t0, k):
    """The correspondence of a target sharing the template's triangulation: vertex i is template vertex i
    (confidence 1), the registration fitted to those pairs gives pose, scale and the body-adapted rest shape.
    ``None`` when the shared triangulation does not carry the template's body (mirrored, or another shape)."""
    import time

    from .fitting import bone_rotations, relative_from_world
    from .skeleton import matrix_to_axis_angle
    from .synth import _vertex_bary, _vertex_triangles

    V, F, P = template.vertices, template.faces, shape.points
    nv = len(V)
    diag = float(np.linalg.norm(P.max(0) - P.min(0)))
    if np.sign(_signed_volume(P, F)) != np.sign(_signed_volume(V, F)):
        info["shared_triangulation"] = "not used: the target's surface faces inward (a mirrored copy?)"
        return None
    ids = np.sort(np.random.default_rng(seed + 6).choice(nv, min(nv, _KNOWN_MAP_PAIRS), replace=False))
    # every bone's rotation straight from its points (any pose), then pose, size and translation on the pairs
    s0, R, t = _similarity(V[ids], P[ids])
    Rw = bone_rotations(template.weights, V, P, template.parents, root_rotation=R)
    j0 = template.joints[0]
    reg.c[:] = 0.0
    reg.scale = s0
    trans = t / s0 - j0 + R @ j0
    for max_d in (0.3, 0.1, 0.05):
        Rw, trans, _ = reg.step(Rw, trans, max_d, -1.0, lam_pose=_LAM_POSE_FINAL, pairs=(ids, P[ids]),
                                solve_scale=True)
    dist = np.linalg.norm(reg.posed(Rw, trans, ids)[0] - P[ids], axis=1)
    res = float(np.median(dist)) / max(diag, 1e-12)
    info["shared_triangulation_residual"] = res
    if res > _KNOWN_MAP_MAX_RESIDUAL:
        info["shared_triangulation"] = f"not used: posed onto its own vertices the template is {res:.3f} of the " \
                                       "body's size off"
        return None
    # the body shape (free-form and the shape model) and the pose, on the fixed pairs
    for max_d in (0.05, 0.02, 0.01, 0.01):
        Rw, trans, _ = reg.step(Rw, trans, max_d, -1.0, lam_pose=_LAM_POSE_FINAL, pairs=(ids, P[ids]),
                                solve_shape=True, lam_shape=_LAM_SHAPE_FINAL, solve_scale=True,
                                shape_prior=_SHAPE_PRIOR_FINAL, morph_prior=_MORPH_PRIOR)
    _, _, G = reg.posed(Rw, trans, ids[:1])
    tri = _vertex_triangles(F, nv)
    bary = _vertex_bary(F, tri, nv)
    info.update(shared_triangulation="used: vertex i of the target is vertex i of the template", hypothesis=-1,
                scale=reg.scale, mean_confidence=1.0, judged_confidence=1.0,
                registration_rms=float(np.sqrt(np.mean(np.sum((reg.posed(Rw, trans, ids)[0] - P[ids]) ** 2, 1)))))
    info["t_total"] = time.perf_counter() - t0
    poses = matrix_to_axis_angle(relative_from_world(template.skeleton.parents, Rw))
    return Correspondence(C=None, p2p=np.arange(nv), template_tri=tri, template_bary=bary, confidence=np.ones(nv),
                          pose=poses, trans=trans, template_points=V.copy(), info=info,
                          adapted_vertices=reg.rest_vertices().copy(), scale=reg.scale,
                          registered_vertices=P.copy(), registered_joints=reg.scale * G[:, :3, 3], k=int(k),
                          _template=template, _target=shape)


def prepare_template(template: Template) -> None:
    """Load (or compute and cache) the template's data :func:`correspond` uses — its tips' geodesic fields and rings,
    spectral basis, joint regressor — ahead of the first call, e.g. while a target is still being read or cleaned
    elsewhere (the command line cleans a point cloud in a forked process meanwhile). The same data the first call
    would build; ~0.05 s for the embedded template from the disk cache."""
    from .skeleton_transfer import joint_regressor

    _template_data(template)
    joint_regressor(template)


def correspond(template: Template, target, *, k: int = 50, landmarks=None, refine: bool = True, seed: int = 0,
               max_basis_points: int = 6000, n_hypotheses: int = 2, n_registrations: int = 2,
               shared_topology: bool = True, hand_search: bool = False, progress=None) -> Correspondence:
    """Automatic correspondence between ``template`` and ``target`` (a cleaned :class:`o3dskin.geometry.Shape`,
    or anything :func:`o3dskin.geometry.as_shape` accepts, which is then cleaned).

    1. geodesic extremities of the target (heat method on the mesh, a decimation of it, or a point sample),
       labelled head / hands / feet by their geodesic distance matrix and blob sizes: ``n_hypotheses``
       labellings, each with its left/right mirror;
    2. for each labelling, *geodesic rings* around every tip (level sets of the distance to it, at levels
       relative to the body's size) are paired with the template's; their centroids lie on the limb axes, so a
       similarity + LBS pose fit to them puts every limb in place without any front/back ambiguity;
    3. the ``n_registrations`` labellings whose rings fit best are registered to the surface (closest points
       both ways, the rings kept as anchors, global scale and a low-frequency rest-shape displacement solved
       too); the best surface fit wins — a mirrored labelling means a body facing backwards, which cannot fit;
    4. the winner is refined and every target point is embedded on the template's rest surface (closest point
       of the registered template: triangle + barycentric), with a confidence from distance and normal
       agreement (after second looks at doubtful labellings, and last steps that pair target points with the
       template only).  ``C`` (``k`` eigenfunctions) is the functional map of that point map, computed on first
       access of ``basis_target``.

    ``landmarks``: optional (m, 2) integer pairs (template vertex, target point index) that are trusted; they
    join the ring pairs with a high weight.

    ``shared_topology``: a mesh with the template's own vertices and triangles (a copy of it re-posed,
    re-shaped or moved, as exported by MakeHuman) is mapped vertex for vertex, with only the registration fitted
    to those pairs (``info["shared_triangulation"]`` says whether it was, or why not: a mirrored copy or another
    body under the same triangles gets the automatic map). ``False``: always the automatic map.

    ``hand_search``: after everything else, each registered hand, held rigid, is scored turned about its wrist
    over a grid of turns; the best two are refitted alone and kept where they explain the target near the hand
    better (a hand that settled 30-50 degrees off, its fingers 8-16 cm from the truth). Better hands on clouds
    and remeshes (the benchmark's clouds: joints 15.3 / 55.0 -> 11.0 / 37.3 mm mean / max, map 0.72 -> 0.63 cm;
    remeshed joints 8.0 / 38.1 -> 4.5 / 24.3 mm), ~0.3-0.7 s more; off by default here, on in
    :func:`o3dskin.rig.rig`. Before the hands, an arm that leaves the target near its shoulder unexplained (a
    hand resting on the head whose arm was registered hanging down) is posed afresh: rigid poses of its upper
    arm and forearm (directions on a sphere) scored against the target points no other part explains, the best
    three refitted alone and kept where they explain the target near the shoulder better (``info["arms_moved"]``;
    ~0.05 s where no arm is doubtful, ~1 s where one is searched).
    """
    from .basis import _blas_single_thread
    from .geometry import Shape, as_shape, clean

    # a Shape that was never cleaned (no normals) is cleaned like any other input
    shape = target if isinstance(target, Shape) and target.normals is not None else clean(as_shape(target))
    coarse = shape.is_mesh and shape.n_points < _COARSE_MESH and not (shared_topology and
                                                                    _shares_triangulation(template, shape))
    fine = _densified(shape) if coarse else None
    # small dense solves: single-threaded BLAS is several times faster than two spinning threads
    with _blas_single_thread():
        out = _correspond(template, shape if fine is None else fine, k=k, landmarks=landmarks, refine=refine,
                          seed=seed, max_basis_points=max_basis_points, n_hypotheses=n_hypotheses,
                          n_registrations=n_registrations, shared_topology=shared_topology, progress=progress,
                          hand_search=hand_search)
    return out if fine is None else _restricted(out, shape)


# a mesh with fewer vertices (a low-poly character) is mapped through its midpoint subdivision, to at least
# _DENSIFIED vertices (see _densified)
_COARSE_MESH = 1000
_DENSIFIED = 3000


def _densified(shape):
    """A coarse mesh (fewer than ``_COARSE_MESH`` vertices) subdivided at its edges' midpoints until it has
    ``_DENSIFIED``, its own vertices first. On a few hundred vertices
    ~10 cm apart the geodesic rings and the registration's closest points have too little to hold on to (a
    370-vertex figure's joints 21.7 -> 7.3 cm mean off, confidence 0.21 -> 0.59; 600-vertex remeshes 2.37 ->
    0.89 cm). (Not finer meshes: the midpoints lie on the chords, off a curved surface — 1500-vertex remeshes
    0.65 -> 0.70 cm.)"""
    from .geometry import Shape, midpoint_subdivision, vertex_normals

    V, F = shape.points, shape.faces
    for _ in range(4):  # (each step ~4x the vertices)
        V, F = midpoint_subdivision(V, F)
        if len(V) >= _DENSIFIED:
            break
    return Shape(points=V, faces=F, normals=vertex_normals(V, F), report=dict(shape.report),
                 name=shape.name)


def _restricted(out: "Correspondence", shape) -> "Correspondence":
    """The correspondence of a mesh's subdivision (:func:`_densified`) for the mesh's own vertices (the first
    ``shape.n_points`` of it)."""
    from dataclasses import replace

    n = shape.n_points
    info = dict(out.info, densified=len(out.p2p))
    P = shape.points
    if "tips_target" in info:  # (the nearest own vertex of each tip)
        info["tips_target"] = [int(np.argmin(np.einsum("ij,ij->i", P - q, P - q)))
                               for q in out._target.points[np.asarray(info["tips_target"], np.int64)]]
    return replace(out, p2p=out.p2p[:n], template_tri=out.template_tri[:n], template_bary=out.template_bary[:n],
                   confidence=out.confidence[:n], template_points=out.template_points[:n], info=info,
                   _target=shape, _bases={})


def _correspond(template, target, *, k, landmarks, refine, seed, max_basis_points, n_hypotheses, n_registrations,
                shared_topology, progress, hand_search=False):
    import time

    from .fitting import relative_from_world, world_from_relative
    from .skeleton import axis_angle_to_matrix, matrix_to_axis_angle

    t0 = time.perf_counter()
    shape = target  # (cleaned: :func:`correspond`)
    P = shape.points
    n = len(P)
    nrm = shape.normals
    lm = None
    if landmarks is not None:
        lm = np.asarray(landmarks, dtype=np.int64).reshape(-1, 2)
        if lm.size and (lm[:, 0].min() < 0 or lm[:, 0].max() >= template.n_vertices or lm[:, 1].min() < 0
                        or lm[:, 1].max() >= n):
            raise ValueError(f"landmarks: template indices must be < {template.n_vertices} and target indices < {n}")
    td = _template_data(template)
    info: dict = {}
    V = template.vertices
    nv = len(V)
    skel = template.skeleton
    j0 = template.joints[0]
    K = SHAPE_K
    from .skeleton_transfer import joint_regressor

    sm = template.shape_model
    reg = LBSRegistration(V, template.faces, template.weights, skel, P, nrm, max_points=_REG_POINTS, seed=seed + 1,
                          shape_basis=td["Phi"][:, 1:K + 1], shape_evals=td["evals"][1:K + 1], virtual=td["rings"],
                          joint_regressor=joint_regressor(template), morph_basis=None if sm is None else sm.vertices,
                          morph_joints=None if sm is None else sm.joints, single_precision=_SINGLE_PRECISION)

    def fit(r, ids, tgt):
        """Similarity, then LBS pose + scale on fixed pairs (registration ``r``, a private copy); returns
        (Rw, trans, scale, pair distances)."""
        s0, R, t = _similarity(r.V[ids], tgt)
        poses = np.zeros((skel.n_bones, 3))
        poses[0] = matrix_to_axis_angle(R)
        r.c[:] = 0.0
        r.scale = s0
        poses, trans = r.fit_pairs(poses, t / s0 - j0 + R @ j0, ids, tgt, scales=(0.3, 0.12, 0.05),
                                   solve_scale=True)
        Rw = world_from_relative(skel.parents, axis_angle_to_matrix(poses))
        return Rw, trans, r.scale, _rownorm(r.posed(Rw, trans, ids)[0] - tgt)

    if shared_topology and _shares_triangulation(template, shape):
        # ---- 0. the template's own triangulation (a copy re-posed, re-shaped, moved): vertex i is vertex i
        out = _known_map(template, shape, reg, info, seed, t0, k)
        if out is not None:
            return out
    # ---- 1. geodesic extremities and their labellings
    Ps, Fs, ms, geoS = _geodesic_domain(shape, max_basis_points, seed)
    tipS, fieldsS = geodesic_tips(geoS, len(Ps), 6, seed=seed)
    aS = tip_areas(fieldsS, ms)
    rootAS = float(np.sqrt(ms.sum()))
    hyps = label_hypotheses(td["fields"][:, td["tips"]], fieldsS[:, tipS], td["areas"], aS, n_keep=n_hypotheses,
                            sides=True)
    hyps += core_labellings(td["fields"][:, td["tips"]], fieldsS[:, tipS], td["rootA"], rootAS, td["areas"], aS)
    hyps += upper_labellings(td["fields"][:, td["tips"]], fieldsS[:, tipS], td["rootA"], rootAS, td["areas"], aS)
    # each labelling's head settles on the top of the head (away from its feet); new points join the tips
    heads: dict = {}
    extent = _tip_extent(fieldsS[:, tipS])
    tipS, fieldsS = list(tipS), list(fieldsS)
    for perm in hyps:
        if perm[3] < 0:  # no feet to settle it against
            continue
        key = (int(perm[0]), int(perm[3]), int(perm[4]))
        if key not in heads:
            top = settled_head(fieldsS[key[0]], np.array([fieldsS[key[1]], fieldsS[key[2]]]), extent)
            if top == tipS[key[0]]:
                heads[key] = key[0]
            elif top in tipS:
                heads[key] = tipS.index(top)
            else:
                tipS.append(top)
                fieldsS.append(geoS(top))
                heads[key] = len(tipS) - 1
        perm[0] = heads[key]
    tipS, fieldsS = np.array(tipS), np.array(fieldsS)
    ordersS = np.argsort(fieldsS, axis=1, kind="stable")  # (each tip's field sorted once for every labelling)
    info["t_geodesics"] = time.perf_counter() - t0
    # ---- 2. ring pairs and a pose fit per labelling
    def pair_fit(item):
        """One labelling: its ring pairs, the pose fit to them, unusable limbs dropped."""
        h, perm = item
        r = reg.copy()
        # tips a labelling leaves out (-1: head and feet only, both arms start hanging down; head and hands only,
        # both legs start straight) are dropped from the start, with the torso rings
        absent = [q for q in range(5) if perm[q] < 0]
        perm = np.where(perm < 0, perm[0], perm)
        RgS, keysS = geodesic_rings(fieldsS[perm], ms,
                                    ring_units(fieldsS[perm][:, tipS[perm]], rootAS, td["lengths"]),
                                    orders=ordersS[perm])
        both = [(i, td["ring_keys"][kk]) for i, kk in enumerate(keysS) if kk in td["ring_keys"]]
        iS = np.array([a for a, _ in both], np.int64)
        ids = np.concatenate([nv + np.array([b for _, b in both], np.int64), td["tips"]])
        roles = np.concatenate([[keysS[a][0] for a, _ in both], np.arange(5)])
        tgt = np.vstack([_trimmed_centroids(RgS[iS], Ps), Ps[tipS[perm]]])
        if lm is not None and len(lm):
            rep = max(1, len(ids) // (4 * len(lm)))
            ids = np.concatenate([ids, np.repeat(lm[:, 0], rep)])
            roles = np.concatenate([roles, np.full(rep * len(lm), -1)])
            tgt = np.vstack([tgt, np.repeat(P[lm[:, 1]], rep, axis=0)])
        dropped = [TIP_ROLES[q] for q in absent]
        if absent:
            keep = ~np.isin(roles, absent + [5])
            ids, tgt, roles = ids[keep], tgt[keep], roles[keep]
        Rw, trans, scale, dist = fit(r, ids, tgt)
        # a limb whose tip is not among the extremities (a hand fused with a thigh, a foot tucked under, a head
        # fused with the hands raised onto it): its rings cannot fit; drop that limb (and the torso rings, whose
        # limb mask it spoils) and fit again; the surface registration places it. The head only first and while
        # three limbs keep their rings (after a foot was dropped, a stylised character's big head was dropped
        # instead of its other, unfit foot)
        kept = []
        for _ in range(0 if absent else 2):
            med = np.array([np.median(dist[roles == q]) if np.any(roles == q) else 0.0 for q in range(6)])
            present = [q for q in range(1, 5) if np.any(roles == q)]
            worst = max(present + ([0] if np.any(roles == 0) and len(present) >= 3 and not dropped else []),
                        key=lambda q: med[q])
            others = [med[q] for q in range(5) if q != worst and np.any(roles == q)]
            if len(present) <= 2 or med[worst] <= max(0.05, 2.5 * float(np.median(others))):
                break
            keep = (roles != worst) & (roles != 5)
            if worst == 0:
                # a head dropped keeps its tip: the top of the head (settled away from the feet) is sound where
                # its rings are not (raised hands on the head shortcut them); without it a raised-arms cloud with
                # exact normals ended with its arms on the head, or its legs crossed. (The tip's pair is the
                # head's only one on a template vertex: its rings' are on virtual vertices, >= nv.)
                keep |= (roles == 0) & (ids < nv)
            if TIP_ROLES[worst].startswith("hand"):
                # the labelling with this hand's rings kept (and the limbs dropped so far dropped), for a second
                # look: a raised or bent arm whose hand merely fits worse than the rest. Each dropped hand gets
                # its own: a crouched body whose left hand rests on it and whose right arm is raised drops the
                # left hand first, and keeping it also keeps the wrong tip
                kept.append(dict(h=h, perm=perm, ids=ids, tgt=tgt, Rw=_limbs_down(skel, Rw, dropped), trans=trans,
                                 scale=scale, hand_kept=TIP_ROLES[worst]))
            ids, tgt, roles = ids[keep], tgt[keep], roles[keep]
            Rw, trans, scale, dist = fit(r, ids, tgt)
            dropped.append(TIP_ROLES[worst])
        # a hand that is no extremity touches the body — most often hanging at the thigh: start its arm down; a
        # leg without pairs (the other leg has them) starts straight below the spine
        Rw = _limbs_down(skel, Rw, dropped)
        return dict(h=h, perm=perm, ids=ids, tgt=tgt, Rw=Rw, trans=trans, scale=scale, pair=float(np.median(dist)),
                    roles=roles, dist=dist, dropped=dropped, kept=kept)

    # ---- 3. surface registration of the best few; the best surface fit wins
    # a quick surface registration of every labelling (few points, few steps) ranks them; the best few get
    # the full one (the screening follows the pair fits in the same forked child, below)
    screen0 = reg.resampled(800, seed + 2)
    schedule = _SCREEN_STEPS + ((0.03, 0.5), (0.03, 0.5), (0.02, 0.6), (0.02, 0.6))

    def full_fit(c, r=None, steps=schedule, start=None):
        """The registration of labelling ``c`` on ``r`` (default ``reg``) by ``steps`` (default: the full schedule)
        from its ring fit, ``r``'s shape and scale reset; ``start``: (Rw, trans, shape, scale) of a fit the steps
        continue instead."""
        r = reg if r is None else r
        if start is None:
            Rw, trans = c["Rw"], c["trans"]
            r.c[:] = 0.0
            r.scale = c["scale"]
        else:
            Rw, trans, shape_s, r.scale = start
            r.c[:] = shape_s
        for max_d, cmin in steps:
            Rw, trans, _ = r.step(Rw, trans, max_d, cmin, solve_shape=True, lam_shape=1e-3,
                                  anchors=(c["ids"], c["tgt"]), anchor_weight=_ANCHOR_WEIGHT, solve_scale=True)
        return Rw, trans

    def screen_one(c):
        screen = screen0.copy()
        Rw, trans = full_fit(c, screen, _SCREEN_STEPS)
        energy = _pose_energy(skel, Rw)
        # surface fit first; among fits alike, the least contorted pose (crossed legs can fit a surface too); the
        # fit itself is kept: a second opinion's registration continues it (below)
        return energy, screen.residual(Rw, trans) + _ENERGY_WEIGHT * energy, (Rw, trans, screen.c.copy(),
                                                                               screen.scale)

    def full_result(c):
        """:func:`full_fit` of ``c`` on its own copy of ``reg``: (Rw, trans, residual, shape, scale)."""
        r = reg.copy()
        Rw, trans = full_fit(c, r)
        return Rw, trans, r.residual(Rw, trans), r.c.copy(), r.scale

    # the facing test (below): the chosen labelling and its relatives (its mirror — the body turned to face the
    # other way —, feet or hands swapped) fitted with a plausible human shape only (the template's body-shape
    # model, no free-form displacement, which can reshape a back into a front or bend crossed legs onto straight
    # ones); a body facing the wrong way fits worse
    face0 = reg.resampled(_FACING_POINTS, seed + 4)

    def facing_fit(cc):
        face = face0.copy()
        face.c[:] = 0.0
        if face.b is not None:
            face.b[:] = 0.0
        face.scale = cc["scale"]
        R2, t2 = cc["Rw"], cc["trans"]
        for max_d, cmin in schedule:
            R2, t2, _ = face.step(R2, t2, max_d, cmin, anchors=(cc["ids"], cc["tgt"]),
                                  anchor_weight=_ANCHOR_WEIGHT, solve_scale=True, morph_prior=_MORPH_PRIOR)
        return face.residual(R2, t2) + _ENERGY_WEIGHT * _pose_energy(skel, R2)

    st: dict = {}  # what the stages below decide (in this process, between the maps)

    def candidates(fits):
        """The labellings' pair fits recorded, each labelling once (as its unusable limbs are dropped)."""
        cands, seen = [], set()
        for f in fits:
            h, roles, dist = f.pop("h"), f.pop("roles"), f.pop("dist")
            dropped = f.pop("dropped")
            info[f"hypothesis_{h}_pairs"] = f["pair"]
            info[f"hypothesis_{h}_tips"] = [int(x) for x in f["perm"]]
            info[f"hypothesis_{h}_roles"] = [round(float(np.median(dist[roles == q])), 4) if np.any(roles == q)
                                             else None for q in range(6)]
            if dropped:
                info[f"hypothesis_{h}_dropped"] = ",".join(dropped)
            key = tuple(int(f["perm"][q]) if np.any(roles == q) else -1 for q in range(5))
            if key in seen:  # the same labelling once its unusable limbs are dropped
                continue
            seen.add(key)
            cands.append(dict(f, h=h, roles=roles))
            if progress:
                progress(h + 1, len(hyps) + max(1, n_registrations))
        info["t_pairs"] = time.perf_counter() - t0
        st["cands"] = cands
        return cands

    def screened(scores):
        """The screening recorded and the labellings ranked by it: the best few get the full registration, and
        their facing tests beside them where those are the same few fits whichever wins (the items of both)."""
        cands = st["cands"]
        info["t_screen"] = time.perf_counter() - t0
        for c, (energy, sc, fit_s) in zip(cands, scores):
            c["energy"], c["screen"], c["screened"] = energy, sc, fit_s
            info[f"hypothesis_{c['h']}_screen"] = c["screen"]
            info[f"hypothesis_{c['h']}_energy"] = c["energy"]
        cands.sort(key=lambda c: c["screen"])
        n_full = max(1, n_registrations)
        if len(cands) > 1 and cands[0]["screen"] < _CLEAR_WIN * cands[1]["screen"]:
            n_full = 1  # a clear winner already: the full registration of the runner-up would not change the choice
        info["full_registrations"] = n_full
        # the best few at once (two cores), their facing tests beside them: whichever wins, its facing test
        # (itself and its relatives) is among theirs — a single one is the choice already; of two, most often each
        # is the other's relative, the tests of both the same few fits (when they are not, the winner's test
        # follows them)
        family = {id(x): _relatives(x, cands, _FACING_KINDS) for x in cands[:n_full]}
        early: list = []
        for x in cands[:n_full]:
            early += [y for y in ([x] + family[id(x)] if family[id(x)] else []) if all(y is not z for z in early)]
        if not _FACING_BESIDE or any(len(early) != ((1 + len(family[id(x)])) if family[id(x)] else 0)
                                     for x in cands[:n_full]):
            early = []  # (a fit that could be wasted: one of them has another test, or none)
        st.update(n_full=n_full, family=family, early=early)
        return [("full", x) for x in cands[:n_full]] + [("facing", x) for x in early]

    def full_registered(done):
        """The full registrations recorded and the best registered labelling chosen; its facing test (itself
        and its relatives) unless it was made beside them (the items of that test)."""
        cands, n_full, early = st["cands"], st["n_full"], st["early"]
        fulls = done[:n_full]
        st["early_fits"] = {id(y): f for y, f in zip(early, done[n_full:])}
        for c, f in zip(cands, fulls):
            c["registered"] = f  # (a second opinion on it takes this registration as it is)
        info["t_full"] = time.perf_counter() - t0
        best = None
        for j, (c, (Rw, trans, res, shape_j, scale_j)) in enumerate(zip(cands, fulls)):
            info[f"hypothesis_{c['h']}_residual"] = res
            # the full fit (more points, more steps, more shape freedom) and the quick one both judge: with all its
            # freedom a body facing backwards can be bent and reshaped onto a surface, the quick fit tells it better
            res += _ENERGY_WEIGHT * _pose_energy(skel, Rw) + c["screen"]
            if best is None or res < best[0]:
                best = (res, c, Rw, trans, shape_j, scale_j)
            if progress:
                progress(len(hyps) + j + 1, len(hyps) + n_full)
        st["best"] = best
        rel = st["family"][id(best[1])]
        return [("facing", x) for x in [best[1]] + rel] if rel and not early else []

    diag = shape.diagonal
    Fm = template.faces

    last_surface: list = [None]  # (posed vertices, their ClosestOnMesh): one registered surface asked again

    def explained(posed, idx):
        """How well the posed template vertices ``posed`` explain each target point ``P[idx]``: near its surface
        and facing the same way (1 on the surface, 0 far or facing away); with the closest triangles and their
        barycentric coordinates. The same ``posed`` array asked again (the hands' search, the final embedding)
        reuses its surface's search structure."""
        from .synth import ClosestOnMesh

        Q = P[idx]
        last = last_surface[0]
        faces = None
        if last is not None and last[0] is posed:
            surface = last[1]
        else:
            # points around one limb (the hands' refits): only the triangles that can explain them — beyond
            # _EXPLAIN_REACH x diag of every point, a triangle's explanation is below e^-25 — get a search structure
            lo, hi = _lo_hi(Q)
            lo, hi = lo - _EXPLAIN_REACH * diag, hi + _EXPLAIN_REACH * diag
            s_lo, s_hi = _lo_hi(posed)
            near = None
            if np.any(lo > s_lo) or np.any(hi < s_hi):  # (else every triangle can)
                corners = posed[Fm]
                near = np.flatnonzero(np.all((corners.max(1) >= lo) & (corners.min(1) <= hi), axis=1))
            if near is not None and len(near) < _EXPLAIN_LOCAL * len(Fm):
                faces = near
                surface = ClosestOnMesh(posed, Fm[near])
            else:
                surface = ClosestOnMesh(posed, Fm)
                last_surface[0] = (posed, surface)
        q, tri, bary = surface(Q)
        if faces is not None:
            tri = faces[tri]
        d = _rownorm(q - Q)
        fn = _cross(posed[Fm[tri, 1]] - posed[Fm[tri, 0]], posed[Fm[tri, 2]] - posed[Fm[tri, 0]])
        fn /= np.maximum(_rownorm(fn), 1e-12)[:, None]
        return np.exp(-(d / (0.02 * diag)) ** 2) * np.clip(_rowdot(fn, nrm[idx]), 0.0, 1.0), tri, bary

    # a large target's looks draw their points from a random sample of it; candidates' confidences are compared on
    # another, smaller one (their means over _COMPARE_POINTS differ from the full ones by ~0.002, less than
    # any two candidates compared apart); only the chosen one embeds every point
    large = n > _PROBE_POINTS
    probe = np.sort(np.random.default_rng(seed + 6).choice(n, _PROBE_POINTS, replace=False)) if large \
        else slice(None)
    subset = n > _COMPARE_POINTS
    compare = np.sort(np.random.default_rng(seed + 7).choice(n, _COMPARE_POINTS, replace=False)) if subset \
        else slice(None)

    def finish(r0, Rw, trans, shape_c, scale, steps=_REFINE, lam_pose=_LAM_POSE_FINAL, resample=True, threads=1,
               embed=True):
        """---- 4. refinement (on a denser sample, unless ``resample`` is off; each step on ``threads``) and
        embedding of the target (its ``compare`` points; ``embed=False``: none, ``conf``, ``tri``, ``bary`` None)
        on the template's surface."""
        dense = resample and refine and _REFINE_POINTS != _REG_POINTS
        r = r0.resampled(_REFINE_POINTS, seed + 3) if dense else r0.copy()
        r.c[:] = shape_c
        r.scale = scale
        rms = None
        if refine:
            for max_d, cmin, both_ways in steps:
                Rw, trans, rms = r.step(Rw, trans, max_d, cmin, solve_shape=True, lam_shape=_LAM_SHAPE_FINAL,
                                        lam_pose=lam_pose, solve_scale=True, shape_prior=_SHAPE_PRIOR_FINAL,
                                        morph_prior=_MORPH_PRIOR, both_ways=both_ways, threads=threads)
        posed_all, _, G = r.posed(Rw, trans)
        posed = posed_all[:nv]
        if embed:
            conf, tri, bary = explained(posed, compare)
        else:  # (its surface's search structure all the same, for the questions asked of it later)
            from .synth import ClosestOnMesh

            conf = tri = bary = None
            last_surface[0] = (posed, ClosestOnMesh(posed, Fm))
        return dict(Rw=Rw, trans=trans, rms=rms, posed=posed, joints=r.scale * G[:, :3, 3], tri=tri, bary=bary,
                    conf=conf, rest=r.rest_vertices().copy(), scale=r.scale, state=r.state())

    # ---- 5. a second look at the arms: the chosen labelling and its facing relatives each with the hand they
    # dropped kept (a raised or bent arm, not a hand at the thigh); each look gets the full registration while the
    # choice is refined, and the one whose registered template explains the target best wins
    n_probe = _PROBE_POINTS if large else n
    sub = np.random.default_rng(seed + 5).choice(n_probe, min(n_probe, _LOOK_POINTS), replace=False)  # in probe
    look_idx = probe[sub] if large else sub  # ... in the target

    def registered(x):
        """Labelling ``x`` registered in full: (its copy of ``reg``, Rw, trans). The full registration made of it
        already, if any; else one continuing its screening fit (:func:`screen_one`: the schedule's first three
        steps, made there on fewer points) with the schedule's other steps; else the whole schedule."""
        r2 = reg.copy()
        if x.get("registered") is not None:
            R2, t2, _, shape_x, scale_x = x["registered"]
            return r2, *full_fit(x, r2, (), (R2, t2, shape_x, scale_x))
        if x.get("screened") is None:
            return r2, *full_fit(x, r2)
        return r2, *full_fit(x, r2, schedule[len(_SCREEN_STEPS):], x["screened"])

    def look(x, q_ref=None):
        """Labelling ``x`` registered in full (:func:`registered`), with how well it explains the look sample; and
        refined at once (:func:`finish`) if it explains it better than ``q_ref`` (it may be the one chosen: in the
        same process, while the other looks run). Returns (registration state, Rw, trans, q, refined or None)."""
        r2, R2, t2 = registered(x)
        q = float(explained(r2.posed(R2, t2)[0][:nv], look_idx)[0].mean())
        f2 = finish(r2, R2, t2, r2.c.copy(), r2.scale) if q_ref is not None and q > q_ref else None
        return r2.state(), R2, t2, q, f2

    def refined(x):
        """Labelling ``x`` registered in full (:func:`registered`) and refined (:func:`finish`)."""
        r2, R2, t2 = registered(x)
        return finish(r2, R2, t2, r2.c.copy(), r2.scale)

    def refined_look(lk):
        """:func:`refined` of a labelling :func:`look` registered already (and perhaps refined)."""
        if lk[4] is not None:
            return lk[4]
        r2 = reg.with_state(lk[0])
        return finish(r2, lk[1], lk[2], r2.c.copy(), r2.scale)

    def better_look(q_ref, xs, looked, c, fin, key, margin=0.0, q_reg=None):
        """Among the labellings ``xs`` (registered: ``looked``), the one that explains the look sample better
        than ``q_ref`` (and than ``q_reg``, if given), refined; it replaces (``c``, ``fin``) if its mean
        confidence is higher (by ``margin``). Returns (``c``, ``fin``, the look of ``c`` as registered, before
        its refinement: ``q_reg``, or the replacing labelling's)."""
        qs = [lk[3] for lk in looked]
        j = int(np.argmax(qs))
        info[key] = [round(v, 4) for v in [q_ref] + qs] + [int(x["h"]) for x in xs]
        if qs[j] > _look_bar(q_ref, q_reg):
            f2 = refined_look(looked[j])
            info[key] += [round(float(fin["conf"].mean()), 4), round(float(f2["conf"].mean()), 4)]
            if f2["conf"].mean() > fin["conf"].mean() + margin:
                return xs[j], f2, qs[j]
        return c, fin, q_reg

    def alternatives(c, tried=()):
        """The second opinions of labelling ``c``: the runner-up and the facing test's relatives (the next
        screened labellings where those are fewer), none of ``tried`` (labelling numbers)."""
        alts, seen_h = [], {c["h"], *tried}
        for x in cands[:n_full] + list(rel) + cands[n_full:]:
            if x["h"] not in seen_h:
                alts.append(x)
                seen_h.add(x["h"])
        return alts[:_SECOND_OPINIONS]

    def ahead(xs, bar):
        """The looks of labellings ``xs`` started in a forked process, on the core this one leaves idle (a
        refinement's steps use one): (``xs``, the work under way), or None (nothing to look at, one core).
        This process takes the looks not yet started when it asks for them. A look above ``bar`` (what an
        alternative must beat to be refined, as far as known) is refined at once, beside the other looks."""
        bar = bar if _REFINE_AT_ONCE else None
        return (xs, fork_map_ahead(partial(look, q_ref=bar), xs)) if xs and _WORKERS > 1 else None

    def taken(spec, alts):
        """The looks ``spec`` (:func:`ahead`) made of ``alts``, by rank (waiting for them where ``alts`` are
        the labellings looked at); the work is stopped if they are not needed."""
        pre = {}
        if spec is not None:
            xs, work = spec
            if alts and all(j < len(alts) and alts[j] is x for j, x in enumerate(xs)):
                pre = dict(enumerate(work.result()))
            work.cancel()
        return pre

    def chose(done):
        """The facing test's verdict (``done``: its fits, unless made beside the full registrations): the chosen
        labelling; then how well it, registered but not yet refined, explains the look sample (the yardstick of
        the hand looks, and where there are none, whether the second opinions start ahead, below). The items of
        the next map: the choice's refinement beside its hand looks, if any (else the refinement follows alone)."""
        res, c, Rw, trans, shape_c, scale = st["best"]
        early, rel = st["early"], st["family"][id(c)]
        info["facing_ahead"] = len(early)
        if rel:  # (a template without a shape model: pose and scale only)
            fits = [st["early_fits"][id(x)] for x in [c] + rel] if early else done
            info["facing_test"] = [round(float(f), 5) for f in fits] + [int(x["h"]) for x in rel]
            k = int(np.argmin(fits[1:])) + 1
            if fits[k] < (1.0 - _FACING_MARGIN) * fits[0]:
                c = rel[k - 1]
                Rw, trans = full_fit(c)
                shape_c, scale = reg.c.copy(), reg.scale
        info["t_map"] = time.perf_counter() - t0
        looks = []
        for x in [c] + list(rel):
            looks += [k for k in x.get("kept") or () if all(k is not y for y in looks)]
        looks = looks[:_HAND_LOOKS]
        r1 = reg.copy()
        r1.c[:] = shape_c
        r1.scale = scale
        q0 = float(explained(r1.posed(Rw, trans)[0][:nv], look_idx)[0].mean())
        info["choice_look"] = round(q0, 4)
        st.update(c=c, rel=rel, Rw=Rw, trans=trans, shape_c=shape_c, scale=scale, looks=looks, q0=q0)
        return ([("finish", (Rw, trans, shape_c, scale))] + [("look", (x, q0)) for x in looks]) if looks else []

    tasks = {"full": full_result, "facing": facing_fit, "finish": lambda a: finish(reg, *a),
             "look": lambda a: look(*a)}

    def task(item):
        """One item of the maps below: (``"full"``, labelling): :func:`full_result`; (``"facing"``, labelling):
        :func:`facing_fit`; (``"finish"``, its arguments): the choice's refinement (:func:`finish`); (``"look"``,
        (labelling, yardstick)): :func:`look`."""
        kind, a = item
        return tasks[kind](a)

    # the labellings are independent: their pair fits, the screening of the labellings they leave, the best few's
    # full registrations and facing tests, the choice's refinement beside its hand looks: shared out between this
    # process and one forked child (two cores)
    stages = fork_chain(pair_fit, list(enumerate(hyps)), [(candidates, screen_one), (screened, task),
                                                           (full_registered, task), (chose, task)], _WORKERS)
    cands, n_full, c, rel, looks, q0 = (st[key] for key in ("cands", "n_full", "c", "rel", "looks", "q0"))
    Rw, trans, shape_c, scale = (st[key] for key in ("Rw", "trans", "shape_c", "scale"))
    spec = None  # (labellings, their looks in a forked process)
    q_reg = q0  # (the choice's look as registered, before its refinement)
    if looks:
        fin, looked = stages[4][1][0], stages[4][1][1:]
        c, fin, q_reg = better_look(q0, looks, looked, c, fin, "hand_looks", q_reg=q0)
    else:
        # the first second opinions' registrations start at once in a forked process, on the core the
        # refinement leaves idle, where the map may turn out doubtful: the choice, before its refinement, explains
        # the look sample less than _AHEAD_BELOW; they are stopped if the map is not doubtful. Else the refinement
        # runs alone, undisturbed (the looks, if needed after all, follow it: the same looks)
        spec = ahead(alternatives(c)[:_LOOKS_AHEAD], q0) if q0 < _AHEAD_BELOW else None
        fin = finish(reg, Rw, trans, shape_c, scale)
    conf0 = float(fin["conf"].mean())
    alts = alternatives(c) if conf0 < _SECOND_OPINION_BELOW else []
    pre = taken(spec, alts)  # second opinions already registered (by their rank among the alternatives)

    def bar_of(fin, q_reg):
        """(the look of the refined choice ``fin``, what an alternative's look must beat to be refined)."""
        q_ref = float(explained(fin["posed"], look_idx)[0].mean())
        return q_ref, _look_bar(q_ref, q_reg)

    def opinions(c, fin, q_reg, alts, pre, key, bar):
        """The alternatives ``alts`` (``pre``: those registered already, by rank) against the choice (``c``,
        ``fin``; its look as registered ``q_reg``, None if not known; ``bar``: :func:`bar_of`); returns the
        better explained (as :func:`better_look`)."""
        conf = float(fin["conf"].mean())
        if alts and conf < _FULL_OPINION_BELOW:
            others = fork_map(_call, [partial(refined_look, pre[j]) if j in pre else partial(refined, x)
                                      for j, x in enumerate(alts)], _WORKERS, fork=False)
            scores = [float(f["conf"].mean()) for f in [fin] + others]
            info[key] = [round(v, 4) for v in scores] + [int(x["h"]) for x in alts]
            j = int(np.argmax(scores))
            if j > 0 and scores[j] > scores[0] + _OPINION_MARGIN:
                c, fin, q_reg = alts[j - 1], others[j - 1], None
        elif alts:
            # (each refined as it is looked at where it beats the choice both refined and as registered — rarely
            # more than one, where a bar of the refined choice alone often let all three through)
            rest = iter(fork_map(partial(look, q_ref=bar[1] if _REFINE_AT_ONCE else None),
                                 [x for j, x in enumerate(alts) if j not in pre], _WORKERS, fork=False))
            looked = [pre[j] if j in pre else next(rest) for j in range(len(alts))]
            c, fin, q_reg = better_look(bar[0], alts, looked, c, fin, key, _OPINION_MARGIN, q_reg)
        return c, fin, q_reg

    if conf0 < _SECOND_OPINION_BELOW:
        # the registered template explains the target poorly (a limb labelled wrong, the body upside down): the
        # runner-up and the facing test's relatives (the next screened labellings where those are fewer: a walk
        # frame with both feet dropped has no relatives, and both its best screened labellings faced backwards)
        # get the same full registration and refinement; the best explained target wins. A doubtful map (not a
        # bad one): they are registered, and the one that explains the look sample better than the choice, if
        # any, is refined and compared — better than the choice both refined and as it was registered (the
        # looks compare registrations alike: a refinement can leave the look lower than it found it, 0.77 ->
        # 0.70 on a 51k action cloud, whose alternative at 0.705 was refined for nothing, 0.64 against 0.72).
        # Still doubtful after that: the next few labellings get the same
        # The next round's labellings do not depend on this round's choice (every labelling of it is tried
        # by then): their looks start in a forked process while this round registers and refines its own
        tried = {c["h"]}
        for rnd in range(_OPINION_ROUNDS):
            if rnd:
                alts = alternatives(c, tried) if float(fin["conf"].mean()) < _SECOND_OPINION_BELOW else []
                pre = taken(spec, alts)
                if not alts:
                    break
            tried |= {x["h"] for x in alts}
            bar = bar_of(fin, q_reg)
            spec = ahead(alternatives(c, tried), bar[1]) if rnd + 1 < _OPINION_ROUNDS else None
            c, fin, q_reg = opinions(c, fin, q_reg, alts, pre, "second_opinion" + (f"_{rnd + 1}" if rnd else ""),
                                     bar)
        taken(spec, [])
    if float(fin["conf"].mean()) < _RELABEL_BELOW:
        # no labelling explains the target (its tips mislabelled: the body upside down, a foot taken for the
        # head): the template is registered from the principal axes alone — long axis either way, facing four
        # ways, the best screened —, its tips then label the target's, and that labelling gets the full pipeline;
        # the best explained target wins
        starts = [dict(h=200 + i, perm=c["perm"], ids=np.zeros(0, np.int64), tgt=np.zeros((0, 3)), Rw=Rw0,
                       trans=t0_, scale=s0) for i, (Rw0, t0_, s0) in
                  enumerate(_axis_starts(V, P, skel, scale=rootAS / td["rootA"]))]
        scr = [x[1] for x in fork_map(screen_one, starts, _WORKERS)]
        x = starts[int(np.argmin(scr))]
        r3 = reg.copy()
        R3, t3 = full_fit(x, r3)
        from scipy.optimize import linear_sum_assignment

        D = np.linalg.norm(r3.posed(R3, t3, td["tips"])[0][:, None, :] - Ps[tipS][None, :, :], axis=2)
        perm = np.asarray(linear_sum_assignment(D)[1], np.int64)
        y = pair_fit((300, perm))
        info["relabelled_tips"] = perm.tolist()
        fx, fy = fork_map(_call, [partial(finish, r3, R3, t3, r3.c.copy(), r3.scale), partial(refined, y)],
                          _WORKERS, fork=False)
        scores = [float(f["conf"].mean()) for f in (fin, fx, fy)]
        info["relabelled"] = [round(v, 4) for v in scores]
        j = int(np.argmax(scores))
        if j > 0 and scores[j] > scores[0] + _RELABEL_MARGIN:
            c, fin = (x, fx) if j == 1 else (y, fy)
    info["judged_confidence"] = float(fin["conf"].mean())  # what the choices compared (before step 6)
    info["t_choice"] = time.perf_counter() - t0
    if refine and _POST:
        # ---- 6. the choice made, its registration converged with little damping, last pairing target points
        # with the template only
        chosen = reg.with_state(fin["state"])
        # (nothing runs beside it: each step on both cores)
        # (a large target's sample embedded here would be embedded again in full below)
        fin = finish(chosen, fin["Rw"], fin["trans"], chosen.c, chosen.scale, steps=_POST, lam_pose=_LAM_POSE_POST,
                     resample=False, threads=_WORKERS, embed=not subset)
    info["t_post"] = time.perf_counter() - t0
    moved = ()
    if refine and hand_search and _ARM_SEARCH:
        # ---- 7a. an arm that leaves the target near its shoulder unexplained posed afresh
        fin, moved = _refit_arms(fin, reg.with_state(fin["state"]), P, nrm, skel, template.weights, explained,
                                 info, seed)  # (no shape or scale changed either)
        if moved:
            info["arms_moved"] = ",".join(moved)
    info["t_arms"] = time.perf_counter() - t0
    if refine and hand_search:
        # ---- 7. each hand turned about its wrist where the target near it says so
        fin, turned = _refit_hands(fin, reg.with_state(fin["state"]), P, nrm, skel, template.weights, explained,
                                   info, seed)  # (the hands' refits change no shape or scale)
        if (turned or moved) and not subset:  # the turned registration's embedding (below for a large target)
            fin["conf"], fin["tri"], fin["bary"] = explained(fin["posed"], slice(None))
    info["t_hands"] = time.perf_counter() - t0
    if subset:  # the choice's embedding of every target point
        fin["conf"], fin["tri"], fin["bary"] = explained(fin["posed"], slice(None))
    if c.get("hand_kept"):
        info["hand_kept"] = c["hand_kept"]
    # the nearest target point of each tip (five queries need no tree of every point)
    info.update(hypothesis=c["h"], tips_target=[int(np.argmin(np.einsum("ij,ij->i", P - q, P - q)))
                                                for q in Ps[tipS[c["perm"]]]])
    if fin["rms"] is not None:
        info["registration_rms"] = fin["rms"]
    Rw, trans, conf, tri, bary = fin["Rw"], fin["trans"], fin["conf"], fin["tri"], fin["bary"]
    poses = matrix_to_axis_angle(relative_from_world(skel.parents, Rw))
    tpts = np.einsum("nk,nkd->nd", bary, V[Fm[tri]])
    p2p_full = Fm[tri, np.argmax(bary, 1)]
    info["scale"] = fin["scale"]
    info["mean_confidence"] = float(conf.mean())
    info["t_total"] = time.perf_counter() - t0
    out = Correspondence(C=None, p2p=p2p_full, template_tri=tri, template_bary=bary, confidence=conf, pose=poses,
                         trans=trans, template_points=tpts, info=info, adapted_vertices=fin["rest"],
                         scale=fin["scale"], registered_vertices=fin["posed"].copy(), registered_joints=fin["joints"],
                         k=int(k), _template=template, _target=shape)
    return out
