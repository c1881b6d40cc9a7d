"""Real rigged characters as targets: how far `rig()`'s joints land from each character's own skeleton.

    python benchmarks/bench_characters.py [--dir FOLDER] [--frames 3] [--cloud]

Each skinned glTF character (default: the shared data folder's characters when it is there, else the two the
test-suite ships) is rigged from its own mesh without its rig — in its bind pose and posed by ``--frames`` frames
of each of its own animations (its mesh skinned with its own weights, so the true joints are known) — and 14 key
joints of the transferred skeleton (hips, knees, ankles, shoulders, elbows, wrists, neck, head) are compared with
the character's joints of the same role. ``--cloud``: each target also as a point cloud (30k points sampled on its
surface, 2 mm noise, no normals).

The roles are matched by bone name (a table below: the Khronos samples' joints are unnamed, MakeHuman, Mixamo and
Quaternius-style names are read). Rigs place a joint differently within the body (a shoulder at the collarbone's
end or at the arm's pivot, a neck at its base or its middle), so a few centimetres are convention, not error; a
joint more than 10 cm off (``gross``) is a limb labelled or placed wrong.
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from o3dskin.gltf import read_rigged_glb  # noqa: E402
from o3dskin.lbs import lbs  # noqa: E402
from o3dskin.rig import rig  # noqa: E402
from o3dskin.skeleton import forward_kinematics  # noqa: E402
from o3dskin.synth import surface_samples  # noqa: E402
from o3dskin.template import load_template  # noqa: E402

# the template's (game_engine) bones whose heads are the key joints, by role
ROLES = {"hip_l": "thigh_l", "knee_l": "calf_l", "ankle_l": "foot_l", "hip_r": "thigh_r", "knee_r": "calf_r",
         "ankle_r": "foot_r", "shoulder_l": "upperarm_l", "elbow_l": "lowerarm_l", "wrist_l": "hand_l",
         "shoulder_r": "upperarm_r", "elbow_r": "lowerarm_r", "wrist_r": "hand_r", "neck": "neck_01",
         "head": "head"}
# the Khronos samples' (CesiumMan, RiggedFigure) unnamed joints, by role (their left is the body's left)
_KHRONOS = {"hip_l": "joint_7", "knee_l": "joint_8", "ankle_l": "joint_9", "hip_r": "joint_3", "knee_r": "joint_4",
            "ankle_r": "joint_5", "shoulder_l": "joint_16", "elbow_l": "joint_17", "wrist_l": "joint_18",
            "shoulder_r": "joint_13", "elbow_r": "joint_14", "wrist_r": "joint_15", "neck": "joint_19",
            "head": "joint_20"}
# named rigs: a bone's name without its side marker, by role
_CORES = {"hip": ("thigh", "upperleg", "upleg"), "knee": ("calf", "lowerleg", "leg", "shin"), "ankle": ("foot",),
          "shoulder": ("upperarm", "arm"), "elbow": ("lowerarm", "forearm"), "wrist": ("hand",)}


def _side_core(name: str) -> tuple[str | None, str]:
    """(side 'l' / 'r' / None, the name without it), e.g. 'mixamorig:LeftUpLeg' -> ('l', 'upleg'),
    'UpperArm.L' -> ('l', 'upperarm'), 'thigh_l' -> ('l', 'thigh')."""
    n = name.lower().split(":")[-1]
    for side, words in (("l", ("left", "l")), ("r", ("right", "r"))):
        for w in words:
            for sep in (".", "_", " "):
                if n.endswith(sep + w):
                    return side, n[: -len(w) - 1]
                if n.startswith(w + sep):
                    return side, n[len(w) + 1:]
            if len(w) > 1 and n.startswith(w):
                return side, n[len(w):]
    return None, n


def role_bones(names: list[str]) -> dict[str, int]:
    """Bone index of each role in a character's rig (roles it has no bone for are left out)."""
    if all(v in names for v in _KHRONOS.values()):
        return {k: names.index(v) for k, v in _KHRONOS.items()}
    out: dict[str, int] = {}
    for i, n in enumerate(names):
        side, core = _side_core(n)
        core = core.replace("_", "").replace(".", "")
        if side is None:
            role = "neck" if core in ("neck", "neck01", "neck1") else "head" if core == "head" else None
        else:
            role = next((f"{r}_{side}" for r, cores in _CORES.items()
                         if core in cores or core.rstrip("0123456789") in cores and core.endswith("01")), None)
        if role is not None and role not in out:
            out[role] = i
    return out


