"""Rigged glTF export/import: round trips, the glTF skinning spec, Khronos validator, Blender import."""
from __future__ import annotations

import functools
import json
import os
import shutil
import struct
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from o3dskin.gltf import GltfRig, matrix_to_quat, quat_to_matrix, read_rigged_glb, write_rigged_glb
from o3dskin.skeleton import Skeleton, axis_angle_to_matrix, default_frames, forward_kinematics

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"
SHARED = Path(os.environ.get("O3DSKIN_SHARED_DATA", ROOT.parent / "shared" / "data")) / "characters"
VALIDATOR = ROOT / "tools" / "gltf-validator"
BLENDER_PY = ROOT / ".venv-blender" / "bin" / "python"
IN_CI = os.environ.get("CI", "").lower() == "true"


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def chain_rig(n_ring: int = 16, n_h: int = 31):
    """A 3-bone vertical chain inside a cylinder of radius 0.2 and height 3, rolled bone frames."""
    ang = np.linspace(0, 2 * np.pi, n_ring, endpoint=False)
    y = np.linspace(0, 3, n_h)
    V = np.stack(np.broadcast_arrays(0.2 * np.cos(ang)[None], y[:, None], 0.2 * np.sin(ang)[None]), -1)
    V = V.reshape(-1, 3)
    i = np.arange(n_h - 1)[:, None] * n_ring
    j = np.arange(n_ring)[None]
    a, b, c, d = i + j, i + (j + 1) % n_ring, i + n_ring + j, i + n_ring + (j + 1) % n_ring
    F = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    heads = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0.0]])
    tails = np.array([[0, 1, 0], [0, 2, 0], [0, 3, 0.0]])
    frames = default_frames(heads, tails) @ axis_angle_to_matrix(np.array([[0, 0.3, 0], [0, -0.7, 0], [0, 1.2, 0]]))
    sk = Skeleton(["hip", "mid", "top"], [-1, 0, 1], heads, tails, frames)
    yy = V[:, 1]
    W = np.stack([np.clip(1.5 - yy, 0, 1), np.clip(1 - np.abs(yy - 1.5), 0, 1), np.clip(yy - 1.5, 0, 1)], 1)
    W /= W.sum(1, keepdims=True)
    return V, F, sk, sp.csr_matrix(W)


def chain_anim(F: int = 12, seed: int = 1):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(F, 3, 3)) * 0.5, rng.normal(size=(F, 3)) * 0.1


def lbs(V, W, skeleton, pose, trans):
    _, A = forward_kinematics(skeleton.parents, skeleton.heads, pose, trans)
    M = (W @ A.reshape(len(A), 12)).reshape(-1, 3, 4)
    return np.einsum("nij,nj->ni", M, np.c_[V, np.ones(len(V))])


def split_glb(path: Path) -> tuple[dict, bytes]:
    """(JSON dict, BIN chunk) of a .glb (a fresh dict each call: callers may edit it)."""
    js, binary = _split_cached(str(path), Path(path).stat().st_mtime_ns)
    return json.loads(js), binary


@functools.lru_cache(maxsize=8)
def _split_cached(path: str, _mtime: int) -> tuple[bytes, bytes]:
    raw = Path(path).read_bytes()
    jl = struct.unpack_from("<I", raw, 12)[0]
    js = raw[20:20 + jl]
    off = 20 + jl
    bl = struct.unpack_from("<I", raw, off)[0]
    return js, raw[off + 8: off + 8 + bl]


def join_glb(path: Path, js: dict, binary: bytes) -> None:
    j = json.dumps(js).encode()
    j += b" " * (-len(j) % 4)
    binary += b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(j) + 8 + len(binary)
    Path(path).write_bytes(struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(j), 0x4E4F534A)
                           + j + struct.pack("<II", len(binary), 0x004E4942) + binary)


# --- an independent glTF-spec skinning reference (no o3dskin code) -----------------------------
_CT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_NC = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _acc(js, binary, i, norm=True):
    a = js["accessors"][i]
    bv = js["bufferViews"][a["bufferView"]]
    dt = np.dtype(_CT[a["componentType"]])
    nc = _NC[a["type"]]
    stride = bv.get("byteStride", dt.itemsize * nc)
    start = bv.get("byteOffset", 0) + a.get("byteOffset", 0)
    esize = dt.itemsize * nc
    raw = np.frombuffer(binary, np.uint8, (a["count"] - 1) * stride + esize, start)
    x = np.lib.stride_tricks.as_strided(raw, (a["count"], esize), (stride, 1)).copy().view(dt)
    if a["componentType"] == 5126:
        x = x.astype(np.float64)
    elif norm and a.get("normalized"):
        x = x / np.iinfo(dt).max
    return x


