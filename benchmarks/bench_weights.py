#!/usr/bin/env python3
"""Skinning-weight transfer benchmark (issue 4): the seed paper's Table 1 on generated MakeHuman targets.

    python benchmarks/bench_weights.py [--n 12] [--seed 0] [--k 50] [--write docs/benchmarks_weights.md]
    python benchmarks/bench_weights.py --time60k        # weight-transfer time on a 60k-point cloud

For every case kind (same topology, remeshed, point cloud with noise + holes; pose styles cycled, self-contact
and walk frames included) and every method of :mod:`o3dskin.weights`: MSE x 100 per bone (mean over the
target's points of (w_pred - w_gt)^2), averaged over bones ("mean") and its worst bone ("max"), both averaged
over the cases; argmax-bone accuracy; L1 per point (sum over bones of |w_pred - w_gt|); the hands+fingers and
torso (pelvis + spine) bone groups; and the transfer time (bases excluded: they are shared by the methods and
belong to the correspondence step). Two maps per case: ``auto`` = :func:`o3dskin.correspondence.correspond`
and ``GT`` = the generator's true correspondence (so weight-transfer error is separated from map error).
``functional-raw`` is scored on the raw (unclipped) values.

Correspondences are cached in ``--cache`` (default ``$O3DSKIN_CACHE/bench_weights`` or
``~/.cache/o3dskin/bench_weights``), keyed by the target and the source of correspondence.py.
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

from o3dskin.basis import compute_basis, default_cache_dir  # noqa: E402
from _cases import auto_correspondence, gt_correspondence, write_text  # noqa: E402
from o3dskin._io import atomic_output  # noqa: E402
from o3dskin.geometry import as_shape, clean  # noqa: E402
from o3dskin.posing import bone_role  # noqa: E402
from o3dskin.synth import Generator  # noqa: E402
from o3dskin.template import load_template  # noqa: E402
from o3dskin.weights import transfer_weights, weight_errors  # noqa: E402

KINDS = ("same", "remeshed", "cloud")
STYLES = ("apose", "relaxed", "raised", "action", "contact", "walk")
ROWS = ("p2p", "functional-raw", "functional", "coordinate", "refined", "refined+rest")








def bone_groups(names):
    roles = [bone_role(n) for n in names]
    hands = np.array([r in ("hand", "finger") for r in roles])
    torso = np.array([r in ("pelvis", "spine") for r in roles])
    return hands, torso


def run_methods(template, shape, corr, W_gt, bT, bS, rest_points, hands, torso):
    out = {}
    common = dict(basis_template=bT, basis_target=bS, return_info=True)
    for row in ROWS:
        method = "refined" if row.startswith("refined") else row
        kw = dict(common)
        if row == "functional-raw":
            kw["raw"] = True
        if row == "refined+rest":
            kw["rest_points"] = rest_points
        t0 = time.perf_counter()
        W, info = transfer_weights(template, shape, corr, method, **kw)
        dt = time.perf_counter() - t0
        e = weight_errors(W, W_gt)
        mse = e["mse_per_bone"]
        out[row] = dict(mse_mean=e["mse_mean"], mse_max=e["mse_max"], l1=e["l1"], acc=e["argmax_acc"], time=dt,
                        hands=float(mse[hands].mean()), torso=float(mse[torso].mean()),
                        worst_bone=int(np.argmax(mse)), rejected=info.get("rejected", 0) / W_gt.shape[0])
    return out


def table(results, maps, names, title: str | None = None) -> str:
    lines = [f"**{title}**", ""] if title else []
    lines += ["| kind | map | method | MSE×100 mean | MSE×100 max | hands MSE×100 | torso MSE×100 | argmax acc. "
              "| L1 / point | rejected | time (s) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for kind in KINDS:
        for mp in maps:
            rs = [r for r in results if r["kind"] == kind and r["map"] == mp]
            if not rs:
                continue
            for row in ROWS:
                v = [r["res"][row] for r in rs]
                mean = np.mean([x["mse_mean"] for x in v]) * 100
                mx = np.mean([x["mse_max"] for x in v]) * 100
                hands = np.mean([x["hands"] for x in v]) * 100
                torso = np.mean([x["torso"] for x in v]) * 100
                acc = np.mean([x["acc"] for x in v])
                l1 = np.mean([x["l1"] for x in v])
                rej = np.mean([x["rejected"] for x in v]) if row.startswith("refined") else float("nan")
                t = np.median([x["time"] for x in v])
                rj = f"{100 * rej:.1f}%" if np.isfinite(rej) else ""
                lines.append(f"| {kind} ({len(rs)}) | {mp} | {row} | {mean:.3f} | {mx:.2f} | {hands:.3f} | "
                             f"{torso:.3f} | {acc:.3f} | {l1:.3f} | {rj} | {t:.2f} |")
    return "\n".join(lines)


def time_60k(template, seed: int, cache: Path | None, k: int) -> str:
    gen = Generator(seed)
    c = gen.case(0, kind="cloud", style="action", n_points=60000, holes=0)
    sh = clean(as_shape(c.points))
    corr = auto_correspondence(template, sh, 0, cache)
    lines = [f"60k-point target: {sh.n_points} points after cleaning"]
    for label, cr in (("auto map", corr), ("GT map", gt_correspondence(c, sh, template))):
        for rep in range(2):  # first call may build template caches
            t0 = time.perf_counter()
            W, info = transfer_weights(template, sh, cr, "refined", return_info=True, max_influences=4)
            dt = time.perf_counter() - t0
        e = weight_errors(W, c.weights[sh.index_map])
        inp = info.get("inpaint", {})
        lines.append(f"refined ({label}): {dt:.3f} s, {info['rejected']} rejected points "
                     f"(band {inp.get('n_patch', 0)}), MSE×100 mean {e['mse_mean'] * 100:.3f}")
    t0 = time.perf_counter()
    transfer_weights(template, sh, corr, "p2p")
    lines.append(f"p2p: {time.perf_counter() - t0:.3f} s")
    lines.append(f"correspond(): {corr.info.get('t_total', float('nan')):.1f} s (uncached run)")
    lines.append(time_60k_poses(template, seed, cache))
    return "\n".join(lines)


def time_60k_poses(template, seed: int, cache: Path | None, n: int = 6) -> str:
    """The refined transfer on six 60k-point clouds, one per pose style (the end-to-end set of
    ``bench_rig.py --time60k``), with the automatic map: the time per target, its rejected points, its error."""
    gen = Generator(seed + 7)
    rows, times = [], []
    for i in range(n):
        c = gen.case(i, kind="cloud", style=STYLES[i % len(STYLES)], n_points=60000)
        sh = clean(as_shape(c.points))
        corr = auto_correspondence(template, sh, i, cache)
        transfer_weights(template, sh, corr, "refined", max_influences=4)  # template caches warm
        t0 = time.perf_counter()
        W, info = transfer_weights(template, sh, corr, "refined", return_info=True, max_influences=4)
        dt = time.perf_counter() - t0
        times.append(dt)
        e = weight_errors(W, c.weights[sh.index_map])
        rows.append(f"  {c.style:8s} {sh.n_points} points: {dt:.3f} s, {100 * info['rejected'] / sh.n_points:.0f}% "
                    f"rejected, MSE×100 mean {e['mse_mean'] * 100:.3f}")
    return (f"refined (auto map) on {n} 60k-point clouds, one per pose style: median {np.median(times):.3f} s "
            f"(max {np.max(times):.3f})\n" + "\n".join(rows))


FIG_BONES = ("upperarm_l", "hand_l", "spine_02", "thigh_r", "calf_r")
FIG_METHODS = ("p2p", "functional", "coordinate", "refined")


def make_figure(path: Path, template, seed: int, map_kind: str, cache: Path | None, k: int,
                index: int = 2, kind: str = "remeshed", style: str = "relaxed") -> None:
    """The seed's Figure 3: GT and each method's weights for a few bones as colour maps (headless Open3D)."""
    from PIL import Image, ImageDraw

    from o3dskin.view import auto_camera, render_frames, weight_colors

    gen = Generator(seed)
    c = gen.case(index, kind=kind, style=style, yaw=0.0, offset=np.zeros(3))
    sh = clean(as_shape(c.points, c.faces if len(c.faces) else None))
    W_gt = c.weights[sh.index_map]
    corr = gt_correspondence(c, sh, template) if map_kind == "GT" else auto_correspondence(template, sh, index, cache)
    bT = compute_basis(template.vertices, template.faces, k=k)
    bS = compute_basis(sh, k=k)
    Ws = {"GT": W_gt}
    for m in FIG_METHODS:
        Ws[m] = transfer_weights(template, sh, corr, m, basis_template=bT, basis_target=bS)
    cols = ["GT"] + list(FIG_METHODS)
    bones = [template.bone_names.index(b) for b in FIG_BONES]
    size = (220, 360)
    faces = sh.faces if sh.is_mesh else None
    cam = auto_camera(sh.points, size)
    frames = []  # one render per (bone, column): the colours change, the geometry does not
    for b in bones:
        for col in cols:
            frames.append(weight_colors(Ws[col], b))
    imgs = render_frames(np.repeat(sh.points[None], len(frames), axis=0), faces, colors=np.array(frames),
                         size=size, camera=cam, point_size=2.5)
    head, left = 28, 90
    W_img = Image.new("RGB", (left + size[0] * len(cols), head + size[1] * len(bones) + 24), "white")
    draw = ImageDraw.Draw(W_img)
    for j, col in enumerate(cols):
        label = col
        if col != "GT":
            e = weight_errors(Ws[col], W_gt)
            label = f"{col}  {e['mse_mean'] * 100:.3f}"
        draw.text((left + j * size[0] + 8, 8), label, fill="black")
    for i, b in enumerate(bones):
        draw.text((6, head + i * size[1] + size[1] // 2), template.bone_names[b], fill="black")
        for j in range(len(cols)):
            W_img.paste(Image.fromarray(imgs[i * len(cols) + j]), (left + j * size[0], head + i * size[1]))
    draw.text((6, head + size[1] * len(bones) + 6),
              f"{kind} target ({sh.n_points} points, style {style}), {map_kind} map, k={k}; column titles: "
              "MSE x100 mean over bones; colours: weight 0 (dark) -> 1 (yellow)", fill="black")
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path) as tmp:
        W_img.save(tmp)
    print(f"wrote {path}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=12, help="cases per kind")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--k", type=int, default=50, help="eigenfunctions of the bases")
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--no-auto", action="store_true", help="skip correspond(): GT map only")
    ap.add_argument("--general", action="store_true",
                    help="the automatic map even for targets with the template's triangulation (same-topology "
                         "cases are otherwise mapped vertex for vertex)")
    ap.add_argument("--cache", default=None, help="correspondence cache folder ('' = no cache)")
    ap.add_argument("--write", default=None, help="write the table into this markdown file")
    ap.add_argument("--time60k", action="store_true", help="only time the transfer on a 60k-point cloud")
    ap.add_argument("--figure", default=None, help="only render the Figure-3-style comparison into this .png")
    ap.add_argument("--figure-map", default="auto", choices=("auto", "GT"))
    a = ap.parse_args(argv)
    cache = (default_cache_dir() / "bench_weights") if a.cache is None else (Path(a.cache) if a.cache else None)
    tpl = load_template()
    if a.figure:
        make_figure(Path(a.figure), tpl, a.seed, a.figure_map, cache, a.k)
        return
    if a.time60k:
        print(time_60k(tpl, a.seed, cache, a.k))
        return
    kinds = [k for k in a.kinds.split(",") if k]
    gen = Generator(a.seed)
    hands, torso = bone_groups(tpl.bone_names)
    bT = compute_basis(tpl.vertices, tpl.faces, k=a.k)
    maps = ["GT"] + ([] if a.no_auto else ["auto"])
    results = []
    t_start = time.perf_counter()
    for kind in kinds:
        for i in range(a.n):
            c = gen.case(i, kind=kind, style=STYLES[i % len(STYLES)])
            sh = clean(as_shape(c.points, c.faces if len(c.faces) else None))
            W_gt = c.weights[sh.index_map]
            rest = c.rest_points[sh.index_map]
            bS = compute_basis(sh, k=a.k)
            for mp in maps:
                corr = gt_correspondence(c, sh, tpl) if mp == "GT" else \
                    auto_correspondence(tpl, sh, i, cache, shared_topology=not a.general)
                res = run_methods(tpl, sh, corr, W_gt, bT, bS, rest, hands, torso)
                results.append(dict(kind=kind, map=mp, style=c.style, i=i, res=res))
                msg = "  ".join(f"{r} {res[r]['mse_mean'] * 100:.3f}/{res[r]['mse_max'] * 100:.2f}" for r in ROWS)
                print(f"{kind:8s} {i:2d} {c.style:8s} {sh.n_points:6d} {mp:4s} {msg}  "
                      f"[{tpl.bone_names[res['refined']['worst_bone']]}]", flush=True)
    md = table(results, maps, tpl.bone_names)
    # the same, restricted to the targets where correspond() succeeded (its own point map gets >= 90% of the
    # dominant bones right): separates the weight transfer's behaviour from the map's gross failures
    if "auto" in maps:
        ok = {(r["kind"], r["style"], r["i"]) for r in results if r["map"] == "auto" and r["res"]["p2p"]["acc"] >= 0.9}
        sub = [r for r in results if (r["kind"], r["style"], r["i"]) in ok]
        counts = ", ".join(f"{k} {sum(1 for x in ok if x[0] == k)}/{a.n}" for k in kinds)
        md += "\n\n" + table(sub, maps, tpl.bone_names,
                              title=f"Targets where correspond() succeeded (auto p2p argmax accuracy >= 0.9: {counts})")
    print()
    print(md)
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s")
    if a.write:
        t60 = time_60k(tpl, a.seed, cache, a.k)
        print(t60)
        cmd = "python benchmarks/bench_weights.py " + " ".join(argv if argv is not None else sys.argv[1:])
        write_doc(Path(a.write), md + "\n\n**Transfer time on a 60k-point cloud** (refined, K = 4 influences; "
                  "`--time60k`):\n\n```\n" + t60 + "\n```", cmd.strip(), a)


def write_doc(path: Path, md: str, cmd: str, a) -> None:
    date = datetime.date.today().isoformat()
    text = f"""# Skinning-weight transfer benchmark (issue 4)

