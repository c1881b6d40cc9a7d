#!/usr/bin/env python3
"""Skeleton transfer and rest-pose benchmark (issue 5) on generated MakeHuman targets.

    python benchmarks/bench_rig.py [--n 12] [--seed 0] [--write docs/benchmarks_rig.md]
    python benchmarks/bench_rig.py --figure docs/figures/restpose_modes.png
    python benchmarks/bench_rig.py --time60k

For every case kind (same topology, remeshed, point cloud with noise + holes; pose styles cycled, self-contact
and walk frames included) and two maps — ``GT`` (the generator's true correspondence: separates this step's
error from the map's) and ``auto`` (:func:`o3dskin.correspondence.correspond`) — it reports:

* joint error (mm, mean / max over the skinned bones, averaged over the cases) of the regressor carried through
  the functional map (``functional``, the default) and through the point-to-point map (``p2p``);
* rest-pose point error (mm, mean / 95th percentile over the points) for each mode (``schedule``,
  ``fixed-lambda``, ``no-reg``) of the benchmark's pipeline (functional joints + surface markers, ``init="aim"``),
  and rig()'s own (functional joints, no markers, started from the correspondence's pose);
* twist (mean |twist| about the bone axes, degrees, non-root skinned bones) per mode — for the default pipeline
  and for the seed's set-up (joints only, stage-1 initialisation ``init="kabsch"``, the Figure 6 ablation);
* time per target of this step (transfer + markers + rest pose + un-posing; correspondence and weights excluded).

Comparing rest points like with like: the generator's ``rest_points`` are the target un-posed onto *its own*
rest skeleton (MakeHuman's joints for that body shape, whose bones point in slightly different directions from
the template's), while o3dskin returns the target in the *template's* rest pose. The reference is therefore the
ground-truth rest points re-posed (LBS, true weights) by the minimal rotations that turn the body's rest bones into
the template's rest directions (:func:`o3dskin.fitting.pose_from_joints`); both sides are then centred
(the rest frame's origin is a convention). The raw comparison with the generator's rest points is listed too.
Un-posing uses the true weights with the GT map and the weights of :func:`o3dskin.weights.transfer_weights`
(``refined``) with the auto map, as ``rig()`` does.
"""
from __future__ import annotations

import argparse
import datetime
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from o3dskin.basis import default_cache_dir  # noqa: E402
from _cases import auto_correspondence, gt_correspondence, write_text  # noqa: E402
from o3dskin._io import atomic_output  # noqa: E402
from o3dskin.fitting import core_joints, pose_from_joints  # noqa: E402
from o3dskin.geometry import as_shape, clean  # noqa: E402
from o3dskin.lbs import lbs  # noqa: E402
from o3dskin.restpose import MODES, recover_rest_pose, scaled_rest_joints, twist_angles, unpose  # noqa: E402
from o3dskin.rig import skeleton_joints  # noqa: E402
from o3dskin.skeleton import Skeleton, forward_kinematics  # noqa: E402
from o3dskin.skeleton_transfer import skinned_bones, surface_markers, transfer_skeleton  # noqa: E402
from o3dskin.synth import Generator  # noqa: E402
from o3dskin.template import load_template  # noqa: E402

KINDS = ("same", "remeshed", "cloud")
STYLES = ("apose", "relaxed", "raised", "action", "contact", "walk")
OK_MAP_MM = 30.0


# ------------------------------------------------------------------------------------------------ maps








# ------------------------------------------------------------------------------------------------ references
def gt_in_template_rest(template, case, idx) -> np.ndarray:
    """The generator's rest points re-posed so the body's rest bones point along the template's rest bones."""
    s = template.skeleton
    sk = skinned_bones(template)
    body = Skeleton(s.names, s.parents, case.rest_joints, case.rest_joints + (s.tails - s.heads), s.frames)
    target = scaled_rest_joints(s, case.rest_joints)
    core = [q for q in core_joints(s) if sk[q]]
    P, t = pose_from_joints(body, target, confidence=sk + 1e-9, core=core)
    _, A = forward_kinematics(s.parents, case.rest_joints, P, t)
    return lbs(case.rest_points[idx], case.weights[idx], A)


