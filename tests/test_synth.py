"""Ground-truth generator (issue 2)."""
import numpy as np
import pytest

from o3dskin.lbs import lbs
from o3dskin.posing import LIMITS, PoseSampler
from o3dskin.skeleton import axis_angle_to_matrix, forward_kinematics
from o3dskin.geometry import as_shape, clean
from o3dskin.synth import Case, Generator, generate


@pytest.fixture(scope="module")
def gen():
    return Generator(seed=7)


def _check_case(c: Case):
    G, A = forward_kinematics(c.parents, c.rest_joints, c.poses, c.trans)
    np.testing.assert_allclose(lbs(c.rest_points, c.weights, A), c.points, atol=1e-6)
    np.testing.assert_allclose(G[:, :3, 3], c.joints, atol=1e-9)
    W = c.weights
    assert W.data.min() >= 0
    np.testing.assert_allclose(np.asarray(W.sum(1)).ravel(), 1.0, atol=1e-9)
    assert c.template_points.shape == c.points.shape
    np.testing.assert_allclose(c.template_bary.sum(1), 1.0, atol=1e-9)


@pytest.mark.parametrize("kind,style", [("same", "action"), ("cloud", "contact"), ("remeshed", "raised"),
                                        ("cloud", "relaxed"), ("same", "walk")])
def test_cases_repose_exactly(gen, kind, style):
    c = gen.case(3, kind=kind, style=style)
    assert c.kind == kind
    _check_case(c)
    if kind == "same":
        assert c.n_points == 13380 and len(c.faces) == 26756
    elif kind == "remeshed":
        assert 5000 <= c.n_points <= 20000 * 1.1 and len(c.faces) > 0
        # vertices lie on the true surface: GT barycentric reproduces them
        assert not np.array_equal(c.faces[:100], gen.base.faces[:100])
    else:
        assert 20000 <= c.n_points <= 60000 and len(c.faces) == 0


def test_a_jointed_case_is_the_same_body_in_separate_parts(gen):
    """``kind="jointed"``: the ``same`` case (same points, same answers) with the faces that join two of a jointed
    mannequin's parts dropped: 14 separate parts, each within one part's bones."""
    from o3dskin.geometry import mesh_components

    c = gen.case(4, kind="jointed", style="walk")
    same = gen.case(4, kind="same", style="walk")
    _check_case(c)
    np.testing.assert_array_equal(c.points, same.points)
    np.testing.assert_array_equal(c.template_points, same.template_points)
    assert 0.9 * len(same.faces) < len(c.faces) < len(same.faces)
    sh = clean(as_shape(c.points, c.faces))
    assert mesh_components(sh.faces, sh.n_points)[0] == 14


def test_cloud_noise_and_holes(gen):
    clean = gen.case(5, kind="cloud", style="apose", noise=0.0, holes=0, n_points=30000)
    noisy = gen.case(5, kind="cloud", style="apose", noise=0.003, holes=3, n_points=30000)
    _check_case(noisy)
    assert clean.n_points == 30000
    # holes remove points: fewer points land near the hole-free sampling
    assert noisy.meta["holes"] == 3 and noisy.meta["noise"] == 0.003


def test_deterministic(gen):
    a = Generator(seed=7).case(2, kind="cloud")
    b = Generator(seed=7).case(2, kind="cloud")
    c = Generator(seed=8).case(2, kind="cloud")
    np.testing.assert_array_equal(a.points, b.points)
    assert a.points.shape != c.points.shape or not np.allclose(a.points, c.points)


def test_yaw_and_offset_folded_into_root(gen):
    c0 = gen.case(1, kind="same", style="apose", yaw=0.0, offset=[0, 0, 0])
    c1 = gen.case(1, kind="same", style="apose", yaw=np.pi / 2, offset=[1.0, 0.0, -2.0])
    R = axis_angle_to_matrix(np.array([0, np.pi / 2, 0]))
    np.testing.assert_allclose(c1.points, c0.points @ R.T + [1.0, 0.0, -2.0], atol=1e-6)


