"""LBS registration internals (o3dskin.fitting)."""
import numpy as np

from o3dskin.fitting import LBSRegistration, world_from_relative
from o3dskin.skeleton import axis_angle_to_matrix
from o3dskin.skeleton_transfer import joint_regressor
from o3dskin.template import load_template


def _setup(with_joints: bool):
    tpl = load_template()
    rng = np.random.default_rng(0)
    n = tpl.n_vertices
    Phi = np.linalg.qr(rng.normal(size=(n, 6)))[0] * np.sqrt(n) * 0.01
    reg = LBSRegistration(tpl.vertices, tpl.faces, tpl.weights, tpl.skeleton, tpl.vertices, np.ones((n, 3)),
                          shape_basis=Phi, shape_evals=np.ones(6),
                          joint_regressor=joint_regressor(tpl) if with_joints else None)
    Rw = world_from_relative(tpl.parents, axis_angle_to_matrix(rng.normal(scale=0.3, size=(tpl.skeleton.n_bones, 3))))
    return tpl, reg, Rw, rng


def test_shape_and_scale_steps_recover_a_known_deformation():
    """Gauss-Newton on fixed pairs recovers rest-shape coefficients (whose joints move with the shape) and the
    global scale of a target made with them: the shape Jacobian includes the joints' motion."""
    tpl, reg, Rw, rng = _setup(True)
    trans = np.array([0.1, 0.0, -0.2])
    c_true = rng.normal(scale=1.0, size=reg.c.shape)
    reg.c[:] = c_true
    reg.scale = 1.15
    target = reg.posed(Rw, trans)[0][: tpl.n_vertices].copy()
    moved = np.abs(reg.rest_joints() - tpl.joints).max()
    assert moved > 0.005  # the joints really follow the shape
    reg.c[:] = 0.0
    reg.scale = 1.0
    ids = np.arange(tpl.n_vertices)
    for _ in range(3):  # Gauss-Newton converges in a few steps only with the exact Jacobian
        Rw, trans, _ = reg.step(Rw, trans, 1.0, -1.0, lam_pose=1e-9, solve_shape=True, lam_shape=1e-9,
                                pairs=(ids, target), solve_scale=True)
    P = reg.posed(Rw, trans)[0][: tpl.n_vertices]
    assert np.abs(P - target).max() < 1e-4
    np.testing.assert_allclose(reg.c, c_true, atol=1e-2)
    assert abs(reg.scale - 1.15) < 1e-3


def test_shape_prior_leaves_size_to_the_scale():
    """A shape basis that can inflate the body (it holds the coordinate functions) trades with the global scale;
    the prior on the displacement makes the scale take a bigger body's size and keeps the shape near zero."""
    tpl = load_template()
    n = tpl.n_vertices
    rng = np.random.default_rng(1)
    Phi = np.linalg.qr(np.c_[tpl.vertices - tpl.vertices.mean(0), rng.normal(size=(n, 3))])[0] * np.sqrt(n) * 0.01
    out = {}
    for prior in (0.0, 1e-2):
        reg = LBSRegistration(tpl.vertices, tpl.faces, tpl.weights, tpl.skeleton, tpl.vertices, np.ones((n, 3)),
                              shape_basis=Phi, shape_evals=np.ones(6))
        reg.c[:] = rng.normal(scale=2.0, size=reg.c.shape)  # start inflated the wrong way
        Rw, trans = np.repeat(np.eye(3)[None], tpl.skeleton.n_bones, 0), np.zeros(3)
        ids = np.arange(0, n, 5)
        for _ in range(20):
            Rw, trans, _ = reg.step(Rw, trans, 1.0, -1.0, lam_pose=1e-6, solve_shape=True, lam_shape=1e-6,
                                    pairs=(ids, 1.2 * tpl.vertices[ids]), solve_scale=True, shape_prior=prior)
        out[prior] = (reg.scale, np.sqrt(3 * np.mean((reg.rest_vertices() - tpl.vertices) ** 2)),
                      np.abs(reg.posed(Rw, trans)[0][:n] - 1.2 * tpl.vertices).max())
    scale, shape_rms, fit = out[1e-2]
    assert abs(scale - 1.2) < 0.01 and shape_rms < 0.005 and fit < 0.01, out
    assert out[0.0][1] > 2 * shape_rms  # without the prior the start's inflation stays


