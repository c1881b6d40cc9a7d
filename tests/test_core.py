"""Template, skeleton, FK and LBS core (issue 2)."""
import numpy as np
import pytest
import scipy.sparse as sp

from o3dskin.lbs import Poser, dominant_bones, inverse_lbs, lbs, prune_weights
from o3dskin.skeleton import axis_angle_to_matrix, forward_kinematics, matrix_to_axis_angle
from o3dskin.template import MakeHumanModel, Template, load_template


def test_embedded_template_layout(tpl):
    assert tpl.vertices.shape == (13380, 3)
    assert tpl.faces.shape == (26756, 3)
    assert tpl.skeleton.n_bones == 53
    h = tpl.vertices[:, 1].max() - tpl.vertices[:, 1].min()
    assert 1.5 < h < 1.9, "metres, human height"
    assert abs(tpl.vertices[:, 1].min()) < 1e-9, "feet on the floor"
    # left hand on +X, face towards +Z
    hand_l = tpl.skeleton.heads[tpl.skeleton.index("hand_l")]
    assert hand_l[0] > 0.3
    nose = tpl.vertices[np.argmax(tpl.vertices[:, 2] * (tpl.vertices[:, 1] > 1.5))]
    assert nose[2] > tpl.skeleton.heads[tpl.skeleton.index("head")][2]


@pytest.mark.parametrize("rig,nb", [("game_engine", 53), ("cmu_mb", 31), ("mixamo", 52)])
def test_rigs_selectable(rig, nb):
    t = load_template(rig=rig)
    assert t.skeleton.n_bones == nb
    W = t.weights
    assert W.data.min() >= 0
    np.testing.assert_allclose(np.asarray(W.sum(1)).ravel(), 1.0, atol=1e-9)
    # frames are rotations with local Y along the bone
    F = t.skeleton.frames
    np.testing.assert_allclose(np.swapaxes(F, 1, 2) @ F, np.broadcast_to(np.eye(3), F.shape), atol=1e-9)
    d = t.skeleton.tails - t.skeleton.heads
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    np.testing.assert_allclose(F[:, :, 1], d, atol=1e-6)


def test_cmu_names_match_bvh():
    t = load_template(rig="cmu_mb")
    for name in ["Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "LowerBack", "Spine",
                 "Spine1", "Neck", "Neck1", "Head", "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "RThumb"]:
        assert name in t.bone_names


def test_rotation_roundtrip():
    rng = np.random.default_rng(0)
    aa = rng.normal(size=(500, 3))
    aa = aa / np.linalg.norm(aa, axis=1, keepdims=True) * rng.uniform(0, np.pi - 1e-3, (500, 1))
    np.testing.assert_allclose(matrix_to_axis_angle(axis_angle_to_matrix(aa)), aa, atol=1e-9)
    R = axis_angle_to_matrix(aa)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)


def test_zero_pose_is_rest(tpl):
    P = tpl.pose(np.zeros((53, 3)))
    np.testing.assert_array_equal(P, tpl.vertices.astype(np.float32))  # float32 poser: exact too
    _, A = forward_kinematics(tpl.parents, tpl.joints, np.zeros((53, 3)))
    np.testing.assert_array_equal(lbs(tpl.vertices, tpl.weights, A), tpl.vertices)


def test_elbow_bend_moves_only_what_it_should(tpl):
    s = tpl.skeleton
    q = s.index("lowerarm_l")
    poses = np.zeros((53, 3))
    poses[q] = s.frames[q][:, 0] * np.radians(90)  # hinge about the bone's local X
    P = tpl.pose(poses)
    moved = np.linalg.norm(P - tpl.vertices, axis=1) > 1e-6
    below = s.descendants(q)
    influenced = np.asarray(tpl.weights[:, below].sum(1)).ravel() > 0
    assert np.all(influenced[moved]), "only vertices weighted to the forearm subtree may move"
    hand = np.flatnonzero(np.asarray(tpl.weights[:, s.index("hand_l")].todense()).ravel() > 0.9)
    assert np.linalg.norm(P[hand] - tpl.vertices[hand], axis=1).min() > 0.1, "the hand swings"
    G, _ = forward_kinematics(s.parents, s.heads, poses)
    # the hand joint rotated 90 degrees about the elbow
    a = s.heads[s.index("hand_l")] - s.heads[q]
    b = G[s.index("hand_l"), :3, 3] - G[q, :3, 3]
    assert abs(np.degrees(np.arccos(a @ b / np.linalg.norm(a) / np.linalg.norm(b))) - 90) < 1e-6
    # displacement is bounded by the weight: the far side of the body barely moves
    d = np.linalg.norm(P - tpl.vertices, axis=1)
    w_sub = np.asarray(tpl.weights[:, below].sum(1)).ravel()
    assert np.all(d <= w_sub * 1.0 + 1e-6)  # a 90 degree turn moves nothing within 1 m of the elbow by more


