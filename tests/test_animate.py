"""Playback on rigged targets, rig files, glTF export and previews (o3dskin.animate)."""
from __future__ import annotations

import numpy as np
import pytest

from o3dskin import animate as A
from o3dskin.motion import Motion, MotionError, retarget_bvh
from o3dskin.rig import RiggedTarget
from o3dskin.skeleton import Skeleton
from o3dskin.template import DATA_DIR, load_template

from _gt import gt_rig

CLIP = DATA_DIR / "cmu_02_01_walk.bvh"


@pytest.fixture(scope="module")
def walk(tpl):
    return retarget_bvh(CLIP, tpl.skeleton).subset(slice(1, 41))


@pytest.fixture(scope="module")
def cloud():
    return gt_rig(0, 0, "cloud", n_points=3000, noise=0.0, holes=0)


@pytest.fixture(scope="module")
def mesh():
    return gt_rig(0, 2, "same")


def _lbs_reference(rig, poses, trans):
    """Plain float64 LBS on the rig's rest skeleton (o3dskin.lbs)."""
    from o3dskin.lbs import lbs
    from o3dskin.skeleton import forward_kinematics

    _, Atr = forward_kinematics(rig.parents, rig.rest_joints, poses, trans)
    return np.stack([lbs(rig.rest_points, rig.weights, Atr[f]) for f in range(len(poses))])


# ------------------------------------------------------------------------------------------------ leg length
def test_leg_length_of_the_template_rigs():
    for r in ("game_engine", "cmu_mb", "mixamo"):
        L = A.leg_length(load_template(rig=r))
        assert 0.85 < L < 0.92, (r, L)  # pelvis / Hips height above the soles


def test_leg_length_scales_with_the_skeleton(tpl):
    sk = tpl.skeleton
    big = Skeleton(sk.names, sk.parents, sk.heads * 1.25, sk.tails * 1.25, sk.frames)
    assert A.leg_length(big) == pytest.approx(1.25 * A.leg_length(sk), rel=1e-9)


def test_leg_length_without_legs_falls_back_to_height():
    heads = np.array([[0, 0, 0], [0, 1.0, 0], [0, 1.5, 0.0]])
    sk = Skeleton(["a", "b", "c"], np.array([-1, 0, 1]), heads, heads + [0, 0.2, 0])
    assert A.leg_length(sk) == pytest.approx(1.7)


def test_template_for_and_root_scale(cloud, tpl):
    rig, case = cloud
    assert A.template_for(rig).name == "makehuman/game_engine"
    body = rig.skeleton
    assert A.root_scale(rig) == pytest.approx(A.leg_length(body) / A.leg_length(tpl))
    # no label: found by the bone names
    anon = RiggedTarget(**{**_fields(rig), "template": ""})
    assert A.template_for(anon).name == "makehuman/game_engine"
    # unknown bone names, no label: no template, no scaling
    sk = rig.skeleton
    odd = Skeleton([f"b{i}" for i in range(sk.n_bones)], sk.parents, sk.heads, sk.tails, sk.frames)
    other = RiggedTarget(**{**_fields(rig), "bone_names": odd.names, "template": ""})
    assert A.template_for(other) is None and A.root_scale(other) == 1.0


def _fields(rig):
    return dict(points=rig.points, faces=rig.faces, weights=rig.weights, bone_names=rig.bone_names,
                parents=rig.parents, joints=rig.joints, rest_points=rig.rest_points, rest_joints=rig.rest_joints,
                pose=rig.pose, trans=rig.trans, template_points=rig.template_points, confidence=rig.confidence,
                rest_tails=rig.rest_tails, rest_frames=rig.rest_frames, template=rig.template)


# ------------------------------------------------------------------------------------------------ playback
def test_play_matches_plain_lbs_with_scaled_root(cloud, walk):
    rig, _ = cloud
    P = A.play(rig, walk)
    assert P.shape == (walk.n_frames, rig.n_points, 3) and P.dtype == np.float32
    s = A.root_scale(rig)
    ref = _lbs_reference(rig, walk.poses[:5], walk.trans[:5] * s)
    assert np.abs(P[:5] - ref).max() < 1e-5
    # without scaling, the clip's translation as is
    P1 = A.play(rig, walk, scale_root=False, frames="0:5")
    assert np.abs(P1 - _lbs_reference(rig, walk.poses[:5], walk.trans[:5])).max() < 1e-5


