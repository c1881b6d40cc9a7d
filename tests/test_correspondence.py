"""Automatic correspondence (issue 3). Tolerances are what the pipeline reaches today with a margin; the
issue's figure (1 cm on every kind) is tracked by benchmarks/bench_correspondence.py."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from o3dskin.correspondence import MeshGraphGeodesics, SheetGeodesics, correspond, orientation_score
from o3dskin.geometry import as_shape, clean, vertex_normals
from o3dskin.lbs import lbs
from o3dskin.posing import PoseSampler
from o3dskin.skeleton import forward_kinematics
from o3dskin.skeleton_transfer import joint_regressor
from o3dskin.synth import Generator


def _err(cor, truth):
    return np.linalg.norm(cor.template_points - truth, axis=1)


def _case_err(tpl, gen_seed, i, kind, style):
    """Mean map error (m) of the generator's case ``i`` (``correspond`` seeded with ``i``)."""
    c = Generator(gen_seed).case(i, kind=kind, style=style)
    sh = clean(as_shape(c.points, c.faces if len(c.faces) else None))
    return float(_err(correspond(tpl, sh, seed=i), c.template_points[sh.index_map]).mean())


@pytest.mark.parametrize("shared", [True, False], ids=["vertex-for-vertex", "automatic"])
def test_template_onto_itself_is_identity(tpl, shared):
    sh = clean(as_shape(tpl.vertices, tpl.faces))
    cor = correspond(tpl, sh, shared_topology=shared)
    e = _err(cor, tpl.vertices[sh.index_map])
    assert cor.info.get("shared_triangulation", "").startswith("used") == shared
    if shared:
        assert e.max() < 1e-12 and np.array_equal(cor.p2p, np.arange(tpl.n_vertices))
    assert e.mean() < 0.01 and np.percentile(e, 90) < 0.02
    assert cor.p2p.shape == (sh.n_points,) and cor.confidence.shape == (sh.n_points,)
    np.testing.assert_allclose(cor.template_bary.sum(1), 1.0, atol=1e-9)
    assert np.all((cor.confidence >= 0) & (cor.confidence <= 1))


def test_mirrored_target_is_not_flipped(tpl):
    # the mirror image of the body: its anatomical right hand is where the template's left hand was
    V = tpl.vertices * [-1.0, 1.0, 1.0]
    sh = clean(as_shape(V, tpl.faces[:, ::-1]))
    cor = correspond(tpl, sh)
    truth = tpl.vertices[tpl.mirror[sh.index_map]]
    e = _err(cor, truth)
    e_flip = _err(cor, tpl.vertices[sh.index_map])
    assert e.mean() < 0.01
    assert np.mean(e_flip < e) < 0.05


def test_reposed_copy(tpl):
    """The automatic map of a re-posed, turned, moved copy (its shared triangulation ignored)."""
    rng = np.random.default_rng(1)
    poses = PoseSampler(tpl.skeleton).sample(rng, "raised")
    poses[0] = [0.0, 2.0, 0.0]  # any yaw
    P = tpl.pose(poses, [0.4, 0.1, -0.3]).astype(np.float64)
    sh = clean(as_shape(P, tpl.faces))
    cor = correspond(tpl, sh, shared_topology=False)
    e = _err(cor, tpl.vertices[sh.index_map])
    # measured: median 0.9 cm, mean 1.2 cm
    assert np.median(e) < 0.02 and e.mean() < 0.03, f"median {np.median(e) * 100:.1f} cm, mean {e.mean() * 100:.1f} cm"


def test_shared_triangulation_is_mapped_vertex_for_vertex(tpl):
    """A re-posed, re-shaped, turned and moved copy with the template's triangulation: the exact map, confidence
    1, and a registration (pose, scale, rest shape) that overlays it to a few millimetres."""
    c = Generator(0).case(3, kind="same", style="action")
    sh = clean(as_shape(c.points, c.faces))
    cor = correspond(tpl, sh)
    assert cor.info["shared_triangulation"].startswith("used")
    assert _err(cor, c.template_points[sh.index_map]).max() < 1e-12
    assert np.all(cor.confidence == 1.0) and cor.reliable and cor.doubtful_parts == []
    assert np.abs(cor.registered_vertices - sh.points).max() == 0.0
    # the body-adapted rest shape, posed on its own joints and scaled, lies on the target (measured: 2.1 mm rms;
    # the automatic map's registration: 6.1 mm)
    _, A = forward_kinematics(tpl.parents, joint_regressor(tpl) @ cor.adapted_vertices, cor.pose, cor.trans)
    posed = cor.scale * lbs(cor.adapted_vertices, tpl.weights, A)
    assert np.sqrt(np.mean(np.sum((posed - sh.points) ** 2, 1))) < 0.005
    assert np.linalg.norm(cor.registered_joints - c.joints, axis=1).mean() < 0.015
    # a Shape never cleaned (no normals) is cleaned first, not failed on
    assert correspond(tpl, as_shape(c.points, c.faces)).info["shared_triangulation"].startswith("used")


def test_shared_triangulation_not_taken_for_another_body(tpl, monkeypatch):
    """The template's triangles on vertices relabelled by its mirror map (the body's own surface, each vertex where
    its mirror twin was: taken vertex for vertex, left would be right) face inward: the automatic map is used, and
    it is not flipped. A copy that its own vertices cannot pose onto closely enough is not taken either."""
    import o3dskin.correspondence as corr_mod

    import dataclasses

    sh = clean(as_shape(tpl.vertices[tpl.mirror], tpl.faces))
    assert not np.array_equal(sh.faces, tpl.faces)  # cleaning turns the triangles outward: not shared any more
    sh = dataclasses.replace(sh, faces=tpl.faces)  # a cleaned Shape whose triangles were put back
    cor = correspond(tpl, sh)
    assert cor.info["shared_triangulation"].startswith("not used")
    e = _err(cor, tpl.vertices[tpl.mirror])
    assert np.median(e) < 0.01 and np.mean(_err(cor, tpl.vertices) < e) < 0.05
    monkeypatch.setattr(corr_mod, "_KNOWN_MAP_MAX_RESIDUAL", 0.0)
    cor = correspond(tpl, clean(as_shape(tpl.vertices, tpl.faces)))
    assert cor.info["shared_triangulation"].startswith("not used: posed onto its own vertices")
    assert "facing_test" in cor.info or "hypothesis_0_pairs" in cor.info  # the automatic map ran


def test_point_cloud_of_a_known_case(tpl):
    c = Generator(3).case(0, kind="cloud", style="raised", n_points=20000)
    sh = clean(as_shape(c.points, None))
    cor = correspond(tpl, sh)
    e = _err(cor, c.template_points[sh.index_map])
    assert e.mean() < 0.06, f"mean {e.mean() * 100:.1f} cm"


def test_large_target_compared_on_a_sample(tpl, monkeypatch):
    """Above _COMPARE_POINTS target points the candidates' confidences come from a random sample of them, above
    _PROBE_POINTS their looks' points too: the map (of every point) hardly moves, and every point is embedded."""
    import o3dskin.correspondence as corr_mod

    c = Generator(3).case(0, kind="cloud", style="raised", n_points=20000)
    sh = clean(as_shape(c.points, None))
    full = correspond(tpl, sh)
    monkeypatch.setattr(corr_mod, "_PROBE_POINTS", 8000)
    monkeypatch.setattr(corr_mod, "_COMPARE_POINTS", 5000)
    part = correspond(tpl, sh)
    gt = c.template_points[sh.index_map]
    assert part.confidence.shape == (sh.n_points,) and part.template_points.shape == (sh.n_points, 3)
    assert abs(part.mean_confidence - full.mean_confidence) < 0.02
    assert abs(_err(part, gt).mean() - _err(full, gt).mean()) < 0.003