def test_virtual_points_are_pair_only():
    tpl, reg, Rw, _ = _setup(False)
    import scipy.sparse as sp

    R = sp.csr_matrix(np.full((1, tpl.n_vertices), 1.0 / tpl.n_vertices))
    reg2 = LBSRegistration(tpl.vertices, tpl.faces, tpl.weights, tpl.skeleton, tpl.vertices, np.ones_like(tpl.vertices),
                           virtual=R)
    assert reg2.rest_vertices().shape == tpl.vertices.shape
    np.testing.assert_allclose(reg2.V[-1], tpl.vertices.mean(0), atol=1e-12)
    assert reg2.tsel.max() < tpl.n_vertices  # never in closest-point pairs


def test_morph_step_recovers_a_body_of_the_shape_model():
    """The body-shape model's Jacobian (vertices and the joints they carry) is exact: Gauss-Newton on fixed pairs
    recovers the coefficients of a posed body made with them, and its joints."""
    tpl = load_template()
    sm = tpl.shape_model
    n = tpl.n_vertices
    rng = np.random.default_rng(3)
    reg = LBSRegistration(tpl.vertices, tpl.faces, tpl.weights, tpl.skeleton, tpl.vertices, np.ones((n, 3)),
                          morph_basis=sm.vertices, morph_joints=sm.joints)
    Rw = world_from_relative(tpl.parents, axis_angle_to_matrix(rng.normal(scale=0.3, size=(tpl.skeleton.n_bones, 3))))
    trans = np.array([0.0, 0.1, 0.3])
    b_true = rng.normal(size=sm.n_components)
    reg.b[:] = b_true
    target = reg.posed(Rw, trans)[0].copy()
    joints_true = reg.rest_joints().copy()
    assert np.abs(joints_true - tpl.joints).max() > 0.01  # the joints really move with the body shape
    reg.b[:] = 0.0
    ids = np.arange(n)
    for _ in range(4):
        Rw, trans, _ = reg.step(Rw, trans, 1.0, -1.0, lam_pose=1e-9, solve_shape=True, pairs=(ids, target),
                                morph_prior=1e-12)
    assert np.abs(reg.posed(Rw, trans)[0] - target).max() < 1e-4
    np.testing.assert_allclose(reg.b, b_true, atol=1e-2)
    assert np.abs(reg.rest_joints() - joints_true).max() < 1e-4


def test_morph_prior_keeps_the_shape_at_the_template_without_data():
    """With no say from the data (a target equal to the template), the prior holds every coefficient at zero, with
    or without the free-form shape; without a prior weight the coefficients are left alone."""
    tpl = load_template()
    sm = tpl.shape_model
    n = tpl.n_vertices
    reg = LBSRegistration(tpl.vertices, tpl.faces, tpl.weights, tpl.skeleton, tpl.vertices, np.ones((n, 3)),
                          morph_basis=sm.vertices, morph_joints=sm.joints)
    Rw, trans = np.repeat(np.eye(3)[None], tpl.skeleton.n_bones, 0), np.zeros(3)
    reg.b[:] = 0.5
    ids = np.arange(0, n, 7)
    for _ in range(3):
        Rw, trans, _ = reg.step(Rw, trans, 1.0, -1.0, solve_shape=True, pairs=(ids, tpl.vertices[ids]),
                                morph_prior=1e-6)
    assert np.abs(reg.b).max() < 1e-3
    reg.b[:] = 0.5
    for _ in range(3):
        Rw, trans, _ = reg.step(Rw, trans, 1.0, -1.0, pairs=(ids, tpl.vertices[ids]), morph_prior=1e-6)
    assert np.abs(reg.b).max() < 1e-3
    reg.b[:] = 0.5
    reg.step(Rw, trans, 1.0, -1.0, solve_shape=True, pairs=(ids, tpl.vertices[ids]))
    assert np.all(reg.b == 0.5)