def test_play_reproduces_rest_and_input_pose(cloud):
    rig, case = cloud
    B = len(rig.bone_names)
    rest = Motion(np.zeros((1, B, 3)), np.zeros((1, 3)), 30, rig.bone_names)
    assert np.abs(A.play(rig, rest)[0] - rig.rest_points).max() < 1e-6
    inp = Motion(rig.pose[None], rig.trans[None], 30, rig.bone_names)
    assert np.abs(A.play(rig, inp, scale_root=False)[0] - case.points).max() < 1e-5


def test_root_moves_by_the_scaled_clip_and_feet_stay_near_the_floor(cloud, walk):
    rig, _ = cloud
    s = A.root_scale(rig)
    m = A.prepare_motion(rig, walk)
    assert m.meta["root_scale"] == pytest.approx(s)
    J = rig.posed_joints(m.poses, m.trans)
    pelvis = rig.bone_names.index("pelvis")
    Jt = load_template().skeleton
    from o3dskin.skeleton import forward_kinematics

    G, _ = forward_kinematics(Jt.parents, Jt.heads, walk.poses, walk.trans)
    step_rig = J[-1, pelvis, [0, 2]] - J[0, pelvis, [0, 2]]
    step_tpl = G[-1, pelvis, [0, 2], 3] - G[0, pelvis, [0, 2], 3]
    assert np.allclose(step_rig, s * step_tpl, atol=1e-6)
    P = A.play(rig, walk)
    assert np.median(P[..., 1].min(axis=1)) > -0.05  # on the floor (y = 0), not floating nor sunk
    assert np.median(P[..., 1].min(axis=1)) < 0.05


def test_iter_play_equals_play(cloud, walk):
    rig, _ = cloud
    P = A.play(rig, walk)
    chunks = list(A.iter_play(rig, walk, chunk=7))
    assert [s for s, _ in chunks] == list(range(0, walk.n_frames, 7))
    assert np.array_equal(np.concatenate([c for _, c in chunks]), P)


def test_play_progress_and_fps_frames(cloud, walk):
    rig, _ = cloud
    calls = []
    P = A.play(rig, walk, fps=60, frames="2:12:2", progress=lambda d, t: calls.append((d, t)))
    assert len(P) == 5 and calls[-1] == (5, 5)


def test_prepare_motion_rejects_unknown_bones(cloud, walk):
    rig, _ = cloud
    bad = Motion(walk.poses[:, :3], walk.trans, walk.fps, ["pelvis", "nope_l", "nope_r"])
    with pytest.raises(MotionError, match="nope_l"):
        A.play(rig, bad)
    with pytest.raises(TypeError):
        A.play(rig, "walk.bvh")


def test_parse_frames():
    assert list(A.parse_frames("2:5", 10)) == [2, 3, 4]
    assert list(A.parse_frames("7", 10)) == [7]
    assert list(A.parse_frames(":3", 10)) == [0, 1, 2]
    assert list(A.parse_frames("::4", 10)) == [0, 4, 8]
    assert list(A.parse_frames(slice(8, None), 10)) == [8, 9]
    for bad in ("a:b", "1:2:3:4", "", "20", "5:5", "1:5:0"):
        with pytest.raises(ValueError, match="frames"):
            A.parse_frames(bad, 10)


# ------------------------------------------------------------------------------------------------ files
def test_rig_npz_round_trip_through_load_rig(tmp_path, cloud):
    rig, _ = cloud
    p = rig.save(tmp_path / "r.npz")
    r = A.load_rig(p)
    assert np.allclose(r.rest_points, rig.rest_points) and r.bone_names == rig.bone_names
    assert A.template_for(r).name == "makehuman/game_engine"


