#!/usr/bin/env python3
"""Build the embedded default template (``o3dskin/data/makehuman_template.npz``) from MakeHuman/MPFB2 assets.

Re-runnable:  python tools/build_template.py [--src ../shared/data/makehuman] [--out o3dskin/data]

What it does (all CC0 material, see o3dskin/data/ATTRIBUTION.md):
* base mesh ``3dobjs/base.obj`` (hm08): keeps the ``body`` group only (its 13,380 vertices are the first ones of the
  file, so indices are unchanged), triangulates the quads, converts decimetres -> metres and puts the feet on y=0.
  MakeHuman's obj is Y-up facing +Z with the character's left on +X: that is the library frame already.
* the joint "anchors": rig JSON files place each bone head/tail with a strategy — CUBE (mean of a helper
  ``joint-*`` cube), MEAN (mean of listed vertices) or VERTEX (one vertex).  Every referenced helper vertex is kept
  as an extra anchor point, and each head/tail becomes a sparse averaging row over [body vertices; anchors], so
  joints can be recomputed exactly for any body shape.
* rigs ``game_engine``, ``cmu_mb``, ``mixamo``: bone names (parents-first), parents, roll, head/tail regressors,
  and the skinning weights (helper-vertex entries dropped, rows normalised).
* body-shape deltas of the MakeHuman macro targets for adults (the ethnic race x gender x age young/old targets,
  the universal gender x age x muscle x weight ones, plus their height and proportions variants), over body
  vertices and anchors, compressed to a rank-60 SVD stored in 8 bits (errors reported).
* the left/right mirror map of the body vertices (``mesh_metadata/hm08.mirror``).
"""
from __future__ import annotations

import argparse
import gzip
import json
import os
import re
import sys
from pathlib import Path

import numpy as np

N_BODY = 13380
RIGS = ["game_engine", "cmu_mb", "mixamo"]
# Blender (Z-up, facing -Y) -> library (Y-up, facing +Z): (x, y, z) -> (x, z, -y)
BLENDER_TO_LIB = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])


def read_obj(path: Path):
    verts, faces, groups = [], [], []
    group = None
    with open(path) as fh:
        for line in fh:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("g "):
                group = line.split()[1]
            elif line.startswith("f "):
                faces.append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
                groups.append(group)
    return np.array(verts), faces, groups