Command: `{cmd}` — {date}, 2 cores, no GPU.

{a.n} generated MakeHuman cases per kind (seed {a.seed}; pose styles cycled over {', '.join(STYLES)}),
template = the embedded MakeHuman body (game_engine rig, 53 bones), spectral bases with k = {a.k}
eigenfunctions. MSE×100 per bone = 100 × mean over the target's points of (w_pred − w_gt)² for that bone;
"mean" averages it over the 53 bones, "max" is the worst bone; both are then averaged over the cases (as the
seed's Table 1). "hands" / "torso": mean MSE×100 of the hand + finger bones / of the pelvis + spine bones.
"auto" = `o3dskin.correspondence.correspond`, "GT" = the generator's true correspondence (pose = the true
pose on the template's skeleton). `functional-raw` is scored on its raw, unclipped values; `refined+rest`
is the refined method with its second pass given the true rest-pose points (what issue 5 should deliver).
"rejected" = share of points the refined method rejected and inpainted. Time = the transfer alone (median
per case), bases excluded (they are the correspondence step's). The "auto" rows measure `correspond()` as it
was on that date; the second table keeps only the targets where it succeeded, to show the weight transfer itself.

Figure (the seed's Figure 3: the true weights and each method's for five bones on a remeshed target, automatic
map): `docs/figures/weights_methods.png` (`python benchmarks/bench_weights.py --figure docs/figures/weights_methods.png`).

{md}
"""
    write_text(path, text)


if __name__ == "__main__":
    main()