def test_export_glb_round_trip_and_animation(tmp_path, mesh, walk):
    from o3dskin.lbs import prune_weights
    from o3dskin.motion import load_any_motion

    rig, _ = mesh
    path = A.export_glb(rig, tmp_path / "walk.glb", walk, fps=walk.fps)
    r = A.load_rig(path)
    assert r.is_mesh and np.array_equal(r.faces, rig.faces)
    assert np.abs(r.rest_points - rig.rest_points).max() < 1e-6
    assert np.abs(r.rest_joints - rig.rest_joints).max() < 1e-6
    assert r.bone_names == rig.bone_names and np.array_equal(r.parents, rig.parents)
    assert np.abs(r.weights.toarray() - prune_weights(rig.weights, 4).toarray()).max() < 1e-6
    assert np.allclose(r.pose, 0) and np.allclose(r.trans, 0)
    assert r.info["animations"]
    # the animation read back plays the same points (4 influences on both sides)
    m = load_any_motion(path, r.skeleton)
    assert m.n_frames == len(range(0, walk.n_frames, 4)) and m.fps == 30
    pruned = RiggedTarget(**{**_fields(rig), "weights": prune_weights(rig.weights, 4)})
    Pa = A.play(pruned, walk.subset(slice(0, None, 4)))  # glTF read back at 30 fps, clip at 120 fps
    Pb = A.play(r, m, scale_root=False)
    n = min(len(Pa), len(Pb))
    assert np.abs(Pa[:n] - Pb[:n]).max() < 1e-4


def test_export_glb_point_cloud_without_motion(tmp_path, cloud):
    rig, _ = cloud
    r = A.load_rig(A.export_glb(rig, tmp_path / "c.glb"))
    assert not r.is_mesh and r.n_points == rig.n_points and r.info["animations"] == []
    with pytest.raises(ValueError, match=".glb"):
        A.export_glb(rig, tmp_path / "c.gltf")


def test_load_rig_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        A.load_rig(tmp_path / "none.npz")
    (tmp_path / "x.ply").write_text("ply")
    with pytest.raises(ValueError, match="unsupported rig"):
        A.load_rig(tmp_path / "x.ply")
    (tmp_path / "bad.glb").write_bytes(b"glTF\x02\x00\x00\x00garbage")
    with pytest.raises(ValueError, match="bad.glb"):
        A.load_rig(tmp_path / "bad.glb")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="not an o3dskin rig"):
        A.load_rig(tmp_path / "other.npz")


def test_load_rig_reads_a_foreign_character():
    from pathlib import Path

    r = A.load_rig(Path(__file__).parent / "data" / "CesiumMan.glb")
    assert r.is_mesh and r.n_points > 1000 and len(r.bone_names) > 10
    assert A.template_for(r) is None


def test_write_animation_npz_glb(tmp_path, mesh, walk):
    rig, _ = mesh
    p = A.write_animation(rig, walk, tmp_path / "w.npz", frames="0:6")
    with np.load(p) as d:
        assert d["points"].shape == (6, rig.n_points, 3) and d["faces"].shape == rig.faces.shape
        assert float(d["fps"]) == walk.fps
        assert np.abs(d["points"] - A.play(rig, walk, frames="0:6")).max() == 0
    g = A.write_animation(rig, walk, tmp_path / "w.glb", fps=30)
    assert A.load_rig(g).info["animations"]
    with pytest.raises(ValueError, match="unsupported output"):
        A.write_animation(rig, walk, tmp_path / "w.obj")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["w.glb", "w.npz"]


def test_save_points_atomic_and_checked(tmp_path):
    with pytest.raises(ValueError, match=r"\(F, n, 3\)"):
        A.save_points(tmp_path / "p.npz", np.zeros((4, 3)))
    with pytest.raises(ValueError, match="does not exist"):
        A.save_points(tmp_path / "no" / "p.npz", np.zeros((1, 4, 3)))
    assert list(tmp_path.iterdir()) == []


def test_write_animation_gif_and_png(tmp_path, mesh, walk):
    from PIL import Image

    rig, _ = mesh
    gif = A.write_animation(rig, walk, tmp_path / "w.gif", size=(96, 128), frames="0:4", fps=30)
    im = Image.open(gif)
    assert im.size == (96, 128) and im.n_frames >= 2
    png = A.write_animation(rig, walk, tmp_path / "w.png", size=(96, 128), skeleton=True)
    a = np.asarray(Image.open(png).convert("RGB"))
    assert a.shape == (128, 96, 3) and a.std() > 10  # not blank


def test_render_uses_one_camera(cloud, walk):
    rig, _ = cloud
    imgs = A.render(rig, walk, size=(64, 80), frames="0:3", chunk=2)
    assert imgs.shape == (3, 80, 64, 3) and imgs.std() > 5