def centred_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = a - b
    return np.linalg.norm(d - d.mean(0), axis=1) * 1000.0


# ------------------------------------------------------------------------------------------------ one case
def run_case(template, case, shape, corr, weights, ref_tpl, ref_raw):
    sk = skinned_bones(template)
    out = {}
    for method in ("functional", "p2p"):
        t0 = time.perf_counter()
        J = transfer_skeleton(template, shape, corr, method=method)
        dt = time.perf_counter() - t0
        e = np.linalg.norm(J - case.joints, axis=1)[sk] * 1000.0
        out[method] = dict(mean=float(e.mean()), max=float(e.max()), time=dt, J=J)
    if getattr(corr, "registered_joints", None) is not None:  # the registration's own joints
        e = np.linalg.norm(np.asarray(corr.registered_joints) - case.joints, axis=1)[sk] * 1000.0
        out["registration"] = dict(mean=float(e.mean()), max=float(e.max()))
    J = skeleton_joints(template, shape, corr, "auto")  # rig()'s default joints carry the rest-pose stage
    e = np.linalg.norm(J - case.joints, axis=1)[sk] * 1000.0
    out["auto"] = dict(mean=float(e.mean()), max=float(e.max()))
    t0 = time.perf_counter()
    mk = surface_markers(template, shape.points, corr)
    t_mk = time.perf_counter() - t0
    out["modes"] = {}
    for mode in MODES:
        t0 = time.perf_counter()
        pose, trans, info = recover_rest_pose(template, J, mode=mode, markers=mk)
        rest, _ = unpose(shape.points, weights, template, pose, trans, joints=info["joints"])
        dt = time.perf_counter() - t0
        e = centred_error(rest, ref_tpl)
        er = centred_error(rest, ref_raw)
        _, _, seed_info = recover_rest_pose(template, J, mode=mode, init="kabsch")
        out["modes"][mode] = dict(mean=float(e.mean()), p95=float(np.percentile(e, 95)), raw_mean=float(er.mean()),
                                  raw_p95=float(np.percentile(er, 95)), twist=info["mean_twist_deg"],
                                  twist_seed=seed_info["mean_twist_deg"], fit=info["rms_mm"], time=dt, rest=rest)
    # rig()'s own path: the same joints and surface markers, started from the correspondence's pose
    trans0 = J[0] - scaled_rest_joints(template.skeleton, J)[0]
    pose, trans, info = recover_rest_pose(template, J, mode="schedule", init=(np.asarray(corr.pose), trans0),
                                          markers=mk)
    rest, _ = unpose(shape.points, weights, template, pose, trans, joints=np.asarray(info.get("joints", J)))
    e = centred_error(rest, ref_tpl)
    out["rig"] = dict(mean=float(e.mean()), p95=float(np.percentile(e, 95)))
    out["time"] = out["functional"]["time"] + t_mk + out["modes"]["schedule"]["time"]
    tw = np.degrees(np.abs(twist_angles(template, case.poses)))
    sel = sk & (np.arange(len(sk)) > 0)
    out["gt_twist"] = float(tw[sel].mean())
    return out


def transferred_weights(template, shape, corr):
    from o3dskin.weights import transfer_weights

    return transfer_weights(template, shape, corr, "refined")


