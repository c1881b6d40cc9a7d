"""Rest-pose recovery: analytic Jacobian, the three modes, twist, exact un-posing (issue 5)."""
import numpy as np
import pytest

from o3dskin.lbs import lbs
from o3dskin.restpose import (MODES, Markers, RestPoseError, fk_residuals, recover_rest_pose,
                              rest_joints_from_pose, rest_skeleton, twist_angles, unpose)
from o3dskin.skeleton import axis_angle_to_matrix, forward_kinematics
from o3dskin.skeleton_transfer import skinned_bones, surface_markers, transfer_skeleton

from _gt import gt_corr


def _fd(res, x, eps=1e-6):
    return np.stack([(res(x + e) - res(x - e)) / (2 * eps) for e in np.eye(len(x)) * eps], 1)


@pytest.mark.parametrize("lam,with_markers", [(0.0, False), (1e-3, False), (1e-4, True)])
def test_jacobian_matches_finite_differences(tpl, gen, lam, with_markers):
    c = gen.case(1, kind="same", shape={})
    mk = surface_markers(tpl, c.points, gt_corr(c)) if with_markers else None
    res, jac = fk_residuals(tpl, c.joints, lam, markers=mk)
    rng = np.random.default_rng(0)
    x = np.concatenate([c.poses.ravel() + rng.normal(0, 0.2, c.poses.size), c.trans + 0.05])
    J = jac(x)
    Jn = _fd(res, x)
    assert J.shape == Jn.shape
    assert np.abs(J - Jn).max() < 1e-6 * max(1.0, np.abs(Jn).max())


def test_posed_template_copy_recovers_pose(tpl, gen):
    """Rig a posed, turned, moved copy of the template with the ground-truth map: joints and rest points < 1 mm."""
    c = gen.case(1, kind="same", shape={})
    cor = gt_corr(c)
    J = transfer_skeleton(tpl, c.points, cor, faces=c.faces)
    sk = skinned_bones(tpl)
    assert np.linalg.norm(J - c.joints, axis=1)[sk].max() < 1e-3
    pose, trans, info = recover_rest_pose(tpl, J, markers=surface_markers(tpl, c.points, cor))
    assert info["max_mm"] < 1.0
    rest, rest_joints = unpose(c.points, c.weights, tpl, pose, trans, joints=info["joints"])
    err = np.linalg.norm(rest - c.rest_points, axis=1)
    assert err.max() < 1e-3
    assert np.linalg.norm(rest_joints - c.rest_joints, axis=1)[sk].max() < 1e-3
    # the posed joints of every skinned bone are the input's
    G, _ = forward_kinematics(tpl.parents, rest_joints, pose, trans)
    assert np.linalg.norm(G[:, :3, 3] - c.joints, axis=1)[sk].max() < 1e-3


def test_rig_of_posed_template_copy_recovers_pose(tpl, gen):
    """rig() end to end (automatic correspondence: the copy shares the template's triangulation) on a posed,
    turned, moved copy of the template: joints and rest points < 1 mm (measured 0.00 and 0.32 mm)."""
    from o3dskin.geometry import as_shape
    from o3dskin.rig import rig

    c = gen.case(1, kind="same", shape={})
    r = rig(as_shape(c.points, c.faces), tpl)
    sk = skinned_bones(tpl)
    assert np.linalg.norm(r.joints - c.joints, axis=1)[sk].max() < 1e-3
    assert np.linalg.norm(r.rest_points - c.rest_points, axis=1).max() < 1e-3
    assert np.linalg.norm(r.rest_joints - c.rest_joints, axis=1)[sk].max() < 1e-3


def test_unpose_round_trip_on_target_skeleton(tpl, gen):
    """Re-posing the rest points with (pose, trans) on the target's own skeleton gives the input back."""
    c = gen.case(4, kind="cloud")                        # another body shape, noisy scan
    cor = gt_corr(c)
    J = transfer_skeleton(tpl, c.points, cor)
    pose, trans, info = recover_rest_pose(tpl, J, markers=surface_markers(tpl, c.points, cor))
    rest, rj = unpose(c.points, c.weights, tpl, pose, trans, joints=info["joints"])
    G, A = forward_kinematics(tpl.parents, rj, pose, trans)
    assert np.abs(G[:, :3, 3] - info["joints"]).max() < 1e-9
    assert np.abs(lbs(rest, c.weights, A) - c.points).max() < 1e-6
    # bone lengths are the target's (as transferred), not the template's
    L = np.linalg.norm(rj[1:] - rj[tpl.parents[1:]], axis=1)
    Lt = np.linalg.norm(info["joints"][1:] - info["joints"][tpl.parents[1:]], axis=1)
    assert np.allclose(L, Lt)
    sk = rest_skeleton(tpl, rj)
    assert np.allclose(sk.heads, rj) and np.all(np.isfinite(sk.frames))