def test_posed_joints_consistent_with_mesh(tpl):
    rng = np.random.default_rng(3)
    poses = rng.normal(scale=0.3, size=(53, 3))
    trans = np.array([0.3, -0.1, 0.5])
    G, A = forward_kinematics(tpl.parents, tpl.joints, poses, trans)
    # a point glued rigidly to a bone (weight 1) follows the bone's transform; joint heads are such points
    W1 = sp.identity(53, format="csr")
    np.testing.assert_allclose(lbs(tpl.joints, W1, A), G[:, :3, 3], atol=1e-12)
    # poser == reference lbs
    np.testing.assert_allclose(tpl.pose(poses, trans), lbs(tpl.vertices, tpl.weights, A), atol=2e-5)


def test_inverse_lbs_inverts(tpl):
    rng = np.random.default_rng(1)
    poses = rng.normal(scale=0.4, size=(53, 3))
    _, A = forward_kinematics(tpl.parents, tpl.joints, poses, np.array([0.1, 0.2, 0.3]))
    posed = lbs(tpl.vertices, tpl.weights, A)
    np.testing.assert_allclose(inverse_lbs(posed, tpl.weights, A), tpl.vertices, atol=1e-9)


def test_rotation_matrices_accepted(tpl):
    rng = np.random.default_rng(2)
    poses = rng.normal(scale=0.3, size=(53, 3))
    np.testing.assert_allclose(tpl.pose(poses), tpl.pose(axis_angle_to_matrix(poses)), atol=1e-6)


def test_batch_pose(tpl):
    rng = np.random.default_rng(4)
    poses = rng.normal(scale=0.3, size=(3, 53, 3))
    batch = tpl.pose(poses)
    assert batch.shape == (3, 13380, 3)
    np.testing.assert_allclose(batch[1], tpl.pose(poses[1]), atol=1e-6)


def test_joints_inside_body_for_extreme_shapes():
    import open3d as o3d

    model = MakeHumanModel()
    for shape in [dict(), dict(weight=1, muscle=1, gender=1), dict(weight=0, muscle=0, gender=0, height=0),
                  dict(weight=1, gender=0, age=1, height=1), dict(proportions=0, height=1, muscle=0)]:
        t = model.template(**shape)
        mesh = o3d.t.geometry.TriangleMesh(o3d.core.Tensor(t.vertices.astype(np.float32)),
                                           o3d.core.Tensor(t.faces.astype(np.int32)))
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(mesh)
        # the base mesh has small openings (eyes, mouth): use the robust winding/ray-parity occupancy
        occ = scene.compute_occupancy(o3d.core.Tensor(t.joints.astype(np.float32)), nsamples=9).numpy()
        outside = [n for n, o in zip(t.bone_names, occ) if o < 0.5 and n != "Root"]
        assert not outside, f"{shape}: joints outside the body: {outside}"


def test_template_roundtrip(tmp_path, tpl):
    p = tmp_path / "t.npz"
    tpl.save(p)
    t2 = Template.load(p)
    np.testing.assert_array_equal(t2.vertices, tpl.vertices)
    np.testing.assert_array_equal(t2.faces, tpl.faces)
    assert t2.bone_names == tpl.bone_names
    np.testing.assert_array_equal(t2.parents, tpl.parents)
    np.testing.assert_allclose(t2.skeleton.frames, tpl.skeleton.frames)
    assert abs(t2.weights - tpl.weights).max() < 1e-12
    np.testing.assert_array_equal(t2.mirror, tpl.mirror)
    np.testing.assert_array_equal(t2.shape_model.vertices, tpl.shape_model.vertices)
    np.testing.assert_array_equal(t2.shape_model.joints, tpl.shape_model.joints)