def table(results, maps) -> str:
    lines = ["| kind | map | joints rig default (auto) mean / max (mm) | joints functional mean / max (mm) | "
             "joints p2p mean / max (mm) | joints registration mean / max (mm) | "
             + " | ".join(f"rest {m} mean / p95 (mm)" for m in MODES) + " | twist "
             + " / ".join(MODES) + " (°) | seed set-up twist (°) | time / target (s) |",
             "|---|---|---|---|---|---|" + "---|" * len(MODES) + "---|---|---|"]
    for kind in KINDS:
        for mp in maps:
            rs = [r for r in results if r["kind"] == kind and r["map"] == mp]
            if not rs:
                continue

            def m(f):
                return float(np.mean([f(r["res"]) for r in rs]))

            cells = [f"{kind} ({len(rs)})", mp,
                     f"{m(lambda x: x['auto']['mean']):.1f} / {m(lambda x: x['auto']['max']):.1f}",
                     f"{m(lambda x: x['functional']['mean']):.1f} / {m(lambda x: x['functional']['max']):.1f}",
                     f"{m(lambda x: x['p2p']['mean']):.1f} / {m(lambda x: x['p2p']['max']):.1f}"]
            if all("registration" in r["res"] for r in rs):
                cells.append(f"{m(lambda x: x['registration']['mean']):.1f} / "
                             f"{m(lambda x: x['registration']['max']):.1f}")
            else:
                cells.append("–")
            for mode in MODES:
                cells.append(f"{m(lambda x: x['modes'][mode]['mean']):.1f} / {m(lambda x: x['modes'][mode]['p95']):.1f}")
            cells.append(" / ".join(f"{m(lambda x: x['modes'][mo]['twist']):.1f}" for mo in MODES))
            cells.append(" / ".join(f"{m(lambda x: x['modes'][mo]['twist_seed']):.1f}" for mo in MODES))
            cells.append(f"{np.median([r['res']['time'] for r in rs]):.2f}")
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def raw_table(results, maps) -> str:
    lines = ["| kind | map | " + " | ".join(f"raw rest {m} mean / p95 (mm)" for m in MODES) + " | GT twist (°) |",
             "|---|---|" + "---|" * len(MODES) + "---|"]
    for kind in KINDS:
        for mp in maps:
            rs = [r for r in results if r["kind"] == kind and r["map"] == mp]
            if not rs:
                continue
            cells = [f"{kind} ({len(rs)})", mp]
            for mode in MODES:
                a = np.mean([r["res"]["modes"][mode]["raw_mean"] for r in rs])
                b = np.mean([r["res"]["modes"][mode]["raw_p95"] for r in rs])
                cells.append(f"{a:.1f} / {b:.1f}")
            cells.append(f"{np.mean([r['res']['gt_twist'] for r in rs]):.1f}")
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def overall(results, mp) -> str:
    rs = [r["res"] for r in results if r["map"] == mp]
    if not rs:
        return ""
    jm = np.mean([r["auto"]["mean"] for r in rs])
    jx = np.max([r["auto"]["max"] for r in rs])
    jxm = np.mean([r["auto"]["max"] for r in rs])
    fm = np.mean([r["functional"]["mean"] for r in rs])
    fxm = np.mean([r["functional"]["max"] for r in rs])
    s = [r["modes"]["schedule"] for r in rs]
    least = sum(1 for r in rs if r["modes"]["schedule"]["twist"] <= min(r["modes"][m]["twist"] for m in MODES))
    return (f"{mp} map, all {len(rs)} targets: rig()'s joints (skeleton_method='auto') mean {jm:.1f} mm, max "
            f"{jxm:.1f} mm (mean of the per-target maxima; worst target {jx:.1f} mm); functional joints mean {fm:.1f}"
            f" mm, max {fxm:.1f} mm; schedule rest points mean {np.mean([x['mean'] for x in s]):.1f}"
            f" mm, 95th pct {np.mean([x['p95'] for x in s]):.1f} mm; schedule has the least twist on {least}/{len(rs)}"
            f" targets; median time {np.median([r['time'] for r in rs]):.2f} s"
            + (f"; registration joints mean {np.mean([r['registration']['mean'] for r in rs]):.1f} mm,"
               f" max {np.mean([r['registration']['max'] for r in rs]):.1f} mm (mean of the per-target maxima)"
               if all("registration" in r for r in rs) else "")
            + f"; rig()'s rest pose (surface markers, started from the map's pose) mean "
              f"{np.mean([r['rig']['mean'] for r in rs]):.1f} mm, 95th pct {np.mean([r['rig']['p95'] for r in rs]):.1f} mm")