def test_modes_run_and_schedule_has_least_twist(tpl, gen):
    c = gen.case(1, kind="cloud")
    cor = gt_corr(c)
    J = transfer_skeleton(tpl, c.points, cor)
    mk = surface_markers(tpl, c.points, cor)
    twist = {}
    for mode in MODES:
        pose, trans, info = recover_rest_pose(tpl, J, mode=mode, markers=mk)
        assert pose.shape == (tpl.skeleton.n_bones, 3) and trans.shape == (3,)
        assert info["max_mm"] < 40.0
        twist[mode] = info["mean_twist_deg"]
    assert twist["schedule"] < twist["fixed-lambda"] < twist["no-reg"]
    # the seed's set-up (stage 1 only, joints only): without the penalty the solver keeps tens of degrees of twist
    seed = {m: recover_rest_pose(tpl, J, mode=m, init="kabsch")[2]["mean_twist_deg"] for m in MODES}
    assert seed["schedule"] <= seed["fixed-lambda"] < seed["no-reg"] and seed["no-reg"] > 10.0


@pytest.mark.parametrize("mode,init", [("schedule", None), ("fixed-lambda", "kabsch")])
def test_normal_equation_solver_matches_scipy_dogbox(tpl, gen, mode, init):
    """The default penalised solver (dogbox's steps, Gauss-Newton by Cholesky) takes SciPy's path: the same
    function evaluations per round and the same pose to 1e-7 rad, from a start far from the answer too."""
    c = gen.case(1, kind="cloud")
    cor = gt_corr(c)
    J = transfer_skeleton(tpl, c.points, cor)
    mk = surface_markers(tpl, c.points, cor)
    out = {sv: recover_rest_pose(tpl, J, mode=mode, init=init, markers=mk, solver=sv) for sv in ("normal", "scipy")}
    (p1, t1, i1), (p2, t2, i2) = out["normal"], out["scipy"]
    assert [r["nfev"] for r in i1["rounds"]] == [r["nfev"] for r in i2["rounds"]]
    assert [r["accepted"] for r in i1["rounds"]] == [r["accepted"] for r in i2["rounds"]]
    assert np.abs(p1 - p2).max() < 1e-7 and np.abs(t1 - t2).max() < 1e-9
    assert abs(i1["mean_twist_deg"] - i2["mean_twist_deg"]) < 1e-5
    with pytest.raises(RestPoseError, match="solver"):
        recover_rest_pose(tpl, J, solver="svd")


def test_forward_kinematics_by_levels_matches_bone_by_bone(tpl):
    """Forward kinematics solves every bone of one depth at once: the same transforms as the chain product."""
    s = tpl.skeleton
    rng = np.random.default_rng(3)
    pose, t = rng.normal(0, 0.4, (2, s.n_bones, 3)), rng.normal(0, 0.1, (2, 3))
    G, A = forward_kinematics(s.parents, s.heads, pose, t)
    R = axis_angle_to_matrix(pose)
    for b in range(2):
        Gq = np.zeros((s.n_bones, 4, 4))
        for q in range(s.n_bones):
            L = np.eye(4)
            L[:3, :3] = R[b, q]
            L[:3, 3] = s.heads[q] - R[b, q] @ s.heads[q] + (t[b] if q == 0 else 0.0)
            Gq[q] = L if q == 0 else Gq[s.parents[q]] @ L
        Gq[:, :3, 3] += np.einsum("qij,qj->qi", Gq[:, :3, :3], s.heads)
        assert np.abs(G[b] - Gq).max() < 1e-12
        assert np.abs(A[b, :, :, 3] - (G[b, :, :3, 3] - np.einsum("qij,qj->qi", G[b, :, :3, :3], s.heads))).max() < 1e-12