def triangulate(quads: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """Split each quad along its shorter diagonal (better-shaped triangles)."""
    a, b, c, d = quads.T
    d02 = np.linalg.norm(verts[a] - verts[c], axis=1)
    d13 = np.linalg.norm(verts[b] - verts[d], axis=1)
    use02 = d02 <= d13
    t1 = np.where(use02[:, None], np.stack([a, b, c], 1), np.stack([a, b, d], 1))
    t2 = np.where(use02[:, None], np.stack([a, c, d], 1), np.stack([b, c, d], 1))
    return np.concatenate([t1, t2]).astype(np.int32)


def rig_bones(src: Path, rig: str) -> dict:
    data = json.load(open(src / "rigs" / "standard" / f"rig.{rig}.json"))
    if "bones" in data and isinstance(data["bones"], dict):
        data = data["bones"]
    return data


def parents_first(bones: dict) -> list[str]:
    names = list(bones)
    roots = [n for n in names if not bones[n]["parent"]]
    if len(roots) != 1:
        raise SystemExit(f"rig has {len(roots)} roots: {roots}")
    children: dict[str, list[str]] = {n: [] for n in names}
    for n in names:
        p = bones[n]["parent"]
        if p:
            children[p].append(n)
    order, stack = [], [roots[0]]
    while stack:  # depth-first, children in file order: deterministic
        n = stack.pop()
        order.append(n)
        stack.extend(reversed(children[n]))
    return order


def strategy_indices(spec: dict, group_verts: dict) -> list[int]:
    s = spec["strategy"]
    if s == "CUBE":
        return group_verts[spec["cube_name"]]
    if s == "MEAN":
        return list(spec["vertex_indices"])
    if s == "VERTEX":
        return [int(spec["vertex_index"])]
    raise SystemExit(f"unknown strategy {s}")


def read_target(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with gzip.open(path, "rt") as fh:
        rows = [ln.split() for ln in fh if ln.strip() and not ln.startswith("#")]
    if not rows:
        return np.zeros(0, int), np.zeros((0, 3))
    arr = np.array(rows, dtype=float)
    return arr[:, 0].astype(int), arr[:, 1:4]


def macro_target_names() -> list[str]:
    """Adult macro targets: age between young (25 y) and old (90 y)."""
    out = []
    for g in ("female", "male"):
        for a in ("young", "old"):
            for m in ("minmuscle", "averagemuscle", "maxmuscle"):
                for w in ("minweight", "averageweight", "maxweight"):
                    out.append(f"universal-{g}-{a}-{m}-{w}")
                    for h in ("minheight", "maxheight"):
                        out.append(f"height/{g}-{a}-{m}-{w}-{h}")
                    for p in ("uncommonproportions", "idealproportions"):
                        out.append(f"proportions/{g}-{a}-{m}-{w}-{p}")
    # the ethnic targets carry most of what makes a female or male, young or old body (the universal
    # average-muscle average-weight targets are empty)
    for race in ("african", "asian", "caucasian"):
        for g in ("female", "male"):
            for a in ("young", "old"):
                out.append(f"{race}-{g}-{a}")
    return out


def main(argv=None) -> int:
    here = Path(__file__).resolve().parent.parent
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--src", type=Path, default=here.parent / "shared" / "data" / "makehuman")
    ap.add_argument("--out", type=Path, default=here / "o3dskin" / "data")
    ap.add_argument("--rank", type=int, default=60, help="components kept of the macro-target space")
    args = ap.parse_args(argv)
    src: Path = args.src
    if not (src / "3dobjs" / "base.obj").exists():
        raise SystemExit(f"no MakeHuman assets at {src}")

    verts_dm, faces, groups = read_obj(src / "3dobjs" / "base.obj")
    groups = np.array(groups)
    faces = np.array(faces)
    body_quads = faces[groups == "body"]
    if body_quads.max() >= N_BODY or len(np.unique(body_quads)) != N_BODY:
        raise SystemExit("unexpected body group layout")
    # metres, feet on the floor
    scale = 0.1
    ground = verts_dm[:N_BODY, 1].min()
    offset = np.array([0.0, -ground, 0.0])
    verts = (verts_dm + offset) * scale
    tris = triangulate(body_quads, verts)

    group_verts = {}
    for g in np.unique(groups):
        if g.startswith("joint-"):
            group_verts[g] = sorted(set(faces[groups == g].ravel().tolist()))

    # anchors = helper vertices referenced by any rig strategy
    all_bones = {rig: rig_bones(src, rig) for rig in RIGS}
    referenced = set()
    for bones in all_bones.values():
        for b in bones.values():
            for ht in ("head", "tail"):
                referenced.update(strategy_indices(b[ht], group_verts))
    anchor_src = np.array(sorted(i for i in referenced if i >= N_BODY), dtype=np.int64)
    full_to_ext = {int(i): i for i in range(N_BODY)}
    full_to_ext.update({int(v): N_BODY + k for k, v in enumerate(anchor_src)})
    ext_points = np.concatenate([verts[:N_BODY], verts[anchor_src]])

    out: dict[str, np.ndarray] = {
        "vertices": verts[:N_BODY].astype(np.float64),
        "faces": tris,
        "anchors": verts[anchor_src].astype(np.float64),
        "rigs": np.array(RIGS),
    }

    report = []
    for rig, bones in all_bones.items():
        order = parents_first(bones)
        idx = {n: k for k, n in enumerate(order)}
        parents = np.array([idx[bones[n]["parent"]] if bones[n]["parent"] else -1 for n in order])
        roll = np.array([float(bones[n].get("roll", 0.0)) for n in order])
        regs = {}
        for ht in ("head", "tail"):
            rows, cols, vals = [], [], []
            for k, n in enumerate(order):
                ids = [full_to_ext[int(i)] for i in strategy_indices(bones[n][ht], group_verts)]
                rows += [k] * len(ids)
                cols += ids
                vals += [1.0 / len(ids)] * len(ids)
            regs[ht] = (np.array(rows), np.array(cols), np.array(vals))
            pos = np.zeros((len(order), 3))
            np.add.at(pos, regs[ht][0], ext_points[regs[ht][1]] * regs[ht][2][:, None])
            for key, a in zip(("rows", "cols", "vals"), regs[ht]):
                out[f"{rig}/{ht}_{key}"] = a.astype(np.float64 if key == "vals" else np.int32)
        wdata = json.load(open(src / "rigs" / "standard" / f"weights.{rig}.json"))["weights"]
        wr, wc, wv = [], [], []
        for bname, pairs in wdata.items():
            if bname not in idx:
                continue
            p = np.array(pairs, dtype=float).reshape(-1, 2)
            keep = (p[:, 0] < N_BODY) & (p[:, 1] > 0)
            wr.append(p[keep, 0].astype(np.int64))
            wc.append(np.full(keep.sum(), idx[bname]))
            wv.append(p[keep, 1])
        wr, wc, wv = map(np.concatenate, (wr, wc, wv))
        # merge duplicates and normalise rows
        import scipy.sparse as sp
        W = sp.csr_matrix((wv, (wr, wc)), shape=(N_BODY, len(order)))
        W.sum_duplicates()
        rs = np.asarray(W.sum(1)).ravel()
        if np.any(rs <= 0):
            # unweighted vertices: borrow the weights of the nearest weighted vertex
            from scipy.spatial import cKDTree
            ok = np.flatnonzero(rs > 0)
            bad = np.flatnonzero(rs <= 0)
            _, nn = cKDTree(verts[ok]).query(verts[bad])
            W = sp.vstack([W[i] if rs[i] > 0 else W[ok[nn[list(bad).index(i)]]] for i in range(N_BODY)]).tocsr()
            report.append(f"{rig}: {len(bad)} unweighted vertices took their nearest neighbour's weights")
            rs = np.asarray(W.sum(1)).ravel()
        W = sp.diags(1.0 / rs) @ W
        W = W.tocoo()
        out[f"{rig}/names"] = np.array(order)
        out[f"{rig}/parents"] = parents.astype(np.int32)
        out[f"{rig}/roll"] = roll
        out[f"{rig}/w_rows"] = W.row.astype(np.int32)
        out[f"{rig}/w_cols"] = W.col.astype(np.int16)
        out[f"{rig}/w_vals"] = W.data.astype(np.float32)
        report.append(f"{rig}: {len(order)} bones, {W.nnz} weights")

    # ---- macro shape targets ----------------------------------------------------------------
    names = macro_target_names()
    n_ext = len(ext_points)
    ext_index = np.full(len(verts_dm), -1)
    ext_index[:N_BODY] = np.arange(N_BODY)
    ext_index[anchor_src] = N_BODY + np.arange(len(anchor_src))
    D = np.zeros((len(names), n_ext * 3))
    for t, name in enumerate(names):
        ids, dl = read_target(src / "targets" / "macrodetails" / f"{name}.target.gz")
        e = ext_index[ids]
        keep = e >= 0
        block = np.zeros((n_ext, 3))
        block[e[keep]] = dl[keep] * scale
        D[t] = block.ravel()
    # Low-rank + 8-bit: the generator only needs plausible MakeHuman bodies (its ground truth is computed from
    # whatever shape it builds), so a compact approximation of the target space is enough.
    U, S, Vt = np.linalg.svd(D, full_matrices=False)
    r = min(args.rank, len(S))
    comp = S[:r, None] * Vt[:r]                      # (r, 3*n_ext) metres
    qscale = np.abs(comp).max(axis=1) / 127.0
    basis_q = np.round(comp / qscale[:, None]).astype(np.int8)
    coeffs = U[:, :r]
    approx = coeffs @ (basis_q * qscale[:, None])
    err = np.abs(approx - D)
    report.append(f"shape targets: {len(names)} -> {r} components (int8); error max {err.max()*1000:.1f} mm, "
                  f"rms {np.sqrt((err**2).mean())*1000:.2f} mm")
    out["shape/coeffs"] = coeffs.astype(np.float32)
    out["shape/basis_q"] = basis_q
    out["shape/basis_scale"] = qscale.astype(np.float64)
    out["shape/names"] = np.array(names)

    # ---- mirror map of the body -------------------------------------------------------------
    mir = np.loadtxt(src / "mesh_metadata" / "hm08.mirror", dtype=str)
    mirror = np.arange(len(verts_dm))
    mirror[mir[:, 0].astype(int)] = mir[:, 1].astype(int)
    mirror = mirror[:N_BODY]
    if mirror.max() >= N_BODY:
        raise SystemExit("mirror map leaves the body")
    out["mirror"] = mirror.astype(np.int32)
    mirr_err = np.abs(verts[mirror, 0] + verts[:N_BODY, 0]).max()
    report.append(f"mirror map: max |x + x_mirror| = {mirr_err*1000:.2f} mm")

    args.out.mkdir(parents=True, exist_ok=True)
    dst = args.out / "makehuman_template.npz"
    tmp = dst.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **out)
    os.replace(tmp, dst)
    report.append(f"wrote {dst} ({dst.stat().st_size/1e6:.2f} MB)")
    print("\n".join(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