# ------------------------------------------------------------------------------------------------ figure
def make_figure(path: Path, template, seed: int, index: int = 3, kind: str = "remeshed", style: str = "action"):
    """Like the seed's Figures 5-6: the input, its true rest pose and each mode's rest pose (headless Open3D)."""
    from PIL import Image, ImageDraw

    from o3dskin.view import auto_camera, render_frames, segment_colors

    gen = Generator(seed)
    c = gen.case(index, kind=kind, style=style, yaw=0.6, offset=np.zeros(3))
    sh = clean(as_shape(c.points, c.faces if len(c.faces) else None))
    idx = sh.index_map
    corr = gt_correspondence(c, sh, template)
    W = c.weights[idx]
    J = transfer_skeleton(template, sh, corr)
    mk = surface_markers(template, sh.points, corr)
    ref = gt_in_template_rest(template, c, idx)
    panels = [("input (posed, turned)", sh.points, None), ("true rest pose", ref, None)]
    for mode in MODES:
        pose, trans, info = recover_rest_pose(template, J, mode=mode, init="kabsch")
        rest, _ = unpose(sh.points, W, template, pose, trans, joints=info["joints"])
        e = centred_error(rest, ref)
        panels.append((f"seed set-up: {mode}\n{e.mean():.0f} mm, twist {info['mean_twist_deg']:.0f} deg", rest, e))
    pose, trans, info = recover_rest_pose(template, J, markers=mk)
    rest, _ = unpose(sh.points, W, template, pose, trans, joints=info["joints"])
    e = centred_error(rest, ref)
    panels.append((f"o3dskin default (schedule\n+ markers) {e.mean():.0f} mm, twist {info['mean_twist_deg']:.0f} deg",
                   rest, e))
    size = (230, 400)
    faces = sh.faces if sh.is_mesh else None
    colors = segment_colors(W)
    imgs = []
    for _, P, _ in panels:
        Q = P - P.mean(0)
        imgs.append(render_frames(Q[None], faces, colors=colors, size=size,
                                  camera=auto_camera(Q[None], size), point_size=2.0)[0])
    head = 44
    img = Image.new("RGB", (size[0] * len(panels), size[1] + head + 22), "white")
    draw = ImageDraw.Draw(img)
    for j, (label, _, _) in enumerate(panels):
        draw.multiline_text((6 + j * size[0], 4), label, fill="black")
        img.paste(Image.fromarray(imgs[j]), (j * size[0], head))
    draw.text((6, head + size[1] + 4), f"{kind} target, style {style}, GT map; colours: dominant bone; errors: "
              "mean rest-point error vs the true rest pose in the template's rest directions", fill="black")
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path) as tmp:
        img.save(tmp)
    print(f"wrote {path}")