def targets(g, frames: int):
    """(name, vertices, true joints (B, 3)) of a character: its bind pose and ``frames`` frames of each clip."""
    sk = g.skeleton
    yield "bind", g.vertices, sk.heads
    for clip, (poses, trans, _fps) in g.animations.items():
        picks = np.unique(np.linspace(0, len(poses) - 1, frames + 2)[1:-1].round().astype(int)) if frames else []
        for f in picks:
            G, A = forward_kinematics(sk.parents, sk.heads, poses[f], trans[f])
            yield f"{clip}[{f}]", lbs(g.vertices, g.weights, A), G[:, :3, 3]


def as_cloud(V, F, n: int, rng) -> np.ndarray:
    """``n`` points on the mesh (area-uniform), 2 mm Gaussian noise."""
    tri, bary = surface_samples(V, F, n, rng)
    X = np.einsum("nk,nkd->nd", bary, V[F[tri]])
    return X + rng.normal(scale=0.002, size=X.shape)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    shared = ROOT.parent / "shared" / "data" / "characters"
    ap.add_argument("--dir", default=str(shared if shared.is_dir() else ROOT / "tests" / "data"))
    ap.add_argument("--frames", type=int, default=3, help="frames of each animation (evenly spread)")
    ap.add_argument("--cloud", action="store_true", help="each target also as a 30k-point cloud")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", default="", help="only the characters whose file name contains this")
    a = ap.parse_args(argv)
    tpl = load_template()
    tb = {n: i for i, n in enumerate(tpl.bone_names)}
    rng = np.random.default_rng(a.seed)
    rows = []
    print(f"characters from {a.dir}\n")
    for path in sorted(p for p in Path(a.dir).glob("*.glb") if a.only.lower() in p.name.lower()):
        g = read_rigged_glb(path)
        roles = role_bones(g.skeleton.names)
        if len(roles) < 10:
            print(f"{path.name}: only {len(roles)} of the 14 roles named ({', '.join(roles)}); skipped")
            continue
        keys = sorted(roles)
        for name, V, J in targets(g, a.frames):
            kinds = [("mesh", (V, g.faces))] + ([("cloud", as_cloud(V, g.faces, 30000, rng))] if a.cloud else [])
            for kind, tgt in kinds:
                t0 = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    r = rig(tgt, tpl, seed=a.seed)
                dt = time.perf_counter() - t0
                e = np.array([np.linalg.norm(r.joints[tb[ROLES[k]]] - J[roles[k]]) for k in keys]) * 100
                conf = r.info["correspondence"]["mean_confidence"]
                worst = keys[int(np.argmax(e))]
                rows.append(dict(char=path.stem, target=name, kind=kind, mean=e.mean(), max=e.max(),
                                 gross=int(np.sum(e > 10)), conf=conf, time=dt))
                print(f"{path.stem[:28]:28s} {name:24s} {kind:5s} joints {e.mean():5.1f} / {e.max():5.1f} cm "
                      f"(worst {worst}), gross {int(np.sum(e > 10)):2d}/{len(keys)}, confidence {conf:.2f}, "
                      f"{dt:.1f} s", flush=True)
    if not rows:
        return
    print("\n| character | kind | targets | joint error mean (cm) | median target's mean (cm) | max (cm, mean of "
          "per-target) | targets with a gross joint | confidence (mean) | time (s, median) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for ch in sorted({r["char"] for r in rows}):
        for kind in ("mesh", "cloud"):
            s = [r for r in rows if r["char"] == ch and r["kind"] == kind]
            if s:
                print(f"| {ch} | {kind} | {len(s)} | {np.mean([r['mean'] for r in s]):.1f} | "
                      f"{np.median([r['mean'] for r in s]):.1f} | "
                      f"{np.mean([r['max'] for r in s]):.1f} | {sum(r['gross'] > 0 for r in s)} | "
                      f"{np.mean([r['conf'] for r in s]):.2f} | {np.median([r['time'] for r in s]):.1f} |")


if __name__ == "__main__":
    main()