def test_morph_basis_shape_is_checked():
    import pytest

    tpl = load_template()
    n = tpl.n_vertices
    with pytest.raises(ValueError, match="morph_basis"):
        LBSRegistration(tpl.vertices, tpl.faces, tpl.weights, tpl.skeleton, tpl.vertices, np.ones((n, 3)),
                        morph_basis=np.zeros((n, 2, 4)), morph_joints=np.zeros((tpl.skeleton.n_bones, 3, 4)))
    with pytest.raises(ValueError, match="morph_joints"):
        LBSRegistration(tpl.vertices, tpl.faces, tpl.weights, tpl.skeleton, tpl.vertices, np.ones((n, 3)),
                        morph_basis=np.zeros((n, 3, 4)), morph_joints=np.zeros((2, 3, 4)))


def test_pairs_one_way_are_the_target_side_of_both_ways():
    """``both_ways=False`` keeps only the target -> template pairs, which lead the two-way list."""
    tpl, reg, _, _ = _setup(False)
    P, _, _ = reg.posed(np.tile(np.eye(3), (tpl.skeleton.n_bones, 1, 1)), np.zeros(3))
    Pn = reg.vertex_normals(P, tpl.faces)
    v2, t2, n2 = reg.pairs(P, Pn, 0.05, -1.0)
    v1, t1, n1 = reg.pairs(P, Pn, 0.05, -1.0, both_ways=False)
    assert 0 < len(v1) < len(v2)
    assert len(v2) - len(v1) > 100  # the template -> target pairs left out
    np.testing.assert_array_equal(v1, v2[: len(v1)])
    np.testing.assert_array_equal(t1, t2[: len(t1)])
    np.testing.assert_array_equal(n1, n2[: len(n1)])


def test_pairs_from_normal_sums_are_those_from_unit_normals():
    """The steps hand :meth:`pairs` the posed normals not yet of unit length (only the paired rows are made so):
    the same pairs, to the bit, as from the unit normals, for a normal test that rejects pairs."""
    tpl, reg, _, _ = _setup(False)
    rng = np.random.default_rng(3)
    from o3dskin.skeleton import axis_angle_to_matrix
    from o3dskin.fitting import world_from_relative

    Rw = world_from_relative(tpl.skeleton.parents, axis_angle_to_matrix(rng.normal(0, 0.15, (tpl.skeleton.n_bones, 3))))
    P, _, _ = reg.posed(Rw, np.zeros(3))
    sums = reg._normal_sums(P)
    assert not np.allclose(np.linalg.norm(sums, axis=1), 1.0)
    for cos_min in (0.0, 0.6):
        a = reg.pairs(P, reg.vertex_normals(P, tpl.faces), 0.03, cos_min)
        b = reg.pairs(P, sums, 0.03, cos_min, unit=False)
        assert 0 < len(a[0]) < len(reg.T) + len(reg.tsel)  # (some pairs rejected)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    Rw2, t2, rms = reg.copy().step(Rw, np.zeros(3), 0.03, 0.6)
    assert np.isfinite(rms)


def test_one_way_steps_leave_a_part_without_data_where_it_is():
    """A target that is the template with its left hand cut off (a hole in a scan, a hand fused with the body),
    registered from the truth: two-way pairs pull the hand's vertices to the nearest target points (the forearm's
    end) and bend it; target -> template pairs only leave it where it is."""
    from o3dskin.geometry import vertex_normals

    tpl = load_template()
    n = tpl.n_vertices
    names = tpl.skeleton.names
    fingers = ("hand", "thumb", "index", "middle", "ring", "pinky")
    hand_bones = [i for i, nm in enumerate(names) if nm.endswith("_l") and any(k in nm for k in fingers)]
    hand = np.isin(np.asarray(tpl.weights.argmax(1)).ravel(), hand_bones)
    assert hand.sum() > 500
    Phi = np.linalg.qr(np.random.default_rng(0).normal(size=(n, 6)))[0] * np.sqrt(n) * 0.01
    P, Pn = tpl.vertices[~hand], vertex_normals(tpl.vertices, tpl.faces)[~hand]
    off = {}
    for both_ways in (True, False):
        reg = LBSRegistration(tpl.vertices, tpl.faces, tpl.weights, tpl.skeleton, P, Pn, shape_basis=Phi,
                              shape_evals=np.ones(6))
        Rw, trans = np.tile(np.eye(3), (tpl.skeleton.n_bones, 1, 1)), np.zeros(3)
        for _ in range(6):
            Rw, trans, _ = reg.step(Rw, trans, 0.03, 0.5, lam_pose=1e-6, solve_shape=True, lam_shape=1e-3,
                                    solve_scale=True, shape_prior=1e-3, both_ways=both_ways)
        off[both_ways] = np.linalg.norm(reg.posed(Rw, trans)[0][:n] - tpl.vertices, axis=1)[hand].mean()
    assert off[True] > 0.004  # pulled by the pairs from the template side
    assert off[False] < 1e-6