def test_sheet_geodesics_cut_touching_sheets():
    # a palm 8 mm above a thigh: two sheets facing each other, closer than the sampling step
    g = np.stack(np.meshgrid(np.linspace(0, 0.3, 16), np.linspace(0, 0.3, 16)), -1).reshape(-1, 2)
    lower = np.c_[g, np.zeros(len(g))]
    upper = np.c_[g + 0.01, np.full(len(g), 0.008)]
    P = np.vstack([lower, upper])
    N = np.vstack([np.tile([0, 0, 1.0], (len(g), 1)), np.tile([0, 0, -1.0], (len(g), 1))])
    geo = SheetGeodesics(P, N)
    assert len(geo.keep) == len(g)  # one sheet kept, never both joined
    d = geo(0)
    eu = np.linalg.norm(P[geo.keep] - P[geo.keep][0], axis=1)
    far = eu > 0.1
    assert np.all(np.isfinite(d)) and np.all(d[far] / eu[far] < 1.1) and np.all(d >= eu - 1e-12)


def _grid_mesh(n: int, size: float):
    """An n x n vertex grid of side ``size`` in the z = 0 plane, two triangles per cell: (vertices, faces)."""
    g = np.stack(np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n), indexing="ij"), -1).reshape(-1, 2)
    q = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    F = np.concatenate([np.stack([q, q + n, q + 1], 1), np.stack([q + 1, q + n, q + n + 1], 1)])
    return np.c_[g, np.zeros(len(g))], F


def test_mesh_graph_geodesics_follow_the_mesh():
    """A large mesh's geodesics (MeshGraphGeodesics: a vertex sample's regions along the mesh, joined where the
    mesh joins them): on a plane within ~12% of the straight distance; on a sheet folded back onto itself 8 mm
    apart — a palm on a thigh, in one mesh —, points facing each other across the gap are as far apart as the way
    round the fold, not 8 mm."""
    from o3dskin.geometry import _voxel_representatives

    V, F = _grid_mesh(120, 1.0)
    sample = _voxel_representatives(V, 1500)
    geo = MeshGraphGeodesics(V, F, sample)
    assert geo.region.shape == (len(V),) and set(np.unique(geo.region)) == set(range(len(sample)))
    d = geo(0)
    eu = np.linalg.norm(V[sample] - V[sample[0]], axis=1)
    far = eu > 0.2
    assert np.all(np.isfinite(d)) and np.all(d >= eu - 1e-9) and np.all(d[far] < 1.12 * eu[far])
    # the fold: two 1 m x 0.3 m strips 8 mm apart, joined along their x = 1 edge by a strip of one cell
    V2, F2 = _grid_mesh(100, 1.0)
    V2 = V2[:, [0, 1, 2]] * np.array([1.0, 0.3, 1.0])
    n2 = len(V2)
    upper = V2 + np.array([0.0, 0.0, 0.008])
    Vf = np.vstack([V2, upper])
    edge_lo = np.flatnonzero(np.isclose(V2[:, 0], 1.0))
    edge_lo = edge_lo[np.argsort(V2[edge_lo, 1])]
    seam = np.concatenate([np.stack([edge_lo[:-1], edge_lo[1:], edge_lo[:-1] + n2], 1),
                           np.stack([edge_lo[1:], edge_lo[1:] + n2, edge_lo[:-1] + n2], 1)])
    Ff = np.concatenate([F2, F2[:, ::-1] + n2, seam])
    sample = np.arange(0, len(Vf), 7)  # (both sheets sampled: an even voxel sample would take one of the two)
    geo = MeshGraphGeodesics(Vf, Ff, sample)
    lower = sample < n2
    src = int(np.flatnonzero(lower)[np.argmin(np.linalg.norm(Vf[sample[lower]] - [0.0, 0.15, 0.0], axis=1))])
    dst = int(np.flatnonzero(~lower)[np.argmin(np.linalg.norm(Vf[sample[~lower]] - [0.0, 0.15, 0.008], axis=1))])
    assert np.linalg.norm(Vf[sample[src]] - Vf[sample[dst]]) < 0.03
    assert geo(src)[dst] > 1.9  # (round the fold: 2 m)


def test_large_mesh_mapped_through_its_graph_geodesics(tpl, monkeypatch):
    """A mesh above _GRAPH_GEODESICS_FROM vertices (a scan's) gets its geodesics on the sample graph built along
    it instead of a quadric decimation (seconds for 50k+ vertices): a remeshed body in a self-contact pose is mapped
    as well (here with the threshold lowered to take a 13k-vertex remesh that way)."""
    import o3dskin.correspondence as corr_mod

    c = Generator(0).case(4, kind="remeshed", style="contact")
    sh = clean(as_shape(c.points, c.faces))
    assert sh.n_points > 6000
    monkeypatch.setattr(corr_mod, "_GRAPH_GEODESICS_FROM", 6000)
    seen = []
    orig = corr_mod.MeshGraphGeodesics.__init__
    monkeypatch.setattr(corr_mod.MeshGraphGeodesics, "__init__", lambda self, *a: seen.append(1) or orig(self, *a))
    cor = correspond(tpl, sh, seed=4, shared_topology=False)
    assert seen
    e = _err(cor, c.template_points[sh.index_map])
    assert e.mean() < 0.02, f"mean {e.mean() * 100:.1f} cm"  # (through the decimation: 1.43 cm)


def test_self_contact_cloud(tpl):
    # hands resting on the thighs: the scan joins them; the hands are no extremities of its neighbourhoods
    c = Generator(0).case(4, kind="cloud", style="contact", n_points=20000)
    sh = clean(as_shape(c.points, None))
    cor = correspond(tpl, sh, seed=4)
    e = _err(cor, c.template_points[sh.index_map])
    gt = c.template_points[sh.index_map]
    flipped = np.mean(_err(cor, gt * [-1.0, 1.0, 1.0]) < e)
    # measured 1.2 cm (67 cm before: the labellings all took a bogus tip for the head)
    assert e.mean() < 0.05 and flipped < 0.2, f"mean {e.mean() * 100:.1f} cm, flipped {flipped:.2f}"


def test_orientation_score_tells_a_mirror_map(tpl):
    N = vertex_normals(tpl.vertices, tpl.faces)
    ident = np.arange(tpl.n_vertices)
    assert orientation_score(tpl.vertices, N, ident, tpl.vertices, N) > 0.8
    assert orientation_score(tpl.vertices, N, tpl.mirror, tpl.vertices, N) < -0.8


@pytest.mark.parametrize("points,match", [
    (np.zeros((0, 3)), "empty|no points"),
    (np.full((500, 3), np.nan), "NaN|non-finite|finite"),
    (np.random.default_rng(0).normal(size=(3, 3)), "too few|points"),
])
def test_bad_inputs(tpl, points, match):
    with pytest.raises(ValueError, match=match):
        correspond(tpl, points)