def test_twist_angles(tpl):
    s = tpl.skeleton
    q = s.index("lowerarm_l")
    axis = s.tails[q] - s.heads[q]
    axis /= np.linalg.norm(axis)
    perp = np.cross(axis, [0.0, 0.0, 1.0])
    perp /= np.linalg.norm(perp)
    pose = np.zeros((s.n_bones, 3))
    pose[q] = 0.7 * axis                                  # a pure twist
    assert twist_angles(tpl, pose)[q] == pytest.approx(0.7)
    pose[q] = 0.7 * perp                                  # a pure swing
    assert abs(twist_angles(tpl, pose)[q]) < 1e-9
    R = axis_angle_to_matrix(0.4 * perp) @ axis_angle_to_matrix(-0.3 * axis)   # swing after twist
    pose[q] = 0.0
    tw = twist_angles(tpl, np.where(np.arange(s.n_bones)[:, None, None] == q, R, np.eye(3)))
    assert tw[q] == pytest.approx(-0.3)


def test_rest_joints_from_pose_inverts_fk(tpl):
    rng = np.random.default_rng(2)
    s = tpl.skeleton
    pose = rng.normal(0, 0.4, (s.n_bones, 3))
    trans = rng.normal(0, 0.5, 3)
    G, _ = forward_kinematics(s.parents, s.heads, pose, trans)
    assert np.abs(rest_joints_from_pose(s.parents, G[:, :3, 3], pose, trans) - s.heads).max() < 1e-12


def test_bad_inputs(tpl, gen):
    B = tpl.skeleton.n_bones
    J = tpl.joints.copy()
    with pytest.raises(RestPoseError, match="shape"):
        recover_rest_pose(tpl, J[:10])
    bad = J.copy()
    bad[3, 0] = np.nan
    with pytest.raises(RestPoseError, match="NaN"):
        recover_rest_pose(tpl, bad)
    with pytest.raises(RestPoseError, match="mode"):
        recover_rest_pose(tpl, J, mode="fast")
    with pytest.raises(RestPoseError, match="init"):
        recover_rest_pose(tpl, J, init="zero")
    with pytest.raises(RestPoseError, match="init pose"):
        recover_rest_pose(tpl, J, init=(np.zeros((B, 2)), np.zeros(3)))
    with pytest.raises(RestPoseError, match="markers"):
        recover_rest_pose(tpl, J, markers="none")
    with pytest.raises(RestPoseError, match="Template or Skeleton"):
        recover_rest_pose(np.zeros(3), J)
    c = gen.case(2, kind="same", shape={})
    pose = np.zeros((B, 3))
    with pytest.raises(RestPoseError, match="points"):
        unpose(c.points[:, :2], c.weights, tpl, pose, np.zeros(3))
    with pytest.raises(RestPoseError, match="rows"):
        unpose(c.points[:50], c.weights, tpl, pose, np.zeros(3))
    with pytest.raises(RestPoseError, match="pose"):
        unpose(c.points, c.weights, tpl, pose[:5], np.zeros(3))
    m = Markers(np.array([0]), np.array([B + 3]), np.array([1.0]), np.zeros((1, 3)), np.zeros((1, 3)), np.ones(1))
    with pytest.raises(RestPoseError, match="bones"):
        recover_rest_pose(tpl, J, markers=m)
    assert issubclass(RestPoseError, ValueError)
    # identity: the template's own joints give the zero pose back
    pose, trans, info = recover_rest_pose(tpl, J)
    assert info["max_mm"] < 1e-3
    rest, _ = unpose(tpl.vertices, tpl.weights, tpl, pose, trans, joints=info["joints"])
    assert np.abs(rest - tpl.vertices).max() < 1e-6


def test_rig_default_joints(tpl, gen):
    """rig()'s default skeleton ('auto'): the ring regressor through a map known vertex for vertex, the
    registration's joints through an estimated one; an unknown method is named."""
    import dataclasses

    from o3dskin.correspondence import correspond
    from o3dskin.geometry import as_shape, clean
    from o3dskin.rig import skeleton_joints

    c = gen.case(3, kind="same")
    sh = clean(as_shape(c.points, c.faces))
    cor = correspond(tpl, sh)
    assert np.allclose(skeleton_joints(tpl, sh, cor), transfer_skeleton(tpl, sh, cor, method="functional"))
    estimated = dataclasses.replace(cor, info={})  # the same map as if estimated
    assert np.allclose(skeleton_joints(tpl, sh, estimated), cor.registered_joints)
    with pytest.raises(ValueError, match="unknown skeleton method 'ring'"):
        skeleton_joints(tpl, sh, cor, "ring")
