"""Skeleton transfer: the joint regressor, functional / p2p transfer, the inside check (issue 5)."""
import numpy as np
import pytest

from o3dskin.correspondence import Correspondence
from o3dskin.skeleton import forward_kinematics
from o3dskin.skeleton_transfer import (SkeletonTransferError, coverage, inside_target, joint_regressor,
                                       skinned_bones, surface_markers, transfer_skeleton)

from _gt import gt_corr


def test_regressor_reproduces_template_and_is_cached(tpl):
    R, info = joint_regressor(tpl, return_info=True)
    assert R.shape == (tpl.skeleton.n_bones, tpl.n_vertices)
    assert np.allclose(np.asarray(R.sum(axis=1)).ravel(), 1.0, atol=1e-9)
    assert np.abs(R @ tpl.vertices - tpl.joints).max() < 1e-9
    assert joint_regressor(tpl) is R                      # cached on the template
    assert info.lbs_exact[skinned_bones(tpl)].all()       # every skinned joint is exact under LBS
    assert info.norm.max() < 3.5                          # no noise amplification beyond a few times a point's


def test_regressor_is_exact_under_lbs(tpl, gen):
    R = joint_regressor(tpl)
    rng = np.random.default_rng(3)
    from o3dskin.posing import PoseSampler

    poses = PoseSampler(tpl.skeleton).sample(rng, "action")
    trans = np.array([0.3, 0.1, -0.2])
    G, _ = forward_kinematics(tpl.parents, tpl.joints, poses, trans)
    posed = tpl.pose(poses, trans).astype(np.float64)
    err = np.linalg.norm(R @ posed - G[:, :3, 3], axis=1)[skinned_bones(tpl)]
    assert err.max() < 1e-5   # float32 posing round-off only


def test_shape_aware_regressor_follows_other_bodies(tpl):
    R = joint_regressor(tpl)
    R0 = joint_regressor(tpl, shape_examples=None)
    from o3dskin.template import MakeHumanModel

    body = MakeHumanModel().template(weight=0.9, height=0.9, proportions=0.2, gender=1.0)
    sk = skinned_bones(tpl)
    e = np.linalg.norm(R @ body.vertices - body.joints, axis=1)[sk]
    e0 = np.linalg.norm(R0 @ body.vertices - body.joints, axis=1)[sk]
    assert e.max() < 0.5 * e0.max() and e.max() < 0.02


@pytest.mark.parametrize("method", ["functional", "p2p"])
def test_posed_template_copy_joints_exact(tpl, gen, method):
    c = gen.case(1, kind="same", shape={})                # the template itself, posed, turned and moved
    J = transfer_skeleton(tpl, c.points, gt_corr(c), method=method, faces=c.faces)
    sk = skinned_bones(tpl)
    err = np.linalg.norm(J - c.joints, axis=1)[sk]
    assert err.max() < 1e-3                               # < 1 mm


def test_shape_input_and_info(tpl, gen):
    from o3dskin.geometry import as_shape

    c = gen.case(2, kind="same", shape={})
    J, info = transfer_skeleton(tpl, as_shape(c.points, c.faces), gt_corr(c), return_info=True)
    assert J.shape == (tpl.skeleton.n_bones, 3) and np.all(np.isfinite(J))
    assert info["method"] == "functional" and info["moved_inside"] == []


def test_hole_does_not_pull_joints_outside(tpl, gen):
    """A scan with a large hole over the left knee: joints stay inside the true body and near their place."""
    c = gen.case(0, kind="cloud", shape={}, style="apose", noise=0.002, holes=0, n_points=25000)
    q = tpl.skeleton.index("calf_l")
    centre = c.points[np.argmin(np.linalg.norm(c.points - c.joints[q], axis=1))]
    keep = np.linalg.norm(c.points - centre, axis=1) > 0.08
    P = c.points[keep]
    cor = Correspondence(C=None, p2p=None, template_tri=c.template_tri[keep], template_bary=c.template_bary[keep],
                         confidence=np.ones(len(P)), pose=None, trans=None, template_points=c.template_points[keep])
    assert coverage(tpl, cor.template_points).min() < 0.01          # the hole is seen as uncovered
    J = transfer_skeleton(tpl, P, cor)
    posed_mesh = tpl.pose(c.poses, c.trans).astype(np.float64)     # the true, closed surface
    sk = skinned_bones(tpl)
    inside = inside_target(posed_mesh, J, faces=tpl.faces)
    assert inside[sk].all()
    assert np.linalg.norm(J[q] - c.joints[q]) < 0.01
    # the p2p baseline through the holed map drifts along the leg (that is what fill_holes repairs)
    Jp = transfer_skeleton(tpl, P, cor, method="p2p")
    Jf = transfer_skeleton(tpl, P, cor, method="p2p", fill_holes=True)
    assert np.linalg.norm(Jf[q] - c.joints[q]) < np.linalg.norm(Jp[q] - c.joints[q])