def _noisy_full_registration(seed: int, **extra):
    """(template, its registration to a noisy copy of itself with every unknown — free-form shape, joints, body-shape
    model, scale —, the target points, rng)."""
    from o3dskin.geometry import vertex_normals

    tpl = load_template()
    n = tpl.n_vertices
    rng = np.random.default_rng(seed)
    Phi = np.linalg.qr(rng.normal(size=(n, 6)))[0] * np.sqrt(n) * 0.01
    sm = tpl.shape_model
    P = tpl.vertices + rng.normal(scale=0.003, size=(n, 3))
    kw = dict(shape_basis=Phi, shape_evals=np.ones(6), joint_regressor=joint_regressor(tpl), max_points=3000, **extra)
    if sm is not None:
        kw.update(morph_basis=sm.vertices, morph_joints=sm.joints)
    reg = LBSRegistration(tpl.vertices, tpl.faces, tpl.weights, tpl.skeleton, P, vertex_normals(P, tpl.faces), **kw)
    return tpl, reg, P, rng


def test_two_thread_step_is_the_one_thread_step(monkeypatch):
    """``threads=2`` (a step with nothing beside it) splits the pairs' normal equations between two threads: the
    same step up to rounding, with the free-form shape, the body-shape model and the scale all solved."""
    import o3dskin.fitting as fitting_mod
    pool = fitting_mod._two_threads()
    splits = []
    monkeypatch.setattr(fitting_mod, "_two_threads", lambda: splits.append(1) or pool)

    tpl, reg, P, rng = _noisy_full_registration(3)
    sm = tpl.shape_model
    Rw = world_from_relative(tpl.parents, axis_angle_to_matrix(rng.normal(scale=0.02, size=(tpl.skeleton.n_bones, 3))))
    out = {}
    for threads in (1, 2):
        r = reg.copy()
        R2, t2 = Rw, np.zeros(3)
        for _ in range(2):
            R2, t2, rms = r.step(R2, t2, 0.1, 0.0, lam_pose=1e-4, solve_shape=True, lam_shape=1e-3, solve_scale=True,
                                 morph_prior=1e-6 if sm is not None else 0.0, threads=threads)
        assert np.isfinite(rms)
        out[threads] = (R2, t2, r.c.copy(), r.scale, None if r.b is None else r.b.copy())
    assert len(splits) == 2  # the two-thread steps did split their pairs
    (R1, t1, c1, s1, b1), (R2, t2, c2, s2, b2) = out[1], out[2]
    assert np.abs(R1 - Rw).max() > 1e-4  # the steps did move the bones
    np.testing.assert_allclose(R2, R1, atol=1e-9)
    np.testing.assert_allclose(t2, t1, atol=1e-9)
    np.testing.assert_allclose(c2, c1, atol=1e-9)
    assert abs(s2 - s1) < 1e-9
    if b1 is not None:
        np.testing.assert_allclose(b2, b1, atol=1e-9)