def test_two_far_apart_bodies_rejected(tpl):
    P = np.concatenate([tpl.vertices, tpl.vertices + [5.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="two separate bodies"):
        correspond(tpl, P)


def test_landmarks_are_validated(tpl):
    with pytest.raises(ValueError, match="landmarks"):
        correspond(tpl, tpl.vertices[::3], landmarks=[[0, 10**7]])


def test_scaled_turned_copy_finds_its_size(tpl):
    """A 1.25x larger copy, turned and moved: near-identity map, and the registration's scale is the size."""
    from o3dskin.skeleton import axis_angle_to_matrix

    R = axis_angle_to_matrix(np.array([0.0, 2.5, 0.0]))
    V = 1.25 * tpl.vertices @ R.T + [1.0, 0.2, -3.0]
    sh = clean(as_shape(V, tpl.faces))
    for shared in (False, True):
        cor = correspond(tpl, sh, shared_topology=shared)
        e = _err(cor, tpl.vertices[sh.index_map])
        assert e.mean() < 0.01, f"mean {e.mean() * 100:.1f} cm"
        assert abs(cor.scale - 1.25) < 0.03, (shared, cor.scale)


def test_geodesic_rings_are_averages(tpl):
    from o3dskin.correspondence import _template_data

    td = _template_data(tpl)
    R = td["rings"]
    assert R.shape[1] == tpl.n_vertices and R.shape[0] > 100
    np.testing.assert_allclose(np.asarray(R.sum(axis=1)).ravel(), 1.0, atol=1e-9)
    roles = {k[0] for k in td["ring_keys"]}
    assert roles == {0, 1, 2, 3, 4, 5}  # head, hands, feet, torso


def test_jointed_mannequin_parts(tpl):
    """A body whose fingers are separate small parts (as a jointed mannequin's) plus an 'eye' inside the head:
    cleaning keeps the fingers (outside the body) and drops the eye (inside), and the map still lands
    (geodesics run on a surface sample: the heat method on the mesh could not cross between its parts)."""
    import open3d as o3d

    from o3dskin.posing import bone_role

    W = tpl.weights.tocsr()
    dom = np.asarray(W.argmax(axis=1)).ravel()
    hand = np.array([bone_role(tpl.skeleton.names[q]) == "finger" for q in dom])
    F = tpl.faces
    keep = hand[F].all(1) | (~hand[F]).all(1)  # drop the ring of faces at the base of each finger
    head = tpl.joints[[q for q, n in enumerate(tpl.bone_names) if bone_role(n) == "head"][0]]
    eye = o3d.geometry.TriangleMesh.create_sphere(radius=0.01, resolution=6)
    EV = np.asarray(eye.vertices) + head + [0.0, 0.08, 0.0]
    EF = np.asarray(eye.triangles) + tpl.n_vertices
    sh = clean(as_shape(np.vstack([tpl.vertices, EV]), np.vstack([F[keep], EF])))
    # the fingers of each hand come apart as a thumb and a group of four: four small parts outside the body
    assert sh.report.get("small_outer_parts_kept", 0) >= 4, sh.report
    assert sh.report.get("small_parts_dropped", 0) >= 1, sh.report     # the eye
    kept = sh.index_map[sh.index_map < tpl.n_vertices]
    assert hand[kept].sum() > 0.9 * hand.sum()
    inside = sh.index_map < tpl.n_vertices
    # (max_basis_points above the mesh size: the several-part mesh itself would otherwise carry the geodesics)
    for mbp in (6000, 20000):
        cor = correspond(tpl, sh, max_basis_points=mbp)
        e = _err(cor, tpl.vertices[np.minimum(sh.index_map, tpl.n_vertices - 1)])[inside]
        assert e.mean() < 0.02, f"max_basis_points {mbp}: mean {e.mean() * 100:.1f} cm"


def test_a_jointed_mannequin_walking_maps_its_legs(tpl):
    """A walk frame of a body cut into a jointed mannequin's 14 parts: its geodesics run on a surface sample whose
    neighbourhood graph is cut between sheets (the point-cloud heat method's neighbourhoods joined the legs: the
    map was 35.9 cm off)."""
    c = Generator(0).case(11, kind="jointed", style="walk")
    sh = clean(as_shape(c.points, c.faces))
    cor = correspond(tpl, sh, seed=11, shared_topology=False)
    e = np.linalg.norm(cor.template_points - c.template_points[sh.index_map], axis=1).mean()
    assert e < 0.01, f"{e * 100:.1f} cm"  # measured 0.30 cm


def test_a_coarse_mesh_is_mapped_through_its_subdivision(tpl):
    """A 600-vertex remesh: mapped through its midpoint subdivision (its own vertices first), the answer given
    for its own vertices; a finer mesh is mapped as it is."""
    c = Generator(0).case(2, kind="remeshed", style="raised", n_vertices=600)
    sh = clean(as_shape(c.points, c.faces))
    assert sh.n_points < 1000
    cor = correspond(tpl, sh, seed=2, shared_topology=False)
    assert cor.info["densified"] >= 3000
    assert len(cor.p2p) == len(cor.confidence) == len(cor.template_points) == sh.n_points
    assert cor.template_bary.shape == (sh.n_points, 3) and max(cor.info["tips_target"]) < sh.n_points
    e = np.linalg.norm(cor.template_points - c.template_points[sh.index_map], axis=1).mean()
    assert e < 0.015, f"{e * 100:.1f} cm"
    assert cor.basis_target.evecs.shape[0] == sh.n_points and cor.C.shape[0] == cor.C.shape[1]  # (its own points)
    fine = Generator(0).case(2, kind="remeshed", style="raised", n_vertices=5000)
    assert "densified" not in correspond(tpl, clean(as_shape(fine.points, fine.faces)), seed=2,
                                         shared_topology=False).info


def test_relatives_of_a_labelling():
    """The facing test's relatives: mirror (hands and feet swapped), feet swapped, hands swapped; a dropped hand
    (-1) matches any, the head must agree."""
    from o3dskin.correspondence import _relatives

    def cand(perm, screen, dropped=()):
        perm = np.array(perm)
        roles = np.array([q for q in range(5) if TIP[q] not in dropped])
        return dict(perm=perm, roles=roles, screen=screen, h=len(perm))

    TIP = ("head", "hand_l", "hand_r", "foot_l", "foot_r")
    c = cand([0, 1, 2, 3, 4], 0.01)
    mirror = cand([0, 2, 1, 4, 3], 0.02)
    mirror_dropped = cand([0, 2, 5, 4, 3], 0.015, dropped=("hand_r",))  # its hand_r unused: still the mirror
    feet = cand([0, 1, 2, 4, 3], 0.03)
    hands = cand([0, 2, 1, 3, 4], 0.04)
    other_head = cand([5, 2, 1, 4, 3], 0.001)
    cands = [c, mirror, mirror_dropped, feet, hands, other_head]
    rel = _relatives(c, cands, ("mirror", "feet", "hands"))
    assert rel[0] is mirror_dropped and rel[1] is feet and rel[2] is hands
    assert _relatives(c, [c, other_head], ("mirror",)) == []
    # one foot dropped (cut off by a hole): its relative has that tip on the other foot
    one = cand([0, 1, 2, 9, 4], 0.01, dropped=("foot_l",))
    other_side = cand([0, 1, 2, 4, 9], 0.02, dropped=("foot_r",))
    assert _relatives(one, [one, other_side], ("feet",)) == [other_side]


def test_facing_test_without_a_shape_model(tpl):
    """A template of the user's own (no body-shape model) still gets the facing test, with pose and scale only:
    on this remeshed action pose the feet-swapped labelling fits the surface better and wins without it
    (measured 17.0 cm with the test off, 4.0 cm with it)."""
    from o3dskin.template import Template

    plain = Template(tpl.vertices, tpl.faces, tpl.skeleton, tpl.weights, name="plain", mirror=tpl.mirror)
    c = Generator(0).case(9, kind="remeshed", style="action")
    sh = clean(as_shape(c.points, c.faces))
    cor = correspond(plain, sh, seed=9)
    assert "facing_test" in cor.info
    e = _err(cor, c.template_points[sh.index_map])
    assert e.mean() < 0.06, f"mean {e.mean() * 100:.1f} cm"


def test_reliability_flag_and_rig_warning(tpl, monkeypatch):
    """A good map is reliable; one whose registered template explains the target poorly is flagged, and rig()
    warns of it (returning the rig all the same)."""
    import dataclasses

    import o3dskin.correspondence as corr_mod
    from o3dskin.rig import UnreliableCorrespondenceWarning, rig

    sh = clean(as_shape(tpl.vertices, tpl.faces))
    cor = correspond(tpl, sh)
    assert cor.reliable and cor.mean_confidence > 0.9
    assert cor.info["mean_confidence"] == pytest.approx(cor.mean_confidence)
    bad = dataclasses.replace(cor, confidence=cor.confidence * 0.3)
    assert not bad.reliable
    real = corr_mod.correspond

    def poor(*a, **k):
        c = real(*a, **k)
        return dataclasses.replace(c, confidence=c.confidence * 0.3)

    monkeypatch.setattr(corr_mod, "correspond", poor)
    with pytest.warns(UnreliableCorrespondenceWarning, match="unreliable"):
        r = rig(sh, tpl)
    assert r.n_points == sh.n_points


def test_doubtful_limb_named(tpl, monkeypatch):
    """A reliable map with one arm wrong: its part confidence names it, and rig() warns of that arm; a good map names
    nothing. The wrong arm: a sparse scan (3000 points) of a raised-arms pose, whose second look at the arms is
    switched off."""
    import warnings

    import o3dskin.correspondence as corr_mod
    from o3dskin.rig import UnreliableCorrespondenceWarning, rig

    good = correspond(tpl, clean(as_shape(tpl.vertices, tpl.faces)), shared_topology=False)
    assert good.doubtful_parts == [] and good.describe_doubts() == ""
    assert min(good.part_confidence[p] for p in ("head", "arm_l", "arm_r", "leg_l", "leg_r")) > 0.8
    monkeypatch.setattr(corr_mod, "_HAND_LOOKS", 0)
    c = Generator(0).case(2, kind="cloud", style="raised", n_points=3000)
    sh = clean(as_shape(c.points))
    cor = correspond(tpl, sh, seed=2)
    assert cor.reliable and cor.doubtful_parts == ["arm_r"]
    assert _region_err(tpl, cor, c.template_points[sh.index_map], ["upperarm_r", "lowerarm_r"]) > 0.05
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rig(as_shape(c.points), tpl, seed=2, hand_search=False)
    msgs = [str(w.message) for w in caught if issubclass(w.category, UnreliableCorrespondenceWarning)]
    assert len(msgs) == 1 and "the right arm (0." in msgs[0], msgs


def test_second_look_at_each_dropped_hand(tpl):
    """A sparse scan (3000 points) of a crouched action pose, a hand dropped from the labelling: the second look
    with the right hand kept finds the raised arm (its arm 13 cm off and 4.5 cm mean without the looks)."""
    c = Generator(0).case(9, kind="cloud", style="action", n_points=3000)
    sh = clean(as_shape(c.points))
    cor = correspond(tpl, sh, seed=9)
    assert cor.info.get("hand_kept") == "hand_r"
    gt = c.template_points[sh.index_map]
    assert _region_err(tpl, cor, gt, ["upperarm_r", "lowerarm_r"]) < 0.03
    assert _err(cor, gt).mean() < 0.025
    assert cor.doubtful_parts == []


def test_second_opinion_keeps_the_best_explained(tpl, monkeypatch):
    """Below the second-opinion level other labellings are registered in full and the best explained target wins:
    forced on a posed template copy, the right labelling must survive the comparison."""
    import o3dskin.correspondence as corr_mod

    rng = np.random.default_rng(4)
    poses = PoseSampler(tpl.skeleton).sample(rng, "relaxed")
    P = tpl.pose(poses, [0.1, 0.0, 0.2]).astype(np.float64)
    sh = clean(as_shape(P, tpl.faces))
    base = correspond(tpl, sh, shared_topology=False)
    assert "second_opinion" not in base.info
    monkeypatch.setattr(corr_mod, "_SECOND_OPINION_BELOW", 1.01)
    monkeypatch.setattr(corr_mod, "_FULL_OPINION_BELOW", 1.01)
    monkeypatch.setattr(corr_mod, "_OPINION_ROUNDS", 1)  # (forced doubtful, a second round would always follow)
    cor = correspond(tpl, sh, shared_topology=False)  # every alternative refined in full
    so = cor.info["second_opinion"]
    n_alt = (len(so) - 1) // 2
    best = max(so[: n_alt + 1])  # (an alternative replaces the choice only if better by the margin)
    kept = best if best > so[0] + corr_mod._OPINION_MARGIN else so[0]
    assert n_alt >= 1 and cor.info["judged_confidence"] == pytest.approx(kept, abs=1e-4)
    e = _err(cor, tpl.vertices[sh.index_map])
    assert e.mean() < 0.02, f"mean {e.mean() * 100:.1f} cm"
    monkeypatch.setattr(corr_mod, "_FULL_OPINION_BELOW", 0.0)
    quick = correspond(tpl, sh, shared_topology=False)  # a doubtful map: the alternatives registered, one refined only if it explains more
    assert "second_opinion" in quick.info
    assert quick.mean_confidence >= base.mean_confidence - 1e-9
    assert _err(quick, tpl.vertices[sh.index_map]).mean() < 0.02


def test_second_opinions_continue_the_registrations_made_already(tpl, monkeypatch):
    """A second opinion's registration is not started over: a labelling registered in full already (the
    runner-up) is taken as it is, any other continues its screening fit, whose steps are the full schedule's
    first ones — so no labelling is registered twice, and each second opinion gets only the schedule's last
    steps on the registration sample."""
    import o3dskin.correspondence as corr_mod
    from o3dskin.fitting import LBSRegistration

    rng = np.random.default_rng(4)
    poses = PoseSampler(tpl.skeleton).sample(rng, "relaxed")
    P = tpl.pose(poses, [0.1, 0.0, 0.2]).astype(np.float64)
    sh = clean(as_shape(P, tpl.faces))
    monkeypatch.setenv("O3DSKIN_FORK", "0")  # (every step in this process, where it is counted)
    monkeypatch.setattr(corr_mod, "_SECOND_OPINION_BELOW", 1.01)  # (forced doubtful)
    monkeypatch.setattr(corr_mod, "_OPINION_ROUNDS", 1)
    monkeypatch.setattr(corr_mod, "_CLEAR_WIN", 0.0)  # (the runner-up registered in full too)
    steps: dict = {}
    step = LBSRegistration.step

    def counted(self, Rw, trans, *args, anchors=None, **kw):
        if anchors is not None and len(self.T) == corr_mod._REG_POINTS:  # (the registration sample's)
            steps[id(anchors[0])] = steps.get(id(anchors[0]), 0) + 1
        return step(self, Rw, trans, *args, anchors=anchors, **kw)

    monkeypatch.setattr(LBSRegistration, "step", counted)
    cor = correspond(tpl, sh, shared_topology=False)
    n_full = cor.info["full_registrations"]
    so = cor.info["second_opinion"]
    n_alt = (len(so) - 1) // 2
    full, rest = len(corr_mod._SCREEN_STEPS) + 4, 4  # (the schedule: the screening's steps, then four)
    assert n_full == 2 and n_alt == 3
    counts = sorted(steps.values())
    assert set(counts) <= {rest, full}, counts  # (none registered twice)
    # the labellings registered in full (the best screened two; the hand looks'; a facing relative's) and the
    # second opinions not among them
    assert counts.count(rest) >= n_alt - (n_full - 1) and counts.count(full) >= n_full, counts
    assert _err(cor, tpl.vertices[sh.index_map]).mean() < 0.02


def test_the_facing_test_beside_two_full_registrations_is_the_one_after_them(tpl, monkeypatch):
    """With two labellings registered in full, the facing test (the winner and its relatives, each fitted with a
    plausible body shape) runs beside those registrations when it is the same few fits whichever wins: the same
    fits, the same choice and map as when it follows them."""
    import o3dskin.correspondence as corr_mod

    c = Generator(0).case(11, kind="remeshed", style="walk")
    sh = clean(as_shape(c.points, c.faces))
    beside = correspond(tpl, sh, seed=11)
    assert beside.info["full_registrations"] == 2 and beside.info["facing_ahead"] == 4
    monkeypatch.setattr(corr_mod, "_FACING_BESIDE", False)
    after = correspond(tpl, sh, seed=11)
    assert after.info["facing_ahead"] == 0
    assert beside.info["facing_test"] == after.info["facing_test"]
    np.testing.assert_array_equal(beside.template_points, after.template_points)


def test_second_opinions_looked_at_ahead_or_after_are_the_same(tpl, monkeypatch):
    """The first second opinions are registered beside the choice's refinement only where the map may turn out
    doubtful (the choice explains the look sample less than ``_AHEAD_BELOW`` before its refinement); started
    ahead or after the refinement, they are the same looks, the same choice and map."""
    import o3dskin.correspondence as corr_mod

    c = Generator(0).case(0, kind="same", style="apose")
    sh = clean(as_shape(c.points, c.faces))
    monkeypatch.setattr(corr_mod, "_SECOND_OPINION_BELOW", 1.01)  # (forced doubtful)
    monkeypatch.setattr(corr_mod, "_OPINION_ROUNDS", 1)
    runs = []
    for below in (2.0, 0.0):  # ahead always, never
        monkeypatch.setattr(corr_mod, "_AHEAD_BELOW", below)
        runs.append(correspond(tpl, sh, shared_topology=False))
    assert "hand_looks" not in runs[0].info and 0.5 < runs[0].info["choice_look"] <= 1.0
    assert runs[0].info["second_opinion"] == runs[1].info["second_opinion"]
    np.testing.assert_array_equal(runs[0].template_points, runs[1].template_points)


def test_feet_together_mapped_from_head_and_hands(tpl):
    """A remeshed walk frame with the feet together: one extremity for both feet, so every labelling of five tips
    takes some other point for a foot (it came out facing backwards, 36 cm off, before the second opinion turned
    it round). The labelling of head and hands alone, legs started straight, maps it."""
    c = Generator(7).case(5, kind="remeshed", style="walk")
    sh = clean(as_shape(c.points, c.faces))
    cor = correspond(tpl, sh, seed=5)
    e = _err(cor, c.template_points[sh.index_map])
    assert cor.info[f"hypothesis_{cor.info['hypothesis']}_dropped"] == "foot_l,foot_r"
    assert e.mean() < 0.015, f"mean {e.mean() * 100:.1f} cm"


def test_doubtful_map_gets_second_opinions(tpl):
    """A cloud walk frame with the feet together whose best two registered labellings each took a wrong point for
    a foot (8.9 cm off, mean confidence 0.73): the doubtful map's third second opinion, head and hands alone,
    explains the target best."""
    c = Generator(7).case(11, kind="cloud", style="walk")
    sh = clean(as_shape(c.points))
    cor = correspond(tpl, sh, seed=11)
    e = _err(cor, c.template_points[sh.index_map])
    flipped = np.mean(np.linalg.norm(cor.template_points - c.template_points[sh.index_map]
                                     * np.array([-1.0, 1.0, 1.0]), axis=1) < e)
    assert len(cor.info["second_opinion"]) >= 2 * 3 + 1  # scores of the choice and 3 alternatives, their ids
    assert flipped < 0.05 and e.mean() < 0.015, f"mean {e.mean() * 100:.1f} cm, {flipped:.0%} flipped"


def test_a_second_opinion_must_explain_the_target_better_by_a_margin(tpl, monkeypatch):
    """An alternative within ``_OPINION_MARGIN`` of the choice's mean confidence does not replace it (a jointed
    mannequin's fighting stance took a crossed-legs labelling on 0.4997 against 0.4964): with the margin raised
    beyond any gain, the walk frame above keeps its first, wrong map."""
    import o3dskin.correspondence as corr_mod

    monkeypatch.setattr(corr_mod, "_OPINION_MARGIN", 1.0)
    c = Generator(7).case(11, kind="cloud", style="walk")
    sh = clean(as_shape(c.points), orientation="tree")  # (the normals of the tree alone: its first map is wrong)
    cor = correspond(tpl, sh, seed=11)
    # (the looks' record: the choice's and the alternatives' scores on the look sample, their labellings, then the
    # choice's and the best alternative's mean confidence once refined: the choice's is the one judged)
    so2 = cor.info["second_opinion_2"]
    assert len(so2) == 1 + 3 + 3 + 2
    assert so2[-1] > so2[-2] + 0.1  # (a far better explained alternative, refused)
    assert cor.info["judged_confidence"] == pytest.approx(so2[-2], abs=1e-4)
    assert _err(cor, c.template_points[sh.index_map]).mean() > 0.05  # (8.9 cm)


def test_a_second_opinion_is_refined_only_if_it_looks_better_than_the_choice_registered_and_refined(tpl):
    """The looks compare registrations alike: an alternative is refined only where it explains the look sample
    better than the choice did both before and after the choice's refinement. A 51k action cloud's refinement
    left its choice's look lower (0.77 -> 0.70); its runner-up at 0.705 was refined for nothing (0.64 against
    0.72 once refined) — now it is not, and the map is the same."""
    c = Generator(0).case(3, kind="cloud", style="action")
    sh = clean(as_shape(c.points))
    cor = correspond(tpl, sh, seed=3, shared_topology=False)
    so = cor.info["second_opinion"]  # (the refined choice's look, the alternatives', their labellings[, refined])
    looks = so[1:4]
    assert so[0] < max(looks) < cor.info["choice_look"]  # (better than the refined choice only)
    assert len(so) == 1 + 3 + 3  # (none refined)
    assert cor.info["judged_confidence"] == pytest.approx(0.7167, abs=2e-3)  # (the choice kept)
    assert _err(cor, c.template_points[sh.index_map]).mean() < 0.015


def test_second_opinions_refined_at_once_or_after_all_looks_are_the_same(tpl, monkeypatch):
    """A second opinion whose look beats the choice is refined at once, beside the other looks (in the forked
    process, if that one looked at it): the same records, choice and map as when it is refined after all
    looks. The seed-7 walk cloud's second round replaces its choice this way (0.74 -> 0.90)."""
    import o3dskin.correspondence as corr_mod

    c = Generator(7).case(11, kind="cloud", style="walk")
    sh = clean(as_shape(c.points))
    runs = []
    for at_once in (True, False):
        monkeypatch.setattr(corr_mod, "_REFINE_AT_ONCE", at_once)
        runs.append(correspond(tpl, sh, seed=11))
    so2 = runs[0].info["second_opinion_2"]
    assert len(so2) == 1 + 3 + 3 + 2 and so2[-1] > so2[-2] + 0.1  # (an alternative refined, and kept)
    for key in ("second_opinion", "second_opinion_2", "judged_confidence", "hypothesis"):
        assert runs[0].info[key] == runs[1].info[key], key
    np.testing.assert_array_equal(runs[0].template_points, runs[1].template_points)


def test_dropped_hand_looked_at_again(tpl):
    """A hand that fits its rings badly: the labelling drops that hand and starts the arm hanging down; looked at
    again with the hand kept, the better explained map wins (a sparse scan of a relaxed pose: 12.8 cm without the
    second look)."""
    c = Generator(0).case(7, kind="cloud", style="relaxed", n_points=3000)
    sh = clean(as_shape(c.points))
    cor = correspond(tpl, sh, seed=7)
    looks = cor.info["hand_looks"]
    assert cor.info.get("hand_kept", "").startswith("hand")
    assert cor.info["judged_confidence"] == pytest.approx(max(looks[-2:]), abs=1e-4)
    e = _err(cor, c.template_points[sh.index_map])
    assert e.mean() < 0.015, f"mean {e.mean() * 100:.1f} cm"


def test_misplaced_head_tip_dropped(tpl):
    """Raised hands touching the head, fused with it by the remesh: the head is no extremity and the tip taken
    for it lies on the chest; its rings fit 10x worse than the limbs', so the head is dropped like a hand and the
    surface fit places it (19 cm off on the head without that, 3.8 cm overall)."""
    c = Generator(0).case(2, kind="remeshed", style="raised")
    sh = clean(as_shape(c.points, c.faces))
    cor = correspond(tpl, sh, seed=2)
    assert any("head" in str(v) for k, v in cor.info.items() if k.endswith("_dropped"))
    gt = c.template_points[sh.index_map]
    assert _region_err(tpl, cor, gt, ["head"]) < 0.02
    assert _err(cor, gt).mean() < 0.02


def test_chosen_map_polished_from_the_target_side(tpl):
    """A cloud walk frame (two holes) whose right foot gives no tip, so its leg has no ring pairs: pulled toward
    the target where that has no data for it, the template slid and its whole map sat 4 cm too high (4.6 cm mean
    error). The chosen registration's last steps, converged with little damping and at the end pairing target
    points with the template only, bring it to 1.0 cm (1.1 cm with two-way pairs throughout; the one-way steps'
    own effect is tested in test_fitting)."""
    e = _case_err(tpl, 0, 5, "cloud", "walk")
    assert e < 0.035, f"mean {e * 100:.1f} cm"


def test_chosen_map_converged_with_little_damping(tpl):
    """A cloud in an action pose: the refinement stops well short of its optimum (4.2 cm mean error with only the
    last one-way steps); converged with the bone rotations damped far less once the labelling is chosen, 1.7 cm."""
    e = _case_err(tpl, 0, 3, "cloud", "action")
    assert e < 0.025, f"mean {e * 100:.1f} cm"


def _region_err(tpl, cor, gt, bones):
    """Mean error of the target points whose true template point is skinned mostly to one of ``bones``."""
    bone = np.asarray(tpl.weights.argmax(1)).ravel()[cKDTree(tpl.vertices).query(gt)[1]]
    m = np.isin(bone, [tpl.skeleton.names.index(b) for b in bones])
    assert m.sum() > 100
    return float(_err(cor, gt)[m].mean())


def test_leg_without_pairs_starts_below_the_spine(tpl):
    """A walk frame with the feet together: the right foot is no extremity and its leg has no pairs; the left
    leg and the spine place the pelvis, tilted, and the right leg followed it far out sideways (thigh 17.5 cm
    off, 7.2 cm overall) until started straight below the spine."""
    c = Generator(7).case(11, kind="remeshed", style="walk")
    sh = clean(as_shape(c.points, c.faces))
    cor = correspond(tpl, sh, seed=11)
    assert cor.info[f"hypothesis_{cor.info['hypothesis']}_dropped"] == "foot_r"
    gt = c.template_points[sh.index_map]
    assert _region_err(tpl, cor, gt, ["thigh_r"]) < 0.05
    assert _err(cor, gt).mean() < 0.06


def test_limbs_without_pairs_follow_the_frame_that_is_placed(tpl):
    """Dropped hands hang from the chest, from the pelvis when both are dropped and the chest is turned from
    the pelvis further than a spine turns; a leg whose foot was dropped alone points along its rest direction
    in the lowest spine bone's frame, and both legs keep their pose when both feet are dropped."""
    from o3dskin.correspondence import _limbs_down
    from o3dskin.fitting import world_from_relative
    from o3dskin.skeleton import axis_angle_to_matrix

    sk = tpl.skeleton
    q = {nm: sk.names.index(nm) for nm in ("pelvis", "spine_01", "spine_02", "spine_03", "upperarm_l", "thigh_r",
                                           "thigh_l")}

    def world(twist=0.0):
        poses = np.zeros((sk.n_bones, 3))
        poses[q["pelvis"]] = [0.0, 0.0, 0.5]  # the pelvis tilted 29 degrees, the spine tilted back upright
        poses[q["spine_01"]] = [0.0, 0.0, -0.5]
        poses[q["spine_02"]] = [0.0, twist, 0.0]
        poses[q["thigh_l"]] = [0.3, 0.0, 0.0]
        return world_from_relative(sk.parents, axis_angle_to_matrix(poses))

    def direction(R, b):
        d = R[b] @ (sk.tails[b] - sk.heads[b])
        return d / np.linalg.norm(d)

    def down(R, b, side):
        d = R[b] @ np.array([0.0, -1.0, 0.0]) + 0.15 * (R[b] @ np.array([side, 0.0, 0.0]))
        return d / np.linalg.norm(d)

    arm, chest, pelvis = q["upperarm_l"], q["spine_03"], q["pelvis"]
    Rw, Rt = world(), world(twist=1.0)
    assert down(Rw, chest, 1.0) @ down(Rw, pelvis, 1.0) < 0.95  # the two frames disagree
    assert direction(_limbs_down(sk, Rw, ["hand_l"]), arm) @ down(Rw, chest, 1.0) > 0.999
    assert direction(_limbs_down(sk, Rw, ["hand_l", "hand_r"]), arm) @ down(Rw, chest, 1.0) > 0.999
    assert direction(_limbs_down(sk, Rt, ["hand_l"]), arm) @ down(Rt, chest, 1.0) > 0.999
    assert direction(_limbs_down(sk, Rt, ["hand_l", "hand_r"]), arm) @ down(Rt, pelvis, 1.0) > 0.999
    rest = sk.tails[q["thigh_r"]] - sk.heads[q["thigh_r"]]
    want = Rw[q["spine_01"]] @ rest / np.linalg.norm(rest)
    R1 = _limbs_down(sk, Rw, ["foot_r"])
    assert direction(R1, q["thigh_r"]) @ want > 0.999
    assert direction(Rw, q["thigh_r"]) @ want < 0.95  # it did not point that way before
    np.testing.assert_allclose(R1[q["thigh_l"]], Rw[q["thigh_l"]])
    np.testing.assert_allclose(_limbs_down(sk, Rw, ["foot_l", "foot_r"]), Rw)


def test_mislabelled_tips_relabelled_from_the_axes(tpl, monkeypatch):
    """A sparse (3k points) walk scan whose every labelling explains it poorly (mean confidence 0.28): registered
    from the principal axes alone, the template's tips label the target's afresh — the better explained map, and
    less than half the error of the labellings' best."""
    import o3dskin.correspondence as corr_mod

    c = Generator(7).case(5, kind="cloud", style="walk", n_points=3000)
    sh = clean(as_shape(c.points))
    cor = correspond(tpl, sh, seed=5)
    assert cor.info["relabelled"][0] < 0.35 and cor.info["judged_confidence"] == pytest.approx(max(cor.info["relabelled"]), abs=1e-4)
    assert cor.reliable
    gt = c.template_points[sh.index_map]
    below = corr_mod._RELABEL_BELOW
    monkeypatch.setattr(corr_mod, "_RELABEL_BELOW", 0.0)
    without = correspond(tpl, sh, seed=5)
    assert "relabelled" not in without.info and not without.reliable
    assert _err(cor, gt).mean() < 0.5 * _err(without, gt).mean()
    # a relabelled map must explain the target better by _RELABEL_MARGIN (here it gains > 0.25): beyond any gain,
    # the first map stays
    monkeypatch.setattr(corr_mod, "_RELABEL_BELOW", below)
    monkeypatch.setattr(corr_mod, "_RELABEL_MARGIN", 1.0)
    kept = correspond(tpl, sh, seed=5)
    assert kept.info["judged_confidence"] == pytest.approx(kept.info["relabelled"][0], abs=1e-4)
    assert np.array_equal(kept.template_points, without.template_points)


def test_hand_proposals_find_a_turned_hand(tpl):
    """A hand turned 40 degrees about an oblique axis at the wrist (scanned: 2 mm noise, its forearm beside it)
    is found among the rigid turns proposed for refitting; a hand left as it is gets no turn near the identity."""
    import scipy.sparse as sp

    from o3dskin.correspondence import _HAND_PROPOSAL_APART, _hand_grid, _hand_proposals
    from o3dskin.posing import bone_parts
    from o3dskin.skeleton import axis_angle_to_matrix

    grid = _hand_grid()
    assert len(grid) == 257 and np.allclose(grid[0], np.eye(3))
    skel, V = tpl.skeleton, tpl.vertices
    parts = bone_parts(skel)
    chain = np.flatnonzero(parts == "hand_l")
    hb = int(chain[~np.isin(skel.parents[chain], chain)][0])
    W = sp.csr_matrix(tpl.weights)
    hand = V[np.asarray(W[:, chain].sum(1)).ravel() > 0.5] - tpl.joints[hb]
    arm = V[np.asarray(W[:, parts == "arm_l"].sum(1)).ravel() > 0.5] - tpl.joints[hb]
    arm = arm[np.linalg.norm(arm, axis=1) < np.linalg.norm(hand, axis=1).max()]
    rng = np.random.default_rng(0)

    def angle(A, B):
        return np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1)))

    Q = axis_angle_to_matrix(np.array([0.5, -0.3, 0.4]))  # 40.5 degrees
    scan = np.vstack([hand @ Q.T, arm]) + rng.normal(0, 0.002, (len(hand) + len(arm), 3))
    props = _hand_proposals(hand, scan, scan, 0.03, np.random.default_rng(1))
    assert 1 <= len(props) and min(angle(P, Q) for P in props) < 15.0
    still = np.vstack([hand, arm]) + rng.normal(0, 0.002, (len(hand) + len(arm), 3))
    props = _hand_proposals(hand, still, still, 0.03, np.random.default_rng(1))
    assert all(angle(P, np.eye(3)) >= np.degrees(_HAND_PROPOSAL_APART) - 1e-6 for P in props)