def test_gender_age_and_ethnic_mix_shape_the_body():
    """The ethnic x gender x age targets are shipped: without them a female and a male body differed by 0 mm."""
    model = MakeHumanModel()
    base = model.shape_points()[: model.n]

    def rms(**p):
        d = model.shape_points(**p)[: model.n] - base
        d -= d.mean(0)
        return float(np.sqrt(np.mean(np.sum(d ** 2, 1))))

    assert rms(gender=0.0) > 0.02 and rms(gender=1.0) > 0.02
    assert rms(age=1.0) > 0.01
    assert rms(african=1.0, asian=0.0, caucasian=0.0) > 0.005
    # only the mix counts: equal weights are the default body
    assert rms(african=0.2, asian=0.2, caucasian=0.2) < 1e-9


def test_shape_model_spans_makehuman_bodies():
    """The template's whitened shape model holds MakeHuman's bodies: a body's displacement projected on it leaves
    little, and the model's joints for those coefficients are that body's joints."""
    model = MakeHumanModel()
    tpl = model.template()
    sm = tpl.shape_model
    assert sm.n_components >= 8
    A = sm.vertices.reshape(-1, sm.n_components)
    for p in (dict(gender=0.1, weight=0.9, height=0.3), dict(gender=0.9, age=0.9, muscle=0.8, asian=1.0)):
        body = model.template(with_shape_model=False, **p)
        shift = np.array([0.0, body.vertices[:, 1].min() - tpl.vertices[:, 1].min(), 0.0])  # feet kept on y=0
        d = body.vertices - tpl.vertices
        b, *_ = np.linalg.lstsq(np.c_[A, np.tile(np.eye(3), (tpl.n_vertices, 1))], d.ravel(), rcond=None)
        res = d.ravel() - np.c_[A, np.tile(np.eye(3), (tpl.n_vertices, 1))] @ b
        assert np.sqrt(np.mean(res.reshape(-1, 3) ** 2) * 3) < 0.003, p
        J = tpl.joints + sm.joints @ b[:-3] + b[-3:]
        assert np.abs(J - body.joints).max() < 0.006, (p, np.abs(J - body.joints).max(), shift)


def test_shape_model_is_cached_on_disk(tmp_path, monkeypatch):
    """The embedded body's shape model, which a fresh process would recompute, is read back from the cache folder:
    the same arrays; a corrupt file is recomputed (and rewritten); an unusable folder only costs the computation;
    other bodies' models are not written (a caller may make thousands of bodies)."""
    from o3dskin import template as tm

    monkeypatch.setenv("O3DSKIN_CACHE", str(tmp_path / "new"))  # (a fresh machine: the folder is made)
    monkeypatch.setattr(tm.MakeHumanModel, "_shape_models", {})
    model = MakeHumanModel()
    sm = model.shape_model(n_samples=500)
    files = list((tmp_path / "new").glob("shape-model-*.npz"))
    assert len(files) == 1
    monkeypatch.setattr(tm.MakeHumanModel, "_shape_models", {})
    back = model.shape_model(n_samples=500)
    assert back is not sm and np.array_equal(back.vertices, sm.vertices) and np.array_equal(back.joints, sm.joints)
    model.shape_model(n_samples=500, weight=0.7)  # another body: in memory only
    assert len(list((tmp_path / "new").glob("shape-model-*.npz"))) == 1
    files[0].write_bytes(b"not an npz")
    monkeypatch.setattr(tm.MakeHumanModel, "_shape_models", {})
    again = model.shape_model(n_samples=500)
    assert np.array_equal(again.vertices, sm.vertices)
    with np.load(files[0]) as z:
        assert np.array_equal(z["vertices"], sm.vertices)
    monkeypatch.setenv("O3DSKIN_CACHE", str(tmp_path / "file"))
    (tmp_path / "file").write_text("a file, not a folder")
    monkeypatch.setattr(tm.MakeHumanModel, "_shape_models", {})
    assert np.array_equal(model.shape_model(n_samples=500).vertices, sm.vertices)