def time_60k(template, seed: int) -> str:
    gen = Generator(seed)
    c = gen.case(0, kind="cloud", style="action", n_points=60000, holes=2)
    sh = clean(as_shape(c.points))
    corr = gt_correspondence(c, sh, template)
    W = c.weights[sh.index_map]
    lines = [f"60k-point cloud ({sh.n_points} points after cleaning), GT map:"]
    for rep in range(3):  # the first call builds the template caches (regressor, function space)
        t = {}
        t0 = time.perf_counter()
        J = transfer_skeleton(template, sh, corr)
        t["transfer"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        mk = surface_markers(template, sh.points, corr)
        t["markers"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        pose, trans, info = recover_rest_pose(template, J, markers=mk)
        t["rest pose"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        unpose(sh.points, W, template, pose, trans, joints=info["joints"])
        t["unpose"] = time.perf_counter() - t0
        lines.append(f"  run {rep + 1}: " + ", ".join(f"{k} {v:.2f} s" for k, v in t.items())
                     + f", total {sum(t.values()):.2f} s")
    lines.append(rig_60k(template, seed))
    return "\n".join(lines)


def rig_60k(template, seed: int, n: int = 6) -> str:
    """End to end on 60k-point clouds (one per pose style): rig() in this process (template caches warm, as in
    a long-running service), and the `o3dskin rig` command in a fresh interpreter (imports and caches included)."""
    import subprocess
    import tempfile

    from o3dskin.rig import rig

    gen = Generator(seed + 7)
    styles = ("apose", "relaxed", "raised", "action", "contact", "walk")
    rig(clean(as_shape(template.vertices, template.faces)), template, shared_topology=False)  # warm the caches
    t_api, t_cli = [], []
    with tempfile.TemporaryDirectory() as d:
        for i in range(n):
            c = gen.case(i, kind="cloud", style=styles[i % len(styles)], n_points=60000)
            src = Path(d) / f"t{i}.ply"
            import open3d as o3d

            o3d.io.write_point_cloud(str(src), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c.points)))
            t0 = time.perf_counter()
            rig(c.points, template, seed=i)
            t_api.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "o3dskin.cli", "rig", str(src), "-o", str(Path(d) / f"t{i}.npz")],
                           check=True, capture_output=True)
            t_cli.append(time.perf_counter() - t0)
    return (f"rig() of a 60k-point cloud, {n} poses: median {np.median(t_api):.2f} s (max {max(t_api):.2f}); "
            f"`o3dskin rig` in a fresh interpreter: median {np.median(t_cli):.2f} s (max {max(t_cli):.2f})")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=12, help="cases per kind")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--no-auto", action="store_true", help="skip correspond(): GT map only")
    ap.add_argument("--general", action="store_true",
                    help="the automatic map even for targets with the template's triangulation (same-topology "
                         "cases are otherwise mapped vertex for vertex)")
    ap.add_argument("--cache", default=None, help="correspondence cache folder ('' = no cache)")
    ap.add_argument("--no-hand-search", dest="hand_search", action="store_false",
                    help="correspondences without the hand search (rig() runs it by default)")
    ap.add_argument("--dump", default=None, help="also write the per-target numbers as JSON")
    ap.add_argument("--write", default=None, help="write the tables into this markdown file")
    ap.add_argument("--figure", default=None, help="only render the Figure 5-6-style comparison into this .png")
    ap.add_argument("--time60k", action="store_true", help="only time this step on a 60k-point cloud")
    a = ap.parse_args(argv)
    cache = (default_cache_dir() / "bench_rig") if a.cache is None else (Path(a.cache) if a.cache else None)
    tpl = load_template()
    if a.figure:
        make_figure(Path(a.figure), tpl, a.seed)
        return
    if a.time60k:
        print(time_60k(tpl, a.seed))
        return
    kinds = [k for k in a.kinds.split(",") if k]
    gen = Generator(a.seed)
    maps = ["GT"] + ([] if a.no_auto else ["auto"])
    results = []
    t_start = time.perf_counter()
    for kind in kinds:
        for i in range(a.n):
            c = gen.case(i, kind=kind, style=STYLES[i % len(STYLES)])
            sh = clean(as_shape(c.points, c.faces if len(c.faces) else None))
            idx = sh.index_map
            ref_tpl = gt_in_template_rest(tpl, c, idx)
            ref_raw = c.rest_points[idx]
            for mp in maps:
                if mp == "GT":
                    corr, W = gt_correspondence(c, sh, tpl), c.weights[idx]
                else:
                    corr = auto_correspondence(tpl, sh, i, cache, shared_topology=not a.general,
                                               hand_search=a.hand_search)
                    W = transferred_weights(tpl, sh, corr)
                res = run_case(tpl, c, sh, corr, W, ref_tpl, ref_raw)
                res["map_mm"] = float(np.linalg.norm(corr.template_points - c.template_points[idx], axis=1).mean()
                                      * 1000)
                results.append(dict(kind=kind, map=mp, style=c.style, i=i, res=res))
                md = res["modes"]
                print(f"{kind:8s} {i:2d} {c.style:8s} {sh.n_points:6d} {mp:4s} joints f {res['functional']['mean']:.1f}/"
                      f"{res['functional']['max']:.1f} p2p {res['p2p']['mean']:.1f}/{res['p2p']['max']:.1f} mm | rest "
                      + " ".join(f"{m} {md[m]['mean']:.1f}/{md[m]['p95']:.1f}" for m in MODES)
                      + " | twist " + "/".join(f"{md[m]['twist']:.1f}" for m in MODES)
                      + " seed " + "/".join(f"{md[m]['twist_seed']:.1f}" for m in MODES)
                      + f" | map {res['map_mm']:.0f} mm | {res['time']:.2f} s", flush=True)
    md = table(results, maps)
    if "auto" in maps:
        ok = {(r["kind"], r["i"]) for r in results if r["map"] == "auto" and r["res"]["map_mm"] < OK_MAP_MM}
        sub = [r for r in results if (r["kind"], r["i"]) in ok]
        counts = ", ".join(f"{k} {sum(1 for x in ok if x[0] == k)}/{a.n}" for k in kinds)
        md += (f"\n\nTargets where `correspond()` succeeded (mean map error < {OK_MAP_MM:.0f} mm in template space: "
               f"{counts}):\n\n" + table(sub, maps))
    raw = raw_table(results, maps)
    summary = "\n".join("* " + overall(results, mp) for mp in maps)
    if "auto" in maps:
        summary += "\n* " + overall(sub, "auto").replace("auto map", "auto map, succeeded maps only")
    if a.dump:
        import json

        slim = [dict(kind=r["kind"], map=r["map"], style=r["style"], i=r["i"],
                     res={k: ({m: {kk: vv for kk, vv in v.items() if kk != "rest"} for m, v in val.items()}
                              if k == "modes" else ({kk: vv for kk, vv in val.items() if kk != "J"}
                                                    if isinstance(val, dict) else val))
                          for k, val in r["res"].items()}) for r in results]
        Path(a.dump).write_text(json.dumps(slim, indent=1))
    print("\n" + md + "\n\n" + raw + "\n\n" + summary)
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s")
    if a.write:
        cmd = "python benchmarks/bench_rig.py " + " ".join(argv if argv is not None else sys.argv[1:])
        timing = time_60k(tpl, a.seed)
        print(timing)
        write_doc(Path(a.write), md, raw, summary + "\n\nThis step on a 60k-point cloud (`--time60k`):\n\n```\n"
                  + timing + "\n```", cmd.strip(), a)