def test_a_hand_turn_is_kept_on_a_clear_gain_only():
    """A turned hand is kept where it explains the points near it better by the margin and beyond the noise of
    that gain: the same mean gain over few, noisy points is not enough, nor a gain below the margin."""
    from o3dskin.correspondence import _HAND_MARGIN, _clear_gain

    rng = np.random.default_rng(0)

    def gains(n, mean, spread):
        d = rng.normal(0.0, spread, n)
        return d - d.mean() + mean

    assert _clear_gain(gains(2000, 2 * _HAND_MARGIN, 0.2))  # a dense hand: standard error 0.0045
    assert not _clear_gain(gains(60, 2 * _HAND_MARGIN, 0.2))  # a sparse one: 0.026
    assert not _clear_gain(gains(2000, 0.5 * _HAND_MARGIN, 0.01))  # below the margin
    assert not _clear_gain(np.zeros(0))


@pytest.mark.slow
def test_hand_search_turns_a_misplaced_hand_back(tpl, monkeypatch):
    """Free, fully sampled hands registered 35-40 degrees off (fingers 6-12 cm from the truth) are turned back by
    ``hand_search``: the hands' joints get closer to the truth, the rest of the map stays; the search shared with
    a forked process gives the map it gives in this process alone."""
    from o3dskin.posing import bone_parts
    from o3dskin.rig import skeleton_joints

    c = Generator(0).case(4, kind="cloud", style="contact")
    sh = clean(as_shape(c.points, None), orientation="tree")  # (with these normals its hands register turned)
    gt = c.template_points[sh.index_map]
    hands = np.flatnonzero(np.char.startswith(bone_parts(tpl.skeleton).astype(str), "hand"))
    out = {}
    for hs in (False, True):
        cor = correspond(tpl, sh, seed=4, hand_search=hs)
        J = skeleton_joints(tpl, sh, cor, "auto")
        out[hs] = (np.linalg.norm(J - c.joints, axis=1)[hands].mean(), _err(cor, gt).mean(), cor.info)
    assert any(k.endswith("_search") for k in out[True][2]) and not any(k.endswith("_search") for k in out[False][2])
    # measured: hand joints 69 -> 26 mm, map 1.10 -> 0.59 cm
    assert out[True][0] < 0.5 * out[False][0], f"hand joints {out[False][0] * 1000:.0f} -> {out[True][0] * 1000:.0f} mm"
    assert out[True][1] < out[False][1] + 0.002
    monkeypatch.setenv("O3DSKIN_FORK", "0")
    here = correspond(tpl, sh, seed=4, hand_search=True)
    assert here.info["hand_l_search"] == out[True][2]["hand_l_search"]
    assert np.array_equal(here.template_points, cor.template_points)