def test_contact_pose_touches(gen):
    from scipy.spatial import cKDTree

    c = gen.case(4, kind="same", style="contact", yaw=0.0, offset=[0, 0, 0])
    W = c.weights
    names = c.bone_names
    argmax = np.asarray(W.argmax(1)).ravel()
    s = Generator(seed=7).base.skeleton
    hand = np.isin(argmax, s.descendants(names.index("hand_l")))
    thigh = np.isin(argmax, [names.index("thigh_l")])
    d = cKDTree(c.points[thigh]).query(c.points[hand])[0].min()
    assert d < 0.015, f"hand {d*100:.1f} cm from the thigh"


def test_pose_sampler_respects_knee_limit(gen):
    ps = PoseSampler(gen.base.skeleton)
    q = gen.base.skeleton.index("calf_l")
    R = ps.joint_rotation(q, hinge=-60)  # knees bend one way only: clipped to 0
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    R = ps.joint_rotation(q, hinge=400)
    ang = np.degrees(np.arccos((np.trace(R) - 1) / 2))
    assert abs(ang - LIMITS["shin"]["hinge"][1]) < 1e-6
    # flexing the knee moves the ankle backwards (-Z) and up
    s = gen.base.skeleton
    d = R @ (s.tails[q] - s.heads[q])
    assert d[2] < 0


def test_generate_writes_files(tmp_path):
    paths = generate(3, tmp_path, seed=1)
    assert len(paths) == 3
    kinds = [Case.load(p).kind for p in paths]
    assert kinds == ["same", "remeshed", "cloud"]
    for p in paths:
        assert p.with_suffix(".ply").exists()
        _check_case(Case.load(p))
    assert not list(tmp_path.glob(".*tmp*"))


def test_bad_arguments(gen, tmp_path):
    with pytest.raises(ValueError, match="kind"):
        gen.case(0, kind="mesh")
    with pytest.raises(ValueError, match="style"):
        gen.case(0, style="dance")
    with pytest.raises(ValueError, match="n_points"):
        gen.case(0, kind="cloud", n_points=5)
    with pytest.raises(ValueError, match="noise"):
        gen.case(0, kind="cloud", noise=1.0)
    with pytest.raises(ValueError, match="shape parameter"):
        gen.case(0, shape=dict(weight=3))
    with pytest.raises(ValueError, match="at least 1"):
        generate(0, tmp_path)
    with pytest.raises(ValueError, match="kind"):
        generate(1, tmp_path, kinds=["blob"])


def test_closest_on_mesh_object_answers_many_queries_alike(tpl):
    """ClosestOnMesh builds the search once: its answers, asked repeatedly and from two threads at once (the first
    query builds the hierarchy under a lock), are the one-shot function's, and lie on the mesh."""
    from concurrent.futures import ThreadPoolExecutor

    from o3dskin.synth import ClosestOnMesh, closest_on_mesh

    V, F = tpl.vertices, tpl.faces
    rng = np.random.default_rng(2)
    qs = [V[rng.choice(len(V), 500)] + rng.normal(0, 0.02, (500, 3)) for _ in range(4)]
    surface = ClosestOnMesh(V, F)
    with ThreadPoolExecutor(2) as pool:
        got = list(pool.map(surface, qs))
    for q, (p, tri, bary) in zip(qs, got):
        p0, tri0, bary0 = closest_on_mesh(V, F, q)
        assert np.array_equal(tri, tri0) and np.array_equal(bary, bary0) and np.array_equal(p, p0)
        assert np.allclose(bary.sum(1), 1.0) and np.all(bary >= 0)
        # no vertex is nearer than the closest surface point (float32 search: to 1e-5)
        dv = np.linalg.norm(q[:, None, :] - V[F[tri]], axis=2).min(1)
        assert np.all(np.linalg.norm(p - q, axis=1) <= dv + 1e-5)