def write_doc(path: Path, md: str, raw: str, summary: str, cmd: str, a) -> None:
    date = datetime.date.today().isoformat()
    text = f"""# Skeleton transfer and rest-pose benchmark (issue 5)

Command: `{cmd}` — {date}, 2 cores, no GPU.

{a.n} generated MakeHuman cases per kind (seed {a.seed}; pose styles cycled over {', '.join(STYLES)}; random body
shapes, yaw and offset), template = the embedded MakeHuman body (game_engine rig, 53 bones). Maps: "GT" = the
generator's true correspondence (this step's own error), "auto" = `o3dskin.correspondence.correspond`
{"with the hand search, as `rig()` runs it" if a.hand_search else "without the hand search (`--no-hand-search`)"}.

* Joint error: distance of each transferred joint head to the true posed joint, over the 52 skinned bones (the
  weightless floor handle `Root` is a placement convention, not a joint of the body), mean and max per target,
  averaged over the targets. `rig default (auto)` = `rig()`'s joints (`o3dskin.rig.skeleton_joints`:
  `functional` where the map is known vertex for vertex or is the GT map, the registration's joints otherwise);
  `functional` = the seed's regressor through the functional map (in the template's eigen + skinning function
  space, coverage-weighted); `p2p` = the regressor through the inverted point map (baseline); `registration` =
  the registered, body-adapted template's own joints.
* Rest-pose points: the benchmark's pipeline (rig()'s default joints, surface markers, `init="aim"`) per mode,
  and (summary lines) `rig()`'s own (the same joints and markers, started from the correspondence's pose); error of
  each point against the true rest pose expressed in the template's rest directions (see
  `benchmarks/bench_rig.py`), both sides centred; mean and 95th percentile per target, averaged over targets.
  Un-posing uses the true weights with the GT map and `weights.transfer_weights(..., "refined")` with the auto
  map.
* Twist: mean |rotation about each bone's own axis| (swing-twist), non-root skinned bones, degrees — default
  pipeline, and "seed set-up" = joints only from the stage-1 initialisation (`init="kabsch"`): the seed's
  Figure 6 ablation, where `no-reg` leaves large twists.
* Time: this step per target (transfer + markers + rest pose + un-posing), median; correspondence and weights
  excluded.
* The second table keeps the targets whose automatic map is usable (mean distance between its template points
  and the true ones < 30 mm): it separates this step's behaviour from the map's gross failures (left/right or
  limb swaps), which no skeleton transfer can undo.

{md}

Against the generator's own rest points (the body's own rest skeleton, whose bones do not point exactly along
the template's; centred) — what "rest pose" means differs, so this mixes the convention into the error:

{raw}

{summary}

Figure: `docs/figures/restpose_modes.png` (`python benchmarks/bench_rig.py --figure docs/figures/restpose_modes.png`).
"""
    write_text(path, text)


if __name__ == "__main__":
    main()