def test_single_precision_steps_are_the_double_ones_to_a_fraction_of_their_size():
    """``single_precision=True`` (the correspondence's registrations): the normal equations' products in single
    precision, the solve in double. Damped steps (pose, free-form shape, body-shape model, scale; closest-point
    pairs, both block-sparse and plain) move the template as the double-precision ones do, to ~1e-4 of the move;
    the normal equations themselves agree to single precision."""
    regs = {single: _noisy_full_registration(5, single_precision=single)[1] for single in (False, True)}
    tpl = load_template()
    n, sm = tpl.n_vertices, tpl.shape_model
    rng = np.random.default_rng(6)
    assert regs[True].single and not regs[False].single
    Rw = world_from_relative(tpl.parents, axis_angle_to_matrix(rng.normal(scale=0.03, size=(tpl.skeleton.n_bones, 3))))
    G = regs[False].posed(Rw, np.zeros(3))
    for m in (300, 3000):  # (below and above _BLOCK_PAIRS)
        vi = rng.integers(0, n, m)
        nn = rng.normal(size=(m, 3))
        nn /= np.linalg.norm(nn, axis=1, keepdims=True)
        per_pair = (vi, vi, G[0][vi], nn, rng.random(m), rng.normal(scale=0.01, size=m))
        flags = (True, sm is not None, True)
        (A0, g0), (A1, g1) = (regs[s]._normal_equations(per_pair, G[1], Rw, G[2][:, :3, 3], *flags)
                              for s in (False, True))
        assert A1.dtype == g1.dtype == np.float64
        np.testing.assert_allclose(A1, A0, rtol=0, atol=1e-5 * np.abs(A0).max())
        np.testing.assert_allclose(g1, g0, rtol=0, atol=1e-5 * np.abs(g0).max())
    moved = {}
    for single, reg in regs.items():
        r = reg.copy()
        R2, t2 = Rw, np.zeros(3)
        for _ in range(3):
            R2, t2, rms = r.step(R2, t2, 0.1, 0.0, lam_pose=1e-4, solve_shape=True, lam_shape=1e-3, solve_scale=True,
                                 morph_prior=1e-6 if sm is not None else 0.0)
        assert np.isfinite(rms)
        moved[single] = r.posed(R2, t2)[0][:n]
    before = regs[False].posed(Rw, np.zeros(3))[0][:n]
    size = np.abs(moved[False] - before).max()
    assert size > 0.01  # (the steps moved the template by centimetres)
    assert np.abs(moved[True] - moved[False]).max() < 1e-4 * size


def test_a_registration_rebuilt_from_its_state_poses_the_same():
    """state() / with_state(): what a forked process sends back instead of the registration itself."""
    tpl, reg, Rw, rng = _setup(True)
    r = reg.resampled(500, 3)
    r.c[:] = rng.normal(scale=0.5, size=r.c.shape)
    r.scale = 1.1
    st = r.state()
    assert st["sample"] == (500, 3)
    back = reg.with_state(st)
    assert np.array_equal(back.T, r.T) and np.array_equal(back.tsel, r.tsel)  # the same sample, drawn again
    trans = np.array([0.0, 0.1, 0.0])
    assert np.array_equal(back.posed(Rw, trans)[0], r.posed(Rw, trans)[0])
    same = r.with_state(st)  # its own sample: a copy
    assert same.T is r.T and np.array_equal(same.c, r.c) and same.c is not r.c