def _qmat(q):
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _interp(kt, kv, t, rot):
    if t <= kt[0]:
        return kv[0]
    if t >= kt[-1]:
        return kv[-1]
    k = int(np.searchsorted(kt, t, side="right") - 1)
    u = (t - kt[k]) / (kt[k + 1] - kt[k])
    a, b = kv[k], kv[k + 1]
    if not rot:
        return (1 - u) * a + u * b
    if a @ b < 0:
        b = -b
    th = np.arccos(min(1.0, a @ b))
    if th < 1e-9:
        return a
    return (np.sin((1 - u) * th) * a + np.sin(u * th) * b) / np.sin(th)


def spec_skinning(path: Path, anim_index: int, t: float, keep_channel=lambda node, path: True):
    """sum_k w_k * jointWorld_k(t) * IBM_k * v for every skinned primitive (weights normalised)."""
    js, binary = split_glb(path)
    nodes = js["nodes"]
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
    trs = []
    for n in nodes:
        trs.append([np.array(n.get("translation", [0, 0, 0.0])), np.array(n.get("rotation", [0, 0, 0, 1.0])),
                    np.array(n.get("scale", [1, 1, 1.0]))])
    anim = js["animations"][anim_index]
    for c in anim["channels"]:
        node, p = c["target"]["node"], c["target"]["path"]
        if p not in ("translation", "rotation", "scale") or not keep_channel(node, p):
            continue
        s = anim["samplers"][c["sampler"]]
        assert s.get("interpolation", "LINEAR") == "LINEAR"
        trs[node][("translation", "rotation", "scale").index(p)] = _interp(
            _acc(js, binary, s["input"])[:, 0], _acc(js, binary, s["output"]), t, p == "rotation")

    def local(i):
        if "matrix" in nodes[i]:
            return np.array(nodes[i]["matrix"], float).reshape(4, 4).T
        T, R, S = trs[i]
        M = np.eye(4)
        M[:3, :3] = _qmat(R) * S
        M[:3, 3] = T
        return M

    memo = {}

    def world(i):
        if i not in memo:
            memo[i] = local(i) if i not in parent else world(parent[i]) @ local(i)
        return memo[i]

    out = []
    for n in nodes:
        if "mesh" in n and "skin" in n:
            skin = js["skins"][n["skin"]]
            ibm = _acc(js, binary, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
            JM = np.stack([world(j) for j in skin["joints"]]) @ ibm
            for prim in js["meshes"][n["mesh"]]["primitives"]:
                at = prim["attributes"]
                P = _acc(js, binary, at["POSITION"])
                J = _acc(js, binary, at["JOINTS_0"], norm=False).astype(int)
                W = _acc(js, binary, at["WEIGHTS_0"])
                W = W / W.sum(1, keepdims=True)
                M = (W[:, :, None, None] * JM[J]).sum(1)
                out.append(np.einsum("nij,nj->ni", M, np.c_[P, np.ones(len(P))])[:, :3])
    return np.concatenate(out)


def first_key_time(path: Path, anim_index: int) -> float:
    js, binary = split_glb(path)
    a = js["animations"][anim_index]
    return min(js["accessors"][a["samplers"][c["sampler"]]["input"]]["min"][0] for c in a["channels"])


def assert_same_rotations(P1, P2, tol):
    R1, R2 = axis_angle_to_matrix(P1), axis_angle_to_matrix(P2)
    assert np.abs(R1 - R2).max() < tol


# ----------------------------------------------------------------------------------------------
# quaternions
# ----------------------------------------------------------------------------------------------
def test_quaternion_conversion_round_trip():
    rng = np.random.default_rng(0)
    aa = rng.normal(size=(500, 3))
    aa[:50] *= np.pi / np.linalg.norm(aa[:50], axis=1, keepdims=True)  # 180 degrees
    aa[50:60] = 0.0
    R = axis_angle_to_matrix(aa)
    q = matrix_to_quat(R)
    assert np.allclose(np.linalg.norm(q, axis=1), 1)
    assert np.abs(quat_to_matrix(q) - R).max() < 1e-12
    assert np.allclose(matrix_to_quat(np.eye(3)), [0, 0, 0, 1])


# ----------------------------------------------------------------------------------------------
# writer: structure and round trip
# ----------------------------------------------------------------------------------------------
def test_written_structure(tmp_path):
    V, F, sk, W = chain_rig()
    P, T = chain_anim()
    f = tmp_path / "chain.glb"
    write_rigged_glb(f, V, F, sk, W, poses=P, trans=T, fps=24, name="chain")
    js, binary = split_glb(f)
    names = [n.get("name") for n in js["nodes"]]
    assert names[0] == "Armature" and names[1:4] == sk.names
    mesh_node = names.index("chain")
    assert set(js["scenes"][0]["nodes"]) == {0, mesh_node}  # mesh node at the root (glTF ignores its TRS)
    skin = js["skins"][0]
    assert skin["joints"] == [1, 2, 3]
    ibm = _acc(js, binary, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    M = np.zeros((3, 4, 4))
    M[:, :3, :3], M[:, :3, 3], M[:, 3, 3] = sk.frames, sk.heads, 1
    assert np.abs(ibm @ M - np.eye(4)).max() < 1e-6
    prim = js["meshes"][0]["primitives"][0]
    assert prim["mode"] == 4 and "NORMAL" in prim["attributes"]
    jacc = js["accessors"][prim["attributes"]["JOINTS_0"]]
    assert jacc["componentType"] == 5121  # B <= 255 -> UNSIGNED_BYTE
    Wv = _acc(js, binary, prim["attributes"]["WEIGHTS_0"]).astype(np.float32)
    Jv = _acc(js, binary, prim["attributes"]["JOINTS_0"], norm=False)
    assert np.abs(Wv.astype(np.float64).sum(1) - 1).max() < 2e-7
    assert np.all(Jv[Wv == 0] == 0)
    pos = js["accessors"][prim["attributes"]["POSITION"]]
    assert np.allclose(pos["min"], V.min(0)) and np.allclose(pos["max"], V.max(0))
    anim = js["animations"][0]
    assert len(anim["channels"]) == 4  # 3 rotations + root translation
    t_acc = js["accessors"][anim["samplers"][0]["input"]]
    assert t_acc["min"] == [0.0] and abs(t_acc["max"][0] - 11 / 24) < 1e-6
    assert not list(tmp_path.glob(".*.tmp"))  # no temp file left


def test_round_trip_mesh_with_animation(tmp_path):
    V, F, sk, W = chain_rig()
    P, T = chain_anim()
    f = tmp_path / "chain.glb"
    write_rigged_glb(f, V, F, sk, W, poses=P, trans=T, fps=30)
    rig = read_rigged_glb(f, fps=30)
    assert isinstance(rig, GltfRig)
    assert np.abs(rig.vertices - V).max() < 1e-6
    assert np.array_equal(rig.faces, F)
    assert np.abs(rig.weights.toarray() - W.toarray()).max() < 1e-6
    s = rig.skeleton
    assert s.names == sk.names and np.array_equal(s.parents, sk.parents)
    assert np.abs(s.heads - sk.heads).max() < 1e-6
    assert np.abs(s.tails - sk.tails).max() < 1e-6
    assert np.abs(s.frames - sk.frames).max() < 1e-6
    poses, trans, fps = rig.animations["o3dskin"]
    assert fps == 30 and poses.shape == (12, 3, 3)
    assert_same_rotations(poses, P, 1e-5)
    assert np.abs(trans - T).max() < 1e-5
    for k in (0, 5, 11):
        assert np.abs(lbs(rig.vertices, rig.weights, s, poses[k], trans[k]) - lbs(V, W, sk, P[k], T[k])).max() < 1e-5
    # the same motion written as rotation matrices
    write_rigged_glb(f, V, F, sk, W, poses=axis_angle_to_matrix(P), trans=T)
    assert_same_rotations(read_rigged_glb(f).animations["o3dskin"][0], P, 1e-5)
    # 3 frames of a 3-bone rig: (3, 3, 3) is axis-angle (by rank), not one frame of matrices
    write_rigged_glb(f, V, F, sk, W, poses=P[:3], trans=T[:3])
    assert_same_rotations(read_rigged_glb(f).animations["o3dskin"][0], P[:3], 1e-5)


def test_round_trip_point_cloud_with_colors(tmp_path):
    V, _, sk, W = chain_rig()
    C = np.clip(V * 0.3 + 0.5, 0, 1)
    f = tmp_path / "points.glb"
    write_rigged_glb(f, V, None, sk, W, colors=C)
    js, _ = split_glb(f)
    prim = js["meshes"][0]["primitives"][0]
    assert prim["mode"] == 0 and "indices" not in prim and "NORMAL" not in prim["attributes"]
    rig = read_rigged_glb(f)
    assert rig.faces.shape == (0, 3)
    assert np.abs(rig.vertices - V).max() < 1e-6
    assert np.abs(rig.colors - C).max() < 1e-6
    assert rig.animations == {}
    write_rigged_glb(f, V, np.zeros((0, 3), int), sk, W)  # empty faces -> points too
    assert split_glb(f)[0]["meshes"][0]["primitives"][0]["mode"] == 0


def test_top_four_influences_dense_and_sparse(tmp_path):
    rng = np.random.default_rng(3)
    B, n = 7, 50
    heads = np.c_[np.zeros(B), np.arange(B, dtype=float), np.zeros(B)]
    sk = Skeleton([f"b{i}" for i in range(B)], np.arange(-1, B - 1), heads, heads + [0, 1, 0])
    V = rng.normal(size=(n, 3))
    W = rng.random((n, B))
    W[W < 0.3] = 0
    W[:, 0] += 0.01
    keep = np.argsort(-W, axis=1)[:, :4]
    expect = np.zeros_like(W)
    np.put_along_axis(expect, keep, np.take_along_axis(W, keep, 1), 1)
    expect /= expect.sum(1, keepdims=True)
    for weights in (W, sp.csr_matrix(W)):
        write_rigged_glb(tmp_path / "w.glb", V, None, sk, weights)
        got = read_rigged_glb(tmp_path / "w.glb").weights.toarray()
        assert np.abs(got - expect).max() < 1e-6
    write_rigged_glb(tmp_path / "w.glb", V, None, sk, W, max_influences=2)
    got = read_rigged_glb(tmp_path / "w.glb").weights
    assert np.diff(got.indptr).max() <= 2


def test_many_bones_use_unsigned_short_joints(tmp_path):
    B = 300
    heads = np.c_[np.zeros(B), np.linspace(0, 3, B), np.zeros(B)]
    sk = Skeleton([f"b{i}" for i in range(B)], np.arange(-1, B - 1), heads, heads + [0, 0.01, 0])
    V = heads + [0.1, 0, 0]
    W = sp.identity(B, format="csr")
    f = tmp_path / "long.glb"
    write_rigged_glb(f, V, None, sk, W)
    js, _ = split_glb(f)
    assert js["accessors"][js["meshes"][0]["primitives"][0]["attributes"]["JOINTS_0"]]["componentType"] == 5123
    assert np.array_equal(read_rigged_glb(f).weights.toarray(), np.eye(B))


def test_writer_rejects_bad_input_and_leaves_no_file(tmp_path):
    V, F, sk, W = chain_rig()
    f = tmp_path / "bad.glb"
    cases = [
        (dict(vertices=V[:, :2]), "vertices"),
        (dict(faces=F + len(V)), "faces"),
        (dict(weights=W[:10]), "weights"),
        (dict(weights=-W.toarray()), "negative"),
        (dict(weights=sp.csr_matrix(W.shape)), "no positive"),
        (dict(poses=np.zeros((4, 2, 3))), "poses"),
        (dict(poses=np.zeros((4, 3, 3)), trans=np.zeros((5, 3))), "trans"),
        (dict(colors=np.ones((len(V), 2))), "colors"),
        (dict(max_influences=5), "max_influences"),
        (dict(fps=0), "fps"),
    ]
    for kw, word in cases:
        args = dict(vertices=V, faces=F, skeleton=sk, weights=W)
        args.update(kw)
        with pytest.raises(ValueError, match=word):
            write_rigged_glb(f, **args)
        assert not f.exists()
    with pytest.raises(ValueError, match="does not exist"):
        write_rigged_glb(tmp_path / "nope" / "x.glb", V, F, sk, W)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("path", ["missing", "empty", "garbage", "truncated", "no_skin", "bad_json"])
def test_reader_errors_name_the_file(tmp_path, path):
    V, F, sk, W = chain_rig()
    good = tmp_path / "good.glb"
    write_rigged_glb(good, V, F, sk, W, poses=chain_anim()[0])
    f = tmp_path / f"{path}.glb"
    raw = good.read_bytes()
    if path == "empty":
        f.write_bytes(b"")
    elif path == "garbage":
        f.write_bytes(os.urandom(300))
    elif path == "truncated":
        f.write_bytes(raw[: len(raw) // 2])
    elif path == "no_skin":
        js, binary = split_glb(good)
        del js["skins"]
        for n in js["nodes"]:
            n.pop("skin", None)
        join_glb(f, js, binary)
    elif path == "bad_json":
        js, binary = split_glb(good)
        js["accessors"][0]["bufferView"] = 999
        join_glb(f, js, binary)
    with pytest.raises(ValueError, match=f"{path}.glb") as e:
        read_rigged_glb(f)
    if path == "no_skin":
        assert "skin" in str(e.value)
    if path == "truncated":
        assert "truncated" in str(e.value)


def test_read_gltf_json_with_embedded_and_external_buffers(tmp_path):
    import base64
    V, F, sk, W = chain_rig()
    P, T = chain_anim()
    write_rigged_glb(tmp_path / "a.glb", V, F, sk, W, poses=P, trans=T)
    ref = read_rigged_glb(tmp_path / "a.glb")
    js, binary = split_glb(tmp_path / "a.glb")
    js["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(binary).decode()
    (tmp_path / "embedded.gltf").write_text(json.dumps(js))
    js["buffers"][0]["uri"] = "my%20data.bin"
    (tmp_path / "my data.bin").write_bytes(binary)
    (tmp_path / "external.gltf").write_text(json.dumps(js))
    for name in ("embedded.gltf", "external.gltf"):
        rig = read_rigged_glb(tmp_path / name)
        assert np.array_equal(rig.vertices, ref.vertices) and np.array_equal(rig.faces, ref.faces)
        assert np.array_equal(rig.animations["o3dskin"][0], ref.animations["o3dskin"][0])
    (tmp_path / "my data.bin").unlink()
    with pytest.raises(ValueError, match="external.gltf.*my data.bin"):
        read_rigged_glb(tmp_path / "external.gltf")
    js["extensionsRequired"] = ["KHR_draco_mesh_compression"]
    (tmp_path / "draco.gltf").write_text(json.dumps(js))
    with pytest.raises(ValueError, match="draco.gltf.*not supported"):
        read_rigged_glb(tmp_path / "draco.gltf")


def test_export_speed_60k_vertices_53_bones_300_frames(tmp_path):
    rng = np.random.default_rng(0)
    B, n, nf = 53, 60000, 300
    parents = np.r_[-1, [rng.integers(0, q) for q in range(1, B)]]
    heads = rng.normal(size=(B, 3))
    sk = Skeleton([f"b{i}" for i in range(B)], parents, heads, heads + rng.normal(size=(B, 3)) * 0.1)
    V = rng.normal(size=(n, 3))
    F = rng.integers(0, n, size=(2 * n, 3))
    W = sp.csr_matrix((rng.random(6 * n), (np.repeat(np.arange(n), 6), rng.integers(0, B, 6 * n))), shape=(n, B))
    P, T = rng.normal(size=(nf, B, 3)) * 0.3, rng.normal(size=(nf, 3))
    best = np.inf
    for _ in range(2):
        t0 = time.perf_counter()
        write_rigged_glb(tmp_path / "big.glb", V, F, sk, W, poses=P, trans=T)
        best = min(best, time.perf_counter() - t0)
    print(f"export 60k vertices x 53 bones x 300 frames: {best:.3f} s")
    poses, trans, _ = read_rigged_glb(tmp_path / "big.glb").animations["o3dskin"]
    assert_same_rotations(poses[::37], P[::37], 1e-5)


# ----------------------------------------------------------------------------------------------
# reader on real characters
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name,n,m,B,height", [("RiggedFigure.glb", 370, 256, 19, 1.45),
                                               ("CesiumMan.glb", 3273, 4672, 19, 1.51)])
def test_read_khronos_characters(name, n, m, B, height):
    rig = read_rigged_glb(DATA / name)
    assert rig.vertices.shape == (n, 3) and rig.faces.shape == (m, 3) and rig.skeleton.n_bones == B
    lo, hi = rig.vertices.min(0), rig.vertices.max(0)
    assert abs(lo[1]) < 0.01 and abs(hi[1] - height) < 0.02  # Y up (CesiumMan's Z-up root converted)
    assert np.allclose(np.asarray(rig.weights.sum(1)).ravel(), 1)  # the files' sums are not all 1
    assert all(nm.startswith("joint_") for nm in rig.skeleton.names)  # unnamed joint nodes
    assert np.allclose(rig.skeleton.frames @ np.swapaxes(rig.skeleton.frames, 1, 2), np.eye(3), atol=1e-9)
    assert len(rig.animations) == 1 and len(rig.node_names) == 22


@pytest.mark.parametrize("name", ["RiggedFigure.glb", "CesiumMan.glb"])
def test_character_round_trip(tmp_path, name):
    rig = read_rigged_glb(DATA / name)
    (poses, trans, fps), = rig.animations.values()
    f = tmp_path / name
    write_rigged_glb(f, rig.vertices, rig.faces, rig.skeleton, rig.weights, poses=poses, trans=trans, fps=fps)
    back = read_rigged_glb(f)
    assert np.abs(back.vertices - rig.vertices).max() < 1e-5
    assert np.array_equal(back.faces, rig.faces)
    assert np.abs((back.weights - rig.weights).toarray()).max() < 1e-6
    assert back.skeleton.names == rig.skeleton.names
    assert np.array_equal(back.skeleton.parents, rig.skeleton.parents)
    assert np.abs(back.skeleton.heads - rig.skeleton.heads).max() < 1e-5
    assert np.abs(back.skeleton.tails - rig.skeleton.tails).max() < 1e-5
    p2, t2, _ = back.animations["o3dskin"]
    assert p2.shape == poses.shape
    assert_same_rotations(p2, poses, 1e-5)
    assert np.abs(t2 - trans).max() < 1e-5


def _spec_check(path: Path, fps: float = 30.0, full_tol: float | None = None, rigid_tol: float = 1e-4,
                max_anims: int = 3):
    """Our LBS of the read rig vs the glTF-spec skinning, at a few frames of each animation.

    ``rigid``: the reference without the channels our pose convention cannot express (animated scale,
    translations of non-root joints) must match to ``rigid_tol``; with every channel to ``full_tol``.
    Returns the largest errors (rigid, full).
    """
    rig = read_rigged_glb(path, fps=fps)
    root_node = int(rig.bone_nodes[0])
    rigid = lambda node, p: p == "rotation" or (p == "translation" and node == root_node)  # noqa: E731
    worst = [0.0, 0.0]
    for ai, (name, (poses, trans, afps)) in enumerate(list(rig.animations.items())[:max_anims]):
        t0 = first_key_time(path, ai)
        for k in sorted({0, len(poses) // 3, len(poses) - 1}):
            ours = lbs(rig.vertices, rig.weights, rig.skeleton, poses[k], trans[k])
            for which, keep in ((0, rigid), (1, lambda node, p: True)):
                err = np.abs(ours - spec_skinning(path, ai, t0 + k / afps, keep)).max()
                worst[which] = max(worst[which], err)
    assert worst[0] < rigid_tol, f"{path.name}: LBS vs glTF skinning (rigid channels) {worst[0]:.2e} m"
    if full_tol is not None:
        assert worst[1] < full_tol, f"{path.name}: LBS vs glTF skinning (all channels) {worst[1]:.2e} m"
    return worst


def test_lbs_matches_gltf_skinning_rigged_figure():
    _spec_check(DATA / "RiggedFigure.glb", full_tol=1e-4)


def test_lbs_matches_gltf_skinning_cesium_man():
    # CesiumMan animates translations of 3 non-root joints by 1-3 mm: not expressible as rotations
    rigid, full = _spec_check(DATA / "CesiumMan.glb", full_tol=6e-3)
    print(f"CesiumMan: rigid {rigid:.2e} m, all channels {full:.2e} m")


def _two_root_file(tmp_path, V, F, sk, W, P, T) -> Path:
    """Edit a written chain: 'top' becomes a second root joint under 'Armature' (kept still), joints
    lose their names, the skinned mesh node goes under a 0.01-scaled node."""
    f = tmp_path / "chain.glb"
    write_rigged_glb(f, V, F, sk, W, poses=P, trans=T)
    js, binary = split_glb(f)
    nodes = js["nodes"]
    nodes[2]["children"] = []
    nodes[0]["children"] = [1, 3]
    nodes[3]["translation"] = list(sk.heads[2])
    nodes[3]["rotation"] = list(matrix_to_quat(sk.frames[2]))
    anim = js["animations"][0]  # its old channel was relative to 'mid': drop it
    anim["channels"] = [c for c in anim["channels"] if c["target"]["node"] != 3]
    for n in nodes[1:4]:
        del n["name"]
        del n["extras"]
    mesh_node = len(nodes) - 1
    nodes.append({"name": "scaled", "scale": [0.01, 0.01, 0.01], "children": [mesh_node]})
    js["scenes"][0]["nodes"] = [0, len(nodes) - 1]
    g = tmp_path / "edited.glb"
    join_glb(g, js, binary)
    return g


def test_multi_root_unnamed_joints_and_transformed_mesh_node(tmp_path):
    V, F, sk, W = chain_rig()
    P, T = chain_anim()
    g = _two_root_file(tmp_path, V, F, sk, W, P, None)
    rig = read_rigged_glb(g)
    s = rig.skeleton
    assert s.names == ["Armature", "joint_1", "joint_2", "joint_3"]  # synthetic root = common ancestor
    assert list(s.parents) == [-1, 0, 1, 0]
    assert rig.bone_nodes.tolist() == [0, 1, 2, 3]
    assert np.abs(rig.vertices - V).max() < 1e-6  # the skinned node's own transform is ignored (spec)
    assert np.abs(s.heads[1:] - sk.heads).max() < 1e-6
    w = rig.weights.toarray()
    assert np.all(w[:, 0] == 0) and np.abs(w[:, 1:] - W.toarray()).max() < 1e-6
    assert rig.node_names[:4] == ["Armature", "joint_1", "joint_2", "joint_3"]
    assert rig.node_names[-1] == "scaled"
    _spec_check(g, rigid_tol=1e-5, full_tol=1e-5)
    # with a root translation: the main root joint (largest subtree) carries it exactly; the other
    # root joint follows it rigidly (not expressible otherwise), so compare the vertices it does not move
    g = _two_root_file(tmp_path, V, F, sk, W, P, T)
    rig = read_rigged_glb(g)
    poses, trans, fps = rig.animations["o3dskin"]
    free = w[:, 3] == 0
    for k in (0, 6, 11):
        ours = lbs(rig.vertices, rig.weights, rig.skeleton, poses[k], trans[k])
        assert np.abs(ours - spec_skinning(g, 0, k / fps))[free].max() < 1e-5


# --- the other characters in the shared data folder (present on developer machines and CI) -----
def _shared(name: str) -> Path:
    p = SHARED / name
    if not p.exists():
        pytest.skip(f"{p} not present (shared data folder absent)")
    return p


@pytest.mark.parametrize("name,B,n,height", [("quaternius_modular_men_Casual.glb", 49, 12516, 1.87),
                                             ("quaternius_modular_women_Worker.glb", 51, 12284, 1.86)])
def test_read_multi_skin_quaternius(name, B, n, height):
    rig = read_rigged_glb(_shared(name))
    assert rig.skeleton.n_bones == B and len(rig.vertices) == n  # 4 meshes/skins merged
    assert rig.skeleton.names[:2] == ["Root", "Hips"]
    assert abs(rig.vertices[:, 1].max() - height) < 0.02 and abs(rig.vertices[:, 1].min()) < 0.01
    assert np.allclose(np.asarray(rig.weights.sum(1)).ravel(), 1)
    assert rig.faces.max() < n
    # joints sit inside the body: every head is within 12 cm of some vertex
    d = np.linalg.norm(rig.skeleton.heads[:, None] - rig.vertices[None, ::7], axis=-1).min(1)
    assert d.max() < 0.12


def test_mannequiny_bind_pose_differs_from_node_rest():
    path = _shared("mannequiny-0.3.0.glb")
    rig = read_rigged_glb(path)
    assert rig.skeleton.n_bones == 45 and len(rig.animations) == 10
    assert abs(rig.vertices[:, 1].max() - 1.79) < 0.02
    # mannequiny animates scales (squash and stretch): only the rigid part is expressible
    rigid, full = _spec_check(path, rigid_tol=5e-4, max_anims=10)
    print(f"mannequiny: rigid {rigid:.2e} m, all channels {full:.2e} m")


# ----------------------------------------------------------------------------------------------
# Khronos glTF validator
# ----------------------------------------------------------------------------------------------
def _validate(path: Path) -> dict:
    if shutil.which("node") is None:
        pytest.skip("node (Node.js) is not installed: the Khronos validator cannot run")
    if not (VALIDATOR / "node_modules" / "gltf-validator").is_dir():
        msg = "gltf-validator is not installed: run `bash scripts/setup.sh --test` (npm install in tools/gltf-validator)"
        if IN_CI:
            pytest.fail(msg)
        pytest.skip(msg)
    r = subprocess.run(["node", str(VALIDATOR / "validate.js"), str(path)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode in (0, 1), r.stderr
    report = json.loads(r.stdout)
    assert (r.returncode == 1) == (report["issues"]["numErrors"] > 0)
    return report


def test_khronos_validator_mesh_with_animation_and_point_cloud(tmp_path):
    V, F, sk, W = chain_rig()
    P, T = chain_anim()
    for name, faces, kw in (("mesh.glb", F, dict(poses=P, trans=T)),
                            ("points.glb", None, dict(colors=np.clip(V * 0.3 + 0.5, 0, 1), poses=P))):
        write_rigged_glb(tmp_path / name, V, faces, sk, W, **kw)
        issues = _validate(tmp_path / name)["issues"]
        assert issues["numErrors"] == 0, issues["messages"]
        assert issues["numWarnings"] == 0, issues["messages"]


def test_khronos_validator_on_round_tripped_character(tmp_path):
    rig = read_rigged_glb(DATA / "CesiumMan.glb")
    (poses, trans, fps), = rig.animations.values()
    write_rigged_glb(tmp_path / "c.glb", rig.vertices, rig.faces, rig.skeleton, rig.weights, poses=poses,
                     trans=trans, fps=fps)
    issues = _validate(tmp_path / "c.glb")["issues"]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]


# ----------------------------------------------------------------------------------------------
# Blender (bpy in .venv-blender): import our file, compare its deformation with our LBS
# ----------------------------------------------------------------------------------------------
def _blender(path: Path, frame: int, fps: int = 30) -> dict:
    if not BLENDER_PY.exists():
        msg = (f"{BLENDER_PY} missing: run `bash scripts/setup.sh --test` "
               "(creates .venv-blender from tools/blender/requirements.txt)")
        if IN_CI:
            pytest.fail(msg)
        pytest.skip(msg)
    r = subprocess.run([str(BLENDER_PY), str(ROOT / "tools" / "blender" / "check_glb.py"), str(path), str(frame),
                        "--fps", str(fps)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"Blender check failed:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("{")][-1]
    return json.loads(line)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["mesh", "points", "cesium"])
def test_blender_import_matches_our_lbs(tmp_path, kind):
    from scipy.spatial import cKDTree
    if kind == "cesium":
        rig = read_rigged_glb(DATA / "CesiumMan.glb")
        (P, T, _), = rig.animations.values()
        V, F, sk, W = rig.vertices, rig.faces, rig.skeleton, rig.weights
    else:
        V, F, sk, W = chain_rig()
        P, T = chain_anim()
        F = F if kind == "mesh" else None
    f = tmp_path / f"{kind}.glb"
    write_rigged_glb(f, V, F, sk, W, poses=P, trans=T, fps=30)
    frame = len(P) // 2 + 1
    rep = _blender(f, frame)
    print(f"Blender {rep['blender']}: {rep['bones']} bones, {rep['n_vertices']} vertices")
    assert rep["bones"] == sk.n_bones
    rest, posed = np.asarray(rep["rest"]), np.asarray(rep["posed"])
    d, idx = cKDTree(V).query(rest)
    assert d.max() < 1e-5  # Blender's vertices are ours (possibly split/reordered)
    ours = lbs(V, W, sk, P[frame], T[frame])
    err = np.abs(posed - ours[idx]).max()
    print(f"Blender vs o3dskin LBS at frame {frame}: {err:.2e} m")
    assert err < 1e-3