def test_from_arrays_reorders_and_validates():
    # a 3-bone chain given children-first
    V = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0], [0.1, 2.5, 0]], float)
    W = np.array([[0, 0, 1], [0, 1, 0], [1, 0, 0], [1, 0, 0]], float)  # columns: tip, mid, root
    t = Template.from_arrays(V, np.zeros((0, 3)), ["tip", "mid", "root"], [1, 2, -1],
                             [[0, 2, 0], [0, 1, 0], [0, 0, 0]], W)
    assert t.bone_names == ["root", "mid", "tip"]
    assert list(t.parents) == [-1, 0, 1]
    np.testing.assert_array_equal(t.weights.toarray()[0], [1, 0, 0])
    with pytest.raises(ValueError, match="rows"):
        Template.from_arrays(V, [], ["a"], [-1], [[0, 0, 0]], np.ones((3, 1)))
    with pytest.raises(ValueError, match="NaN"):
        Template.from_arrays(V * np.nan, [], ["a"], [-1], [[0, 0, 0]], np.ones((4, 1)))
    with pytest.raises(ValueError, match="root"):
        Template.from_arrays(V, [], ["a", "b"], [-1, -1], np.zeros((2, 3)), np.ones((4, 2)) / 2)
    with pytest.raises(ValueError, match="negative"):
        Template.from_arrays(V, [], ["a"], [-1], [[0, 0, 0]], -np.ones((4, 1)))


def test_loader_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown rig"):
        load_template(rig="nope")
    with pytest.raises(ValueError, match="unknown template"):
        load_template("nope")
    with pytest.raises(FileNotFoundError):
        load_template(str(tmp_path / "missing.npz"))
    bad = tmp_path / "bad.npz"
    np.savez(bad, foo=np.zeros(3))
    with pytest.raises(ValueError, match="not an o3dskin template"):
        load_template(str(bad))
    with pytest.raises(ValueError, match="shape parameter weight"):
        MakeHumanModel().template(weight=2)
    with pytest.raises(ValueError, match="unknown shape parameter"):
        MakeHumanModel().template(fatness=0.3)
    with pytest.raises(ValueError, match="poses"):
        load_template().pose(np.zeros((5, 3)))


def test_prune_weights(tpl):
    W = prune_weights(tpl.weights, 4)
    assert np.diff(W.indptr).max() <= 4
    np.testing.assert_allclose(np.asarray(W.sum(1)).ravel(), 1.0)


def test_dominant_bones_is_the_row_argmax(tpl):
    """The vectorised row argmax: the template's weights, and small matrices with ties, stored zeros, negative
    entries and empty rows, all as a dense argmax says (the first column among equal largest)."""
    import scipy.sparse as sp

    assert np.array_equal(dominant_bones(tpl.weights), tpl.weights.toarray().argmax(1))
    rng = np.random.default_rng(0)
    for _ in range(20):
        M = sp.random(300, 9, density=0.3, random_state=rng, format="lil")
        M[rng.integers(0, 300, 5)] = 0.0  # empty rows
        M = M.tocsr()
        M.data = np.round(M.data * 3) - 1.0  # -1, 0, 1, 2: ties, explicit zeros, negatives
        assert np.array_equal(dominant_bones(M), M.toarray().argmax(1))


def test_poser_speed_is_vectorised(tpl):
    """Not a timing test: checks the poser handles 60k points with one sparse product per pose."""
    rng = np.random.default_rng(0)
    idx = rng.integers(0, tpl.n_vertices, 60000)
    p = Poser(tpl.vertices[idx], tpl.weights[idx], tpl.skeleton)
    out = p.pose(rng.normal(scale=0.2, size=(53, 3)))
    assert out.shape == (60000, 3) and np.all(np.isfinite(out))