@pytest.mark.slow
def test_a_doubtful_map_gets_the_same_second_opinions_forked_or_not(tpl, monkeypatch):
    """The first second opinions are registered in a forked process while the choice is refined (and stopped when
    the map is not doubtful); the map, the opinions compared and the choice are those of the same work done in
    this process alone."""
    c = Generator(7).case(11, kind="cloud", style="walk")
    sh = clean(as_shape(c.points, None))
    forked = correspond(tpl, sh, seed=11)
    assert "second_opinion" in forked.info  # a doubtful first map
    monkeypatch.setenv("O3DSKIN_FORK", "0")
    here = correspond(tpl, sh, seed=11)
    assert forked.info["second_opinion"] == here.info["second_opinion"]
    assert np.array_equal(forked.template_points, here.template_points)
    assert np.mean(np.linalg.norm(forked.template_points - c.template_points[sh.index_map], axis=1)) < 0.01


@pytest.mark.slow
def test_a_map_still_doubtful_after_three_opinions_gets_three_more(tpl, monkeypatch):
    """A walk cloud with exact normals (as a scanner may give them): the first map and its three second opinions
    all explain the target poorly (mean confidence < 0.75, the map 8.7 cm off); the next three labellings hold
    the right one. Their looks, registered in a forked process during the first round, are those of the same
    work done in this process alone."""
    from dataclasses import replace

    from o3dskin.synth import closest_on_mesh

    c = Generator(7).case(11, kind="cloud", style="walk")
    sh = clean(as_shape(c.points, None))
    body = Generator(7).case(11, kind="same", style="walk")  # the same body and pose, as a mesh
    V, F = body.points, body.faces
    tri = closest_on_mesh(V, F, sh.points)[1]
    fn = np.cross(V[F[tri, 1]] - V[F[tri, 0]], V[F[tri, 2]] - V[F[tri, 0]])
    sign = np.where(np.einsum("ij,ij->i", sh.normals, fn) < 0, -1.0, 1.0)
    exact = replace(sh, normals=sh.normals * sign[:, None])
    cor = correspond(tpl, exact, seed=11)
    assert "second_opinion_2" in cor.info
    err = np.linalg.norm(cor.template_points - c.template_points[sh.index_map], axis=1).mean()
    assert err < 0.01, err  # measured 0.40 cm (8.65 cm after one round)
    monkeypatch.setenv("O3DSKIN_FORK", "0")
    here = correspond(tpl, exact, seed=11)
    assert [here.info[k] for k in ("second_opinion", "second_opinion_2")] == \
        [cor.info[k] for k in ("second_opinion", "second_opinion_2")]
    assert np.array_equal(here.template_points, cor.template_points)


