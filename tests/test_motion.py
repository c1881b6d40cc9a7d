"""BVH parsing, forward kinematics, retargeting, npz motions and resampling."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from o3dskin.bvh import BVHError, axes_matrix, euler_to_matrix, parse_bvh, read_bvh, write_bvh
from o3dskin.motion import (
    CMU_TO_GAME_ENGINE, Motion, MotionError, available_bone_maps, get_bone_map, load_any_motion, load_motion,
    reorder_motion, resample, resolve_name_map, retarget_bvh, retarget_motion, save_motion,
)
from o3dskin.skeleton import Skeleton, axis_angle_to_matrix, forward_kinematics

DATA = Path(__file__).parent / "data"
PKG_DATA = Path(__file__).resolve().parents[1] / "o3dskin" / "data"
CMU_WALK = PKG_DATA / "cmu_02_01_walk.bvh"
CMU_RUN = DATA / "cmu_02_03_run_60fps.bvh"
DAZ_RUN = DATA / "cmu_daz_02_03_run_60fps.bvh"
FAIR_JUMP = DATA / "fair_jumping_f200-439_60fps.bvh"

TINY = """HIERARCHY
ROOT root
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT a
  {
    OFFSET 0 1 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT b
    {
      OFFSET 0 1 0
      CHANNELS 3 Yrotation Xrotation Zrotation
      End Site
      {
        OFFSET 1 0 0
      }
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.5
0 0 0 0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 0 0 0 0 0 0
0 0 0 0 0 0 90 90 0 0 0 0
"""


def _ang(a, b):
    c = np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


@pytest.fixture(scope="module")
def game_engine():
    template = pytest.importorskip("o3dskin.template")
    return template.load_template(rig="game_engine").skeleton


@pytest.fixture(scope="module")
def cmu_mb():
    template = pytest.importorskip("o3dskin.template")
    return template.load_template(rig="cmu_mb").skeleton


# ----------------------------------------------------------------------------------------------
# parsing and FK
# ----------------------------------------------------------------------------------------------
def test_tiny_bvh_fk_hand_computed():
    b = parse_bvh(TINY, "tiny.bvh")
    assert b.names == ["root", "a", "b"] and b.parents.tolist() == [-1, 0, 1]
    assert b.channels[1] == ("Zrotation", "Xrotation", "Yrotation")
    assert b.n_frames == 3 and b.n_channels == 12 and b.fps == pytest.approx(2.0)
    P = b.joint_positions()
    E = b.end_site_positions()
    # frame 0: zero pose
    np.testing.assert_allclose(P[0], [[0, 0, 0], [0, 1, 0], [0, 2, 0]], atol=1e-12)
    np.testing.assert_allclose(E[0, 2], [1, 2, 0], atol=1e-12)
    # frame 1: root at (1,2,3) turned 90 deg about Z: local +Y -> world -X, +X -> +Y
    np.testing.assert_allclose(P[1], [[1, 2, 3], [0, 2, 3], [-1, 2, 3]], atol=1e-12)
    np.testing.assert_allclose(E[1, 2], [-1, 3, 3], atol=1e-12)
    # frame 2: joint a has Z=90 then X=90 (listed order, intrinsic): R = Rz(90) @ Rx(90)
    # R (0,1,0) = Rz (0,0,1) = (0,0,1); R (1,0,0) = (0,1,0)
    np.testing.assert_allclose(P[2], [[0, 0, 0], [0, 1, 0], [0, 1, 1]], atol=1e-12)
    np.testing.assert_allclose(E[2, 2], [0, 2, 1], atol=1e-12)
    G = b.global_transforms(2)
    assert G.shape == (1, 3, 4, 4)
    np.testing.assert_allclose(G[0, 1, :3, :3], euler_to_matrix([90, 90], "ZX"), atol=1e-12)


def test_euler_orders_compose_in_listed_order():
    Rz = euler_to_matrix([30], "Z")
    Ry = euler_to_matrix([40], "Y")
    Rx = euler_to_matrix([50], "X")
    np.testing.assert_allclose(euler_to_matrix([30, 40, 50], "ZYX"), Rz @ Ry @ Rx, atol=1e-12)
    np.testing.assert_allclose(euler_to_matrix([40, 50, 30], "YXZ"), Ry @ Rx @ Rz, atol=1e-12)
    np.testing.assert_allclose(Rz @ [1, 0, 0], [np.cos(np.pi / 6), np.sin(np.pi / 6), 0], atol=1e-12)


@pytest.mark.parametrize("path,joints,frames,fps", [
    (CMU_WALK, 31, 344, 120.0), (CMU_RUN, 31, 87, 60.0), (DAZ_RUN, 43, 87, 60.0), (FAIR_JUMP, 27, 120, 59.94),
])
def test_shipped_clips_parse(path, joints, frames, fps):
    b = read_bvh(path)
    assert b.n_joints == joints and b.n_frames == frames
    assert b.fps == pytest.approx(fps, rel=1e-3)
    assert b.motion.shape == (frames, sum(len(c) for c in b.channels))
    assert np.all(np.isfinite(b.joint_positions()))


def test_every_bvh_in_tests_data_parses():
    expected = {"cmu_02_03_run_60fps.bvh": 87, "cmu_daz_02_03_run_60fps.bvh": 87,
                "fair_jumping_f200-439_60fps.bvh": 120}
    found = {p.name: read_bvh(p).n_frames for p in DATA.glob("*.bvh")}
    assert found == expected


def test_mixed_rotation_orders_in_daz_clip():
    b = read_bvh(DAZ_RUN)
    orders = {"".join(c[0] for c in ch if c.endswith("rotation")) for ch in b.channels}
    assert {"ZXY", "ZYX"} <= orders


def test_write_bvh_roundtrip(tmp_path):
    b = read_bvh(CMU_RUN)
    out = tmp_path / "copy.bvh"
    write_bvh(out, b, frames=slice(0, 10))
    c = read_bvh(out)
    assert c.names == b.names and c.channels == b.channels and c.n_frames == 10
    np.testing.assert_allclose(c.motion, b.motion[:10], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(c.joint_positions(), b.joint_positions(slice(0, 10)), atol=1e-3)
    assert not list(tmp_path.glob("*.tmp*"))


@pytest.mark.parametrize("mutate,needle", [
    (lambda t: t.replace("0 0 0 0 0 0 90 90 0 0 0 0\n", ""), "truncated"),
    (lambda t: t.replace("1 2 3 90 0 0 0 0 0 0 0 0", "1 2 3 90 0 0 0 0 0 0 0"), "line 25: frame 1 has 11 values"),
    (lambda t: t.replace("1 2 3 90", "1 2 3 nan"), "line 25: non-finite"),
    (lambda t: t.replace("1 2 3 90", "1 2 3 9x0"), "line 25: not a number"),
    (lambda t: t.replace("Yrotation Xrotation Zrotation", "Yrotation Xrotation Wrotation"), "line 13: unknown channel"),
    (lambda t: t.replace("      }\n    }\n  }\n}", "      }\n    }\n  }"), "unbalanced braces"),
    (lambda t: t.replace("  }\n}\nMOTION", "  }\n}\n}\nMOTION"), "unbalanced braces"),
    (lambda t: t.split("MOTION")[0], "no MOTION section"),
    (lambda t: t.replace("Frames: 3", "Frames: 4"), "truncated"),
    (lambda t: t.replace("Frame Time: 0.5", "Frame Time: -1"), "Frame Time"),
    (lambda t: t.replace("OFFSET 0 1 0\n    CHANNELS 3 Z", "OFFSET 0 1\n    CHANNELS 3 Z"), "line 8: OFFSET needs 3 numbers"),
])
def test_malformed_bvh_errors_name_file_and_line(tmp_path, mutate, needle):
    p = tmp_path / "bad.bvh"
    p.write_text(mutate(TINY))
    with pytest.raises(BVHError) as e:
        read_bvh(p)
    msg = str(e.value)
    assert str(p) in msg and needle in msg, msg


def test_missing_file_error(tmp_path):
    with pytest.raises(BVHError, match="cannot read"):
        read_bvh(tmp_path / "nope.bvh")


def _big_bvh(tmp_path, n=6000) -> Path:
    text = CMU_WALK.read_text()
    head, _, rest = text.partition("MOTION")
    data = [ln for ln in rest.strip().split("\n")[2:] if ln.strip()]
    body = "\n".join((data * (n // len(data) + 1))[:n])
    p = tmp_path / "big.bvh"
    p.write_text(head + f"MOTION\nFrames: {n}\nFrame Time: 0.0083333\n{body}\n")
    return p


@pytest.mark.slow
def test_parse_6000_frames(tmp_path):
    p = _big_bvh(tmp_path)
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        b = read_bvh(p)
        best = min(best, time.perf_counter() - t0)
    assert b.n_frames == 6000 and b.n_joints == 31
    print(f"parsed 6000 frames x 96 channels in {best:.3f} s")


# ----------------------------------------------------------------------------------------------
# retargeting
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("path,up,fwd,unit", [
    (CMU_WALK, "y", "z", 0.056), (FAIR_JUMP, "z", "-y", 0.04), (DAZ_RUN, "y", "z", 0.01),
])
def test_self_retarget_reproduces_bvh_positions(path, up, fwd, unit):
    b = read_bvh(path)
    A = axes_matrix(up, fwd)
    sk = b.to_skeleton(unit=unit, axes=A)
    want = b.joint_positions() @ A.T * unit
    m = retarget_bvh(b, sk, rest="zero", root_motion="absolute")
    assert m.meta["name_map"].startswith("identity")
    np.testing.assert_allclose(m.meta["axes"], A, atol=1e-12)           # up axis detected
    assert m.meta["scale"] == pytest.approx(unit)                         # unit from the hip heights
    got = m.forward(sk)[..., :3, 3]
    np.testing.assert_allclose(got, want, atol=1e-9)
    # relative root motion: the same up to one constant offset
    r = retarget_bvh(b, sk, rest="zero")
    d = r.forward(sk)[..., :3, 3] - want
    np.testing.assert_allclose(d, np.broadcast_to(d[:1, :1], d.shape), atol=1e-9)


def test_self_retarget_of_generated_skeleton_with_unit_axes_given(tmp_path):
    b = read_bvh(FAIR_JUMP)
    A = axes_matrix("z", "-y")
    sk = b.to_skeleton(unit=0.01, axes=A)
    m = retarget_bvh(b, sk, rest="zero", root_motion="absolute", up="z", forward="-y", scale=0.01)
    np.testing.assert_allclose(m.forward(sk)[..., :3, 3], b.joint_positions() @ A.T * 0.01, atol=1e-9)


LIMBS_CMU_GE = [  # target bone, its end (bone head or "tail"), clip joint, clip end (joint or "end")
    ("thigh_l", "calf_l", "LeftUpLeg", "LeftLeg"), ("calf_l", "foot_l", "LeftLeg", "LeftFoot"),
    ("foot_l", "ball_l", "LeftFoot", "LeftToeBase"), ("ball_l", "tail", "LeftToeBase", "end"),
    ("thigh_r", "calf_r", "RightUpLeg", "RightLeg"), ("calf_r", "foot_r", "RightLeg", "RightFoot"),
    ("clavicle_l", "upperarm_l", "LeftShoulder", "LeftArm"), ("upperarm_l", "lowerarm_l", "LeftArm", "LeftForeArm"),
    ("lowerarm_l", "hand_l", "LeftForeArm", "LeftHand"), ("upperarm_r", "lowerarm_r", "RightArm", "RightForeArm"),
    ("lowerarm_r", "hand_r", "RightForeArm", "RightHand"),
]


def test_cmu_walk_onto_game_engine(game_engine):
    sk = game_engine
    b = read_bvh(CMU_WALK)
    m = retarget_bvh(b, sk)
    assert m.meta["name_map"].startswith("cmu_to_game_engine") and m.meta["reference"] == "frame 0"
    assert m.bone_names == sk.names and m.n_frames == 344 and m.fps == pytest.approx(120.0, rel=1e-4)
    assert 0.04 < m.meta["scale"] < 0.07                                  # ~ CMU unit x leg ratio
    G = m.forward(sk)
    H = G[..., :3, 3]
    T = np.einsum("fbij,bj->fbi", G[..., :3, :3], sk.tails - sk.heads) + H
    feet = [sk.index(n) for n in ("foot_l", "ball_l", "foot_r", "ball_r")]
    low = np.minimum(H[:, feet, 1].min(1), T[:, feet, 1].min(1))          # lowest foot point per frame
    assert abs(low.min()) < 0.06 and abs(np.median(low)) < 0.03             # frame 0: CMU's T-pose dips ~5 cm
    pelvis = sk.index("pelvis")
    assert H[-1, pelvis, 2] - H[0, pelvis, 2] > 2.0                       # walks ~3 m forward (+Z)
    assert abs(H[-1, pelvis, 0] - H[0, pelvis, 0]) < 0.3
    head = sk.index("head")
    assert np.all(H[:, head, 1] > H[:, pelvis, 1] + 0.4)                  # upright
    # bone directions of the mapped limb bones follow the clip's
    A = np.array(m.meta["axes"])
    P = b.joint_positions() @ A.T
    E = b.end_site_positions() @ A.T
    for tb, te, cj, ce in LIMBS_CMU_GE:
        q = sk.index(tb)
        td = (T[:, q] if te == "tail" else H[:, sk.index(te)]) - H[:, q]
        j = b.index(cj)
        cd = (E[:, j] if ce == "end" else P[:, b.index(ce)]) - P[:, j]
        assert _ang(td, cd).max() < 2.0, tb
    # left is +X, the character faces +Z
    assert np.all(H[:, sk.index("thigh_l"), 0] > H[:, sk.index("thigh_r"), 0] - 0.05)


def test_cmu_onto_cmu_mb_uses_the_cmu_map(cmu_mb):
    b = read_bvh(CMU_RUN)
    m = retarget_bvh(b, cmu_mb)
    assert m.meta["name_map"].startswith("cmu_to_cmu_mb") and m.meta["reference"] == "frame 0"
    assert m.meta["mapped"]["LeftHandFinger1"] == "LeftHandIndex1"


def test_daz_and_cmu_versions_of_one_take_agree(game_engine):
    sk = game_engine
    a = retarget_bvh(read_bvh(CMU_RUN), sk)
    d = retarget_bvh(read_bvh(DAZ_RUN), sk)
    assert d.meta["name_map"].startswith("daz_to_game_engine")
    Ga, Gd = a.forward(sk), d.forward(sk)
    q = sk.index("pelvis")
    rel = np.einsum("fji,fjk->fik", Ga[:, q, :3, :3], Gd[:, q, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert ang.max() < 1.0                                                # same hip rotation, both skeletons
    for n in ("calf_l", "calf_r"):                                        # shins within a few degrees
        c = sk.index(n)
        f = sk.index(n.replace("calf", "foot"))
        assert np.median(_ang(Ga[:, f, :3, 3] - Ga[:, c, :3, 3], Gd[:, f, :3, 3] - Gd[:, c, :3, 3])) < 8.0
    # both run forward on the floor
    for G in (Ga, Gd):
        assert G[-1, q, 2, 3] - G[0, q, 2, 3] > 2.0
        low = G[:, [sk.index(n) for n in ("foot_l", "ball_l", "foot_r", "ball_r")], 1, 3].min(1)
        assert abs(np.percentile(low, 10)) < 0.03 and np.median(low) < 0.06


def test_fair_zup_clip_is_stood_up(game_engine):
    sk = game_engine
    m = retarget_bvh(read_bvh(FAIR_JUMP), sk)
    assert m.meta["name_map"].startswith("fair_to_game_engine")
    np.testing.assert_allclose(m.meta["axes"], axes_matrix("z", "-y"), atol=1e-12)
    H = m.forward(sk)[..., :3, 3]
    assert np.all(H[:, sk.index("head"), 1] > H[:, sk.index("pelvis"), 1])
    feet = [sk.index(n) for n in ("ball_l", "ball_r", "foot_l", "foot_r")]
    assert abs(np.percentile(H[:, feet, 1].min(1), 5)) < 0.05
    # forcing the wrong up axis is honoured
    bad = retarget_bvh(read_bvh(FAIR_JUMP), sk, up="y")
    assert not np.allclose(bad.meta["axes"], m.meta["axes"])


def test_rest_modes(game_engine):
    b = read_bvh(CMU_RUN)
    t = retarget_bvh(b, game_engine, rest="tpose")
    f = retarget_bvh(b, game_engine, rest="first-frame")
    z = retarget_bvh(b, game_engine, rest="zero")
    assert t.meta["reference"] == f.meta["reference"] == "frame 0" and z.meta["reference"] == "zero pose"
    np.testing.assert_allclose(t.poses, f.poses)
    # at the reference (T-pose) frame the target's arms are horizontal
    G = t.forward(game_engine)
    ua, la = game_engine.index("upperarm_l"), game_engine.index("lowerarm_l")
    d = G[0, la, :3, 3] - G[0, ua, :3, 3]
    assert abs(np.degrees(np.arcsin(d[1] / np.linalg.norm(d)))) < 10.0
    with pytest.raises(MotionError, match="rest must be"):
        retarget_bvh(b, game_engine, rest="apose")
    with pytest.raises(MotionError, match="rest=1000"):
        retarget_bvh(b, game_engine, rest=1000)
    with pytest.raises(MotionError, match="align must be"):
        retarget_bvh(b, game_engine, align="some")
    a = retarget_bvh(b, game_engine, align="all")                          # trunk aligned too: runs
    assert a.poses.shape == t.poses.shape and not np.allclose(a.poses, t.poses)


def test_name_maps():
    assert {"cmu_to_cmu_mb", "cmu_to_game_engine", "daz_to_game_engine", "fair_to_game_engine"} <= set(
        available_bone_maps())
    assert CMU_TO_GAME_ENGINE["LeftToeBase"] == "ball_l"
    for name in available_bone_maps():
        m = get_bone_map(name)
        assert len(set(m.values())) == len(m), name                        # one driver per bone
    with pytest.raises(MotionError, match="unknown bone map"):
        get_bone_map("nope")


def test_user_name_map_errors_list_unknown_names(tmp_path, game_engine):
    b = read_bvh(CMU_RUN)
    with pytest.raises(MotionError) as e:
        retarget_bvh(b, game_engine, {"Hips": "pelvis", "LeftUpLeg": "thigh_left", "Tail": "spine_01"})
    assert "thigh_left" in str(e.value) and "Tail" in str(e.value)
    with pytest.raises(MotionError, match="driven by both"):
        resolve_name_map({"Hips": "pelvis", "LowerBack": "pelvis"}, b.names, game_engine.names)
    p = tmp_path / "map.json"
    p.write_text(json.dumps({"Hips": "pelvis", "LeftUpLeg": "thigh_l", "LeftLeg": "calf_l", "Spine": None}))
    m = retarget_bvh(b, game_engine, str(p))
    assert m.meta["mapped"] == {"pelvis": "Hips", "thigh_l": "LeftUpLeg", "calf_l": "LeftLeg"}
    p.write_text("{not json")
    with pytest.raises(MotionError, match="not valid JSON"):
        retarget_bvh(b, game_engine, p)
    with pytest.raises(MotionError, match="neither a built-in map"):
        retarget_bvh(b, game_engine, "no_such_map")


def test_guess_fails_without_overlap():
    b = parse_bvh(TINY, "tiny.bvh")
    sk = Skeleton(["x", "y"], [-1, 0], [[0, 0, 0], [0, 1, 0]], [[0, 1, 0], [0, 2, 0]])
    with pytest.raises(MotionError, match="cannot guess a bone map"):
        retarget_bvh(b, sk)


def test_retarget_motion_between_skeletons(game_engine, cmu_mb):
    m = retarget_bvh(read_bvh(CMU_RUN), cmu_mb)
    ident = {n: n for n in cmu_mb.names}
    back = retarget_motion(m, cmu_mb, cmu_mb, ident, rest="zero", root_motion="absolute", scale=1.0)
    np.testing.assert_allclose(back.forward(cmu_mb)[..., :3, 3], m.forward(cmu_mb)[..., :3, 3], atol=1e-9)


# ----------------------------------------------------------------------------------------------
# npz, resampling, dispatch
# ----------------------------------------------------------------------------------------------
def _toy_motion(F=5, fps=30.0):
    rng = np.random.default_rng(0)
    return Motion(rng.normal(scale=0.3, size=(F, 3, 3)), rng.normal(size=(F, 3)), fps, ["a", "b", "c"])


def _toy_skeleton(names=("a", "b", "c")):
    return Skeleton(list(names), [-1, 0, 1], [[0, 0, 0], [0, 1, 0], [0, 2, 0]], [[0, 1, 0], [0, 2, 0], [0, 3, 0]])


def test_npz_roundtrip_and_reorder(tmp_path):
    m = _toy_motion()
    p = tmp_path / "m.npz"
    save_motion(p, m)
    assert not list(tmp_path.glob("*.tmp*"))
    with np.load(p) as z:
        assert {"poses", "trans", "bone_names", "fps"} <= set(z.files)
        assert z["poses"].shape == (5, 3, 3)
    r = load_motion(p)
    np.testing.assert_allclose(r.poses, m.poses)
    np.testing.assert_allclose(r.trans, m.trans)
    assert r.bone_names == m.bone_names and r.fps == 30.0
    # reorder onto a skeleton listing the bones differently (and with one extra bone)
    sk = Skeleton(["a", "c", "b", "d"], [-1, 0, 0, 0], np.zeros((4, 3)), np.tile([0, 1.0, 0], (4, 1)))
    o = load_motion(p, sk)
    assert o.bone_names == ["a", "c", "b", "d"]
    np.testing.assert_allclose(o.poses[:, 1], m.poses[:, 2])
    np.testing.assert_allclose(o.poses[:, 3], 0.0)


def test_npz_errors(tmp_path):
    p = tmp_path / "x.npz"
    np.savez(p, poses=np.zeros((4, 2, 3)), trans=np.zeros((4, 3)), bone_names=np.array(["a", "zz"]), fps=30.0)
    with pytest.raises(MotionError, match="zz"):
        load_motion(p, _toy_skeleton())
    np.savez(p, poses=np.zeros((4, 2, 3)), trans=np.zeros((3, 3)), bone_names=np.array(["a", "b"]), fps=30.0)
    with pytest.raises(MotionError, match="trans has shape"):
        load_motion(p)
    np.savez(p, poses=np.zeros((4, 7)), trans=np.zeros((4, 3)), bone_names=np.array(["a", "b"]), fps=30.0)
    with pytest.raises(MotionError, match="poses has shape"):
        load_motion(p)
    np.savez(p, trans=np.zeros((4, 3)))
    with pytest.raises(MotionError, match="missing key 'poses'"):
        load_motion(p)
    with pytest.raises(MotionError, match="no such file"):
        load_motion(tmp_path / "none.npz")
    # AMASS-like: flat poses, mocap_framerate, no names -> the skeleton's order
    np.savez(p, poses=np.zeros((4, 9)), trans=np.zeros((4, 3)), mocap_framerate=120.0)
    m = load_motion(p, _toy_skeleton())
    assert m.poses.shape == (4, 3, 3) and m.fps == 120.0
    with pytest.raises(MotionError, match="bone_names"):
        load_motion(p)
    with pytest.raises(MotionError, match=r"expected shape \(F, B, 3\)"):
        Motion(np.zeros((4, 3)), np.zeros((4, 3)), 30, ["a"])


def test_resample_slerp_and_linear():
    y90 = np.array([0, np.pi / 2, 0])
    m = Motion(np.stack([np.zeros((1, 3)), y90[None]]), np.array([[0, 0, 0], [1, 2, 3.0]]), 10.0, ["a"])
    r = resample(m, 20.0)
    assert r.n_frames == 3 and r.fps == 20.0
    np.testing.assert_allclose(r.poses[1, 0], [0, np.pi / 4, 0], atol=1e-12)
    np.testing.assert_allclose(r.trans[1], [0.5, 1, 1.5])
    np.testing.assert_allclose(r.poses[2], m.poses[1], atol=1e-12)
    # downsampling a real clip keeps the frames on the grid
    b = retarget_bvh(read_bvh(CMU_RUN), _cmu_self_skeleton(), rest="zero")
    d = resample(b, b.fps / 4)
    assert d.n_frames == (b.n_frames - 1) // 4 + 1
    np.testing.assert_allclose(axis_angle_to_matrix(d.poses), axis_angle_to_matrix(b.poses[::4]), atol=1e-9)
    np.testing.assert_allclose(d.trans, b.trans[::4], atol=1e-12)
    with pytest.raises(MotionError):
        resample(b, 0)


def _cmu_self_skeleton():
    return read_bvh(CMU_RUN).to_skeleton(unit=0.056)


def test_load_any_motion(tmp_path, game_engine):
    m = load_any_motion(CMU_RUN, game_engine)
    assert m.bone_names == game_engine.names
    p = tmp_path / "m.npz"
    save_motion(p, m)
    n = load_any_motion(p, game_engine)
    np.testing.assert_allclose(n.poses, m.poses)
    with pytest.raises(MotionError, match="unsupported"):
        load_any_motion(tmp_path / "m.fbx", game_engine)
    with pytest.raises(MotionError, match="needs a target skeleton"):
        load_any_motion(CMU_RUN)


def test_load_any_motion_glb_hook():
    glb = DATA / "RiggedFigure.glb"
    if not glb.exists():
        pytest.skip("no glTF test character")
    pytest.importorskip("o3dskin.gltf")
    m = load_any_motion(glb)
    assert m.n_frames > 1 and m.poses.shape[1] == m.n_bones


def test_motion_fk_matches_skeleton_fk():
    m = _toy_motion()
    sk = _toy_skeleton()
    G = m.forward(sk)
    G2 = forward_kinematics(sk.parents, sk.heads, m.poses, m.trans)[0]
    np.testing.assert_allclose(G, G2)
    assert reorder_motion(m, sk) is m


def test_shipped_walk_cycle(game_engine):
    sk = game_engine
    m = load_motion(PKG_DATA / "walk_cycle.npz", sk)
    assert m.n_frames == 41 and m.fps == 24.0 and m.meta["licence"] == "CC0 1.0"
    G = m.forward(sk)
    H = G[..., :3, 3]
    pelvis = sk.index("pelvis")
    assert 0.6 < H[-1, pelvis, 2] - H[0, pelvis, 2] < 1.0                 # one stride cycle forward
    assert abs(H[-1, pelvis, 1] - H[0, pelvis, 1]) < 0.01                 # loops vertically
    feet = [sk.index(n) for n in ("foot_l", "ball_l", "foot_r", "ball_r")]
    low = H[:, feet, 1].min(1)
    assert np.all(np.abs(low) < 0.05)
    ahead = H[:, sk.index("foot_l"), 2] - H[:, sk.index("foot_r"), 2]      # the legs alternate
    assert ahead.max() > 0.2 and ahead.min() < -0.2
    assert np.all(H[:, sk.index("head"), 1] > 1.4)