def test_block_sparse_normal_equations_are_the_dense_ones():
    """Each limb's rotations get their products from that limb's pairs only (``_bone_groups``): the same
    J^T J and J^T r as with every bone in the dense block, with the shape, the body-shape model and the scale;
    the limbs are the arms and legs of the human rig (the crotch's pairs shared by both legs)."""
    from o3dskin.fitting import _bone_groups

    tpl = load_template()
    n = tpl.n_vertices
    rng = np.random.default_rng(5)
    Phi = np.linalg.qr(rng.normal(size=(n, 6)))[0] * np.sqrt(n) * 0.01
    sm = tpl.shape_model
    kw = dict(shape_basis=Phi, shape_evals=np.ones(6), joint_regressor=joint_regressor(tpl))
    if sm is not None:
        kw.update(morph_basis=sm.vertices, morph_joints=sm.joints)
    reg = LBSRegistration(tpl.vertices, tpl.faces, tpl.weights, tpl.skeleton, tpl.vertices, np.ones((n, 3)), **kw)
    dense, groups, overlaps = reg._groups
    assert overlaps  # (both legs move the crotch's points)
    blocks = reg._groups
    names = [tpl.skeleton.names[g[0]] for g, _ in groups]
    assert len(groups) >= 4 and len(dense) < tpl.skeleton.n_bones // 3, names
    everything = _bone_groups(reg._Sd, tpl.parents, dense_share=0.0)
    assert len(everything[0]) == tpl.skeleton.n_bones and not everything[1]
    Rw = world_from_relative(tpl.parents, axis_angle_to_matrix(rng.normal(scale=0.3, size=(tpl.skeleton.n_bones, 3))))
    P, M, G = reg.posed(Rw, np.zeros(3))
    m = 3000  # (above _BLOCK_PAIRS: blocks)
    # pairs anywhere, and pairs only where the first limb does not reach (its rotations get no products at all)
    away = np.flatnonzero(~groups[0][1][:n])
    for vi, flags in [(rng.integers(0, n, m), (True, sm is not None, True)),
                      (rng.integers(0, n, m), (False, False, False)),
                      (away[rng.integers(0, len(away), m)], (True, sm is not None, True))]:
        nn = rng.normal(size=(m, 3))
        nn /= np.linalg.norm(nn, axis=1, keepdims=True)
        per_pair = (vi, vi, P[vi], nn, rng.random(m), rng.normal(scale=0.01, size=m))
        A, g = reg._normal_equations(per_pair, M, Rw, reg.scale * G[:, :3, 3], *flags)
        reg._groups = everything
        A0, g0 = reg._normal_equations(per_pair, M, Rw, reg.scale * G[:, :3, 3], *flags)
        reg._groups = blocks
        assert A.shape == A0.shape and np.abs(A0).max() > 0
        np.testing.assert_allclose(A, A0, rtol=0, atol=1e-12 * np.abs(A0).max())
        np.testing.assert_allclose(g, g0, rtol=0, atol=1e-12 * np.abs(g0).max())


def test_a_window_steps_like_the_whole_registration():
    """LBSRegistration.window (a limb's refit): with every vertex within the pair distance of the target points
    kept, the steps are the whole registration's (same pairs, posed points, normal equations), its shape frozen;
    tsel outside keep is refused."""
    import pytest

    from o3dskin.geometry import vertex_normals
    from o3dskin.posing import bone_parts

    tpl, reg, Rw, rng = _setup(True)
    reg.c[:] = rng.normal(scale=0.5, size=reg.c.shape)
    reg.scale = 1.05
    trans = np.array([0.0, 0.05, 0.0])
    P0 = reg.posed(Rw, trans)[0][: reg.ns]
    parts = bone_parts(tpl.skeleton)
    hand = np.flatnonzero(parts == "hand_l")
    tv = np.flatnonzero(np.asarray(tpl.weights[:, hand].sum(1)).ravel() > 0.5)
    wrist = P0[tv].mean(0)
    T = P0[np.linalg.norm(P0 - wrist, axis=1) < 0.12] + rng.normal(scale=0.004, size=(1, 3))
    lam_bones = np.full(tpl.skeleton.n_bones, 1e6)
    lam_bones[hand] = 1.0
    out = []
    for windowed in (False, True):
        if windowed:
            near = np.linalg.norm(P0[:, None, :] - T[None, ::7, :], axis=2).min(1) < 0.2
            r = reg.window(np.flatnonzero(near | np.isin(np.arange(reg.ns), tv)), tv)
            assert r.ns < reg.ns / 4 and np.array_equal(r.rest_joints(), reg.rest_joints())
        else:
            r = reg.copy()
            r.tsel = tv
        r.T, r.Tn = T, vertex_normals(P0, tpl.faces)[np.linalg.norm(P0 - wrist, axis=1) < 0.12]
        from scipy.spatial import cKDTree

        r.tree_T = cKDTree(T)
        R2, t2 = Rw.copy(), trans
        R2[hand] = axis_angle_to_matrix(np.array([0.0, 0.0, 0.3])) @ R2[hand]
        for max_d in (0.03, 0.02):
            R2, t2, rms = r.step(R2, t2, max_d, 0.5, lam_pose=3e-5, lam_bones=lam_bones, lam_trans=1e6)
        out.append((R2, t2, rms))
    (R1, t1, e1), (R2, t2, e2) = out
    assert np.abs(R1[hand] - Rw[hand]).max() > 1e-3  # the hand moved back
    np.testing.assert_allclose(R2, R1, atol=1e-12)
    np.testing.assert_allclose(t2, t1, atol=1e-12)
    assert abs(e1 - e2) < 1e-12
    with pytest.raises(ValueError, match="tsel"):
        reg.window(tv[:10], tv)