def test_inside_target_point_cloud_with_hole():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(6000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    keep = d[:, 2] < 0.9                                   # a hole around the +z pole
    P, N = 0.1 * d[keep], d[keep]
    q = np.array([[0, 0, 0], [0, 0, 0.08], [0, 0, 0.14], [0.13, 0, 0]])
    assert inside_target(P, q, normals=N).tolist() == [True, True, False, False]
    # normals are estimated (and oriented outward) when not given
    assert inside_target(P, q).tolist() == [True, True, False, False]


def test_keep_inside_moves_an_outside_joint_back(tpl, gen):
    from o3dskin.skeleton_transfer import _keep_inside

    c = gen.case(0, kind="cloud", shape={}, style="apose", noise=0.0, holes=0, n_points=25000)
    R, info = joint_regressor(tpl, return_info=True)
    q = tpl.skeleton.index("lowerarm_l")
    J = c.joints.copy()
    nearest = c.points[np.argmin(np.linalg.norm(c.points - J[q], axis=1))]
    J[q] = nearest + 2.0 * (nearest - c.joints[q])         # pushed out through the surface
    J2, moved = _keep_inside(tpl, c.points, None, None, J, R, info, skinned_bones(tpl), c.template_points)
    assert "lowerarm_l" in moved
    posed_mesh = tpl.pose(c.poses, c.trans).astype(np.float64)
    assert inside_target(posed_mesh, J2[q], faces=tpl.faces)[0]
    assert np.linalg.norm(J2[q] - c.joints[q]) < 0.03   # the cross-section centre, not the exact joint


def test_surface_markers(tpl, gen):
    c = gen.case(3, kind="cloud", shape={}, holes=2)
    mk = surface_markers(tpl, c.points, gt_corr(c))
    assert mk.n_markers > 40
    s = np.bincount(mk.marker, weights=mk.share, minlength=mk.n_markers)
    assert np.allclose(s, 1.0)
    assert np.all(np.isfinite(mk.rest)) and np.all(np.isfinite(mk.target))


def test_bad_inputs(tpl, gen):
    c = gen.case(2, kind="same", shape={})
    cor = gt_corr(c)
    with pytest.raises(SkeletonTransferError, match=r"\(n, 3\)"):
        transfer_skeleton(tpl, c.points[:, :2], cor)
    bad = c.points.copy()
    bad[5, 1] = np.nan
    with pytest.raises(SkeletonTransferError, match="NaN"):
        transfer_skeleton(tpl, bad, cor)
    with pytest.raises(SkeletonTransferError, match="method"):
        transfer_skeleton(tpl, c.points, cor, method="magic")
    with pytest.raises(SkeletonTransferError, match="template_points"):
        transfer_skeleton(tpl, c.points[:100], cor)
    with pytest.raises(SkeletonTransferError, match="faces"):
        transfer_skeleton(tpl, c.points, cor, faces=c.faces + len(c.points))
    with pytest.raises(SkeletonTransferError, match="Template"):
        transfer_skeleton("not a template", c.points, cor)
    with pytest.raises(SkeletonTransferError, match="threshold"):
        joint_regressor(tpl, threshold=1.5)
    assert issubclass(SkeletonTransferError, ValueError)


def test_coverage_of_a_low_polygon_mesh(tpl):
    # a 600-triangle copy of the body: vertices far apart on the torso, yet no hole anywhere
    import open3d as o3d

    from o3dskin.synth import closest_on_mesh

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(tpl.vertices), o3d.utility.Vector3iVector(tpl.faces))
    low = m.simplify_quadric_decimation(600)
    V, F = np.asarray(low.vertices), np.asarray(low.triangles)
    tp = closest_on_mesh(tpl.vertices, tpl.faces, V)[0]
    assert np.mean(coverage(tpl, tp, faces=F) < 0.5) < 0.02
    # a hole stays a hole: the triangles around a removed patch do not span it
    hole = np.linalg.norm(V - V[np.argmax(V[:, 1])], axis=1) < 0.2  # the top of the head
    keep = ~np.any(hole[F], axis=1)
    cov = coverage(tpl, tp[~hole], faces=np.cumsum(~hole)[F[keep]] - 1)
    top = np.linalg.norm(tpl.vertices - V[np.argmax(V[:, 1])], axis=1) < 0.05
    assert np.mean(cov[top] < 0.5) > 0.5