def test_arm_search_geometry_helpers():
    """The arm search's pieces: directions spread over the whole sphere, the smallest rotations between
    directions (the opposite one included), point-to-segment distances."""
    from o3dskin.correspondence import _segment_distance, _sphere_dirs
    from o3dskin.fitting import minimal_rotation, minimal_rotations

    D = _sphere_dirs(40)
    assert np.allclose(np.linalg.norm(D, axis=1), 1.0)
    cos = D @ D.T
    np.fill_diagonal(cos, -1.0)
    assert np.degrees(np.arccos(cos.max(1))).min() > 20.0  # no two directions bunched ...
    rng = np.random.default_rng(0)
    probe = rng.normal(size=(500, 3))
    probe /= np.linalg.norm(probe, axis=1, keepdims=True)
    assert np.degrees(np.arccos((probe @ D.T).max(1))).max() < 30.0  # ... and no direction far from them
    a = np.array([0.0, -1.0, 0.0])
    B = np.vstack([D, -a, a])
    R = minimal_rotations(a, B)
    assert np.allclose(R[:5], [minimal_rotation(a, b) for b in B[:5]], atol=1e-9)  # the single one's rotations
    assert np.allclose(np.einsum("nij,j->ni", R, a), B, atol=1e-9)
    assert np.allclose(np.einsum("nij,nkj->nik", R, R), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    # smallest: the axis normal to both directions (a vector normal to both stays put)
    n = np.cross(a, D[:5])
    assert np.allclose(np.einsum("nij,nj->ni", R[:5], n), n, atol=1e-9)
    A0, B0 = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    X = rng.normal(size=(30, 3))
    t = np.linspace(0.0, 1.0, 2001)
    brute = np.array([[np.linalg.norm(x - (A0[j] + t[:, None] * (B0[j] - A0[j])), axis=1).min() for j in range(4)]
                      for x in X])
    assert np.allclose(_segment_distance(X, A0, B0), brute, atol=1e-3)


@pytest.mark.slow
def test_arm_search_raises_an_arm_registered_hanging_down(tpl, monkeypatch):
    """An action cloud whose right hand rests on the head (neither is a geodesic extremity: the registration
    starts that arm hanging down and leaves it there): the arm search, run with the hand search, poses it afresh
    and the right arm's points land near the truth; the search shared with a forked process gives the map it
    gives in this process alone."""
    import o3dskin.correspondence as corr
    from o3dskin.posing import bone_parts

    c = Generator(0).case(0, kind="cloud", style="action", n_points=60000)
    sh = clean(as_shape(c.points, None), orientation="tree")  # (with these normals the arm registers hanging)
    gt = c.template_points[sh.index_map]
    parts = bone_parts(tpl.skeleton)
    w = np.asarray(tpl.weights[:, np.isin(parts, ("arm_r", "hand_r"))].sum(1)).ravel()
    right_arm = w[cKDTree(tpl.vertices).query(gt)[1]] > 0.5
    out = {}
    for on in (False, True):
        monkeypatch.setattr(corr, "_ARM_SEARCH", on)
        cor = correspond(tpl, sh, seed=0, hand_search=True)
        e = _err(cor, gt)
        out[on] = (e[right_arm].mean(), e.mean(), cor)
    assert "arms_moved" not in out[False][2].info and out[True][2].info.get("arms_moved") == "arm_r"
    # measured: the right arm's points 50.5 -> 15.6 cm off (its hand still turned wrong), the whole map 5.81 -> 3.09 cm
    assert out[True][0] < 0.4 * out[False][0], (out[False][0], out[True][0])
    assert out[True][1] < 0.7 * out[False][1], (out[False][1], out[True][1])
    monkeypatch.setenv("O3DSKIN_FORK", "0")
    here = correspond(tpl, sh, seed=0, hand_search=True)
    assert here.info["arm_r_search"] == out[True][2].info["arm_r_search"]
    assert np.array_equal(here.template_points, out[True][2].template_points)


@pytest.mark.slow
def test_a_poorly_explained_map_is_relabelled_from_the_axes(tpl, monkeypatch):
    """A raised-arms cloud whose left hand is lost in a hole and whose right hand rests on the head: no labelling
    of its tips explains more than ~55% of it (57 cm off); labelled afresh from the principal axes, the
    torso, legs and head land right."""
    import o3dskin.correspondence as corr_mod

    c = Generator(0).case(2, kind="cloud", style="raised", n_points=1_000_000)
    idx = np.sort(np.random.default_rng(1).choice(len(c.points), 60000, replace=False))
    sh = clean(as_shape(c.points[idx]), orientation="tree")  # (with these normals no labelling explains it)
    gt = c.template_points[idx][sh.index_map]
    cor = correspond(tpl, sh, seed=0)
    assert 0.35 < cor.info["relabelled"][0] < 0.6
    monkeypatch.setattr(corr_mod, "_RELABEL_BELOW", 0.35)  # (the threshold before)
    before = correspond(tpl, sh, seed=0)
    assert "relabelled" not in before.info
    # measured: 57.2 -> 8.2 cm (the arms still wrong)
    assert _err(cor, gt).mean() < 0.25 * _err(before, gt).mean(), (_err(before, gt).mean(), _err(cor, gt).mean())
    assert cor.info["mean_confidence"] > before.info["mean_confidence"] + 0.1


def test_an_arm_whose_pose_fits_poorly_is_doubtful(tpl):
    """An arm the arm search scored above DOUBTFUL_ARM_POSE and did not move is named doubtful, whatever its
    part confidence; one it moved, or one scored below, is not."""
    from o3dskin.correspondence import DOUBTFUL_ARM_POSE

    cor = correspond(tpl, clean(as_shape(tpl.vertices, tpl.faces)), shared_topology=False)
    assert cor.doubtful_parts == []
    cor.info["arm_l_rigid"] = [DOUBTFUL_ARM_POSE + 0.01, 0.02]
    cor.info["arm_r_rigid"] = [DOUBTFUL_ARM_POSE - 0.01]
    assert cor.doubtful_parts == ["arm_l"]
    assert cor.describe_doubts().startswith("the left arm (confidence 0.") and "pose" in cor.describe_doubts()
    cor.info["arms_moved"] = "arm_l"
    assert cor.doubtful_parts == []


@pytest.mark.slow
def test_a_wrong_arm_of_a_reliable_map_is_named(tpl):
    """A 20k-point contact cloud whose left arm is registered wrong (its hand 43 cm off) in a map judged reliable,
    every part confidence above the doubtful level: the arm search's rigid score names the arm."""
    from o3dskin.posing import bone_parts

    c = Generator(1).case(10, kind="cloud", style="contact", n_points=20000)
    sh = clean(as_shape(c.points))
    cor = correspond(tpl, sh, seed=0, hand_search=True)
    assert cor.reliable and min(cor.part_confidence[p] for p in ("arm_l", "arm_r")) > 0.45
    assert "arm_l" in cor.doubtful_parts
    gt = c.template_points[sh.index_map]
    parts = bone_parts(tpl.skeleton)
    arm_l = parts[np.asarray(tpl.weights.argmax(1)).ravel()[cKDTree(tpl.vertices).query(gt)[1]]] == "arm_l"
    assert _err(cor, gt)[arm_l].mean() > 0.1  # measured 0.19 m (its hand 0.43, the right arm, also named, 0.09)


def test_prepare_template_builds_what_the_first_correspondence_uses():
    """``prepare_template`` leaves on a fresh template the data ``correspond`` would build on its first call (so
    that call finds it: nothing of the template's is built again), and that data is the same either way."""
    from o3dskin.correspondence import _template_data, prepare_template
    from o3dskin.template import load_template

    fresh = load_template()
    assert not fresh._cache.get("corr_v2")
    prepare_template(fresh)
    keys = set(fresh._cache)
    assert "corr_v2" in keys and any(isinstance(k, tuple) and k[0] == "joint_regressor" for k in keys)
    before = {k: id(v) for k, v in fresh._cache.items()}
    td = _template_data(fresh)
    R = joint_regressor(fresh)
    assert {k: id(v) for k, v in fresh._cache.items()} == before  # (found, not built again)
    other = load_template()
    assert np.array_equal(td["tips"], _template_data(other)["tips"])
    assert (R != joint_regressor(other)).nnz == 0


def test_geodesic_rings_are_the_points_within_each_levels_band():
    """Each ring holds the points whose (unit-scaled) distance lies within the band of its level — the torso's
    only beyond the limbs' rings —, each weighted by its share of the ring's area: the rings found by slicing each
    sorted field are those of testing every point (infinite distances, unreachable points, in none)."""
    import scipy.sparse as sp

    from o3dskin.correspondence import _RING_LEVELS, _TORSO_LEVELS, geodesic_rings

    rng = np.random.default_rng(12)
    n, band = 3000, 0.012
    for _ in range(5):
        fields = rng.random((5, n)) * rng.uniform(0.5, 2.0)
        fields[:, rng.choice(n, 30)] = np.inf
        mass, units = rng.random(n), rng.uniform(0.8, 1.2, 6)
        R, keys = geodesic_rings(fields, mass, units, band=band)
        R2, keys2 = geodesic_rings(fields, mass, units, band=band, orders=np.argsort(fields, axis=1, kind="stable"))
        assert keys2 == keys and (R2 != R).nnz == 0  # (the fields' orders given: the same rings)
        F = fields / units[:5, None]
        limbs = np.any([F[r] < _RING_LEVELS[r][-1] + 0.02 for r in range(1, 5)], axis=0)
        sets = [(r, lev, F[r]) for r in range(5) for lev in _RING_LEVELS[r]]
        sets += [(5, lev, np.where(limbs, np.inf, fields[0] / units[5])) for lev in _TORSO_LEVELS]
        ref, ref_keys = [], []
        for r, lev, f in sets:
            idx = np.flatnonzero(np.abs(f - lev) < band)
            if len(idx) >= 4:
                row = np.zeros(n)
                row[idx] = mass[idx] / mass[idx].sum()
                ref.append(row)
                ref_keys.append((r, round(float(lev), 3)))
        assert keys == ref_keys
        np.testing.assert_array_equal(R.toarray(), np.array(ref))
        assert isinstance(R, sp.csr_matrix) and R.shape == (len(keys), n)