def test_pairs_are_the_brute_force_nearest_within_the_distance_and_normal_tests():
    """The closest-point pairs (searches bounded by the pair distance) are, in order, those of an exhaustive
    search: each target point's nearest template vertex, then each sampled template vertex's nearest target
    point, kept where nearer than ``max_dist`` and facing alike. (The searches are asked in the samples' kd-tree
    leaf order, the answers put back in the points' order; a new sample gets its own orders.)"""
    from scipy.spatial.distance import cdist

    tpl = load_template()
    rng = np.random.default_rng(3)
    T = tpl.vertices[rng.choice(tpl.n_vertices, 700, replace=False)] + rng.normal(scale=0.02, size=(700, 3))
    Tn = rng.normal(size=(700, 3))
    Tn /= np.linalg.norm(Tn, axis=1, keepdims=True)
    reg0 = LBSRegistration(tpl.vertices, tpl.faces, tpl.weights, tpl.skeleton, T, Tn, max_points=500, seed=1)
    P, _, _ = reg0.posed(np.tile(np.eye(3), (tpl.skeleton.n_bones, 1, 1)), np.zeros(3))
    Pn = reg0.vertex_normals(P, tpl.faces)
    reg0.pairs(P, Pn, 0.03, 0.2)
    reg1 = reg0.resampled(400, 5)  # (a copy with the first one's orders at hand, and a sample of its own)
    for reg in (reg0, reg1):
        o1, _, o2, _ = reg._query_orders()
        assert len(o1) == len(reg.T) and len(o2) == len(reg.tsel)
        assert not np.array_equal(o1, np.arange(len(o1))) and not np.array_equal(o2, np.arange(len(o2)))
        _check_pairs(reg, P, Pn, cdist)
    assert reg1._query_orders()[0] is not reg0._query_orders()[0]


def _check_pairs(reg, P, Pn, cdist):
    for max_dist, cos_min in ((0.03, 0.2), (0.01, -1.0), (np.inf, -1.0)):
        vi, tp, nn = reg.pairs(P, Pn, max_dist, cos_min)
        D1 = cdist(reg.T, P[: reg.ns])
        i1 = D1.argmin(1)
        ok1 = (D1[np.arange(len(i1)), i1] < max_dist) & (np.sum(Pn[i1] * reg.Tn, 1) > cos_min)
        D2 = cdist(P[reg.tsel], reg.T)
        j2 = D2.argmin(1)
        ok2 = (D2[np.arange(len(j2)), j2] < max_dist) & (np.sum(Pn[reg.tsel] * reg.Tn[j2], 1) > cos_min)
        assert 0 < ok1.sum() and 0 < ok2.sum()
        np.testing.assert_array_equal(vi, np.concatenate([i1[ok1], reg.tsel[ok2]]))
        np.testing.assert_array_equal(tp, np.concatenate([reg.T[ok1], reg.T[j2[ok2]]]))
        np.testing.assert_array_equal(nn, np.concatenate([reg.Tn[ok1], reg.Tn[j2[ok2]]]))


def test_the_steps_solve_is_scipys_cholesky_and_fails_the_same_way():
    """The normal equations' solve: LAPACK's Cholesky routines called directly give SciPy's cho_solve to the
    bit; a matrix that is not positive definite raises LinAlgError (a step then returns an infinite rms), a
    non-finite one ValueError."""
    import pytest
    from scipy.linalg import LinAlgError, cho_factor, cho_solve

    from o3dskin.fitting import _cho_solve

    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 120))
    A, b = X.T @ X + 1e-3 * np.eye(120), rng.normal(size=120)
    np.testing.assert_array_equal(_cho_solve(A, b), cho_solve(cho_factor(A), b))
    with pytest.raises(LinAlgError):
        _cho_solve(-A, b)
    with pytest.raises(ValueError, match="infs or NaNs"):
        _cho_solve(np.where(np.eye(120) > 0, np.nan, A), b)
