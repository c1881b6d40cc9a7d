#!/usr/bin/env python3
"""Correspondence benchmark (issue 3): mean error (cm, template rest space), left/right-flipped fraction, time.

    python benchmarks/bench_correspondence.py [--n 12] [--seed 0]
    python benchmarks/bench_correspondence.py --million      # one 1M-point cloud: time and peak memory
    python benchmarks/bench_correspondence.py --million --million-cases 6   # and five other bodies and poses
    python benchmarks/bench_correspondence.py --wide         # 36 more hard cases: other seeds, contact/action/walk
    python benchmarks/bench_correspondence.py --general      # same-topology targets through the automatic map too
    python benchmarks/bench_correspondence.py --sparse       # the main set's clouds with 3k and 8k points (sparse scans)
    python benchmarks/bench_correspondence.py --jointed      # the main set's bodies cut into a jointed mannequin's parts
    python benchmarks/bench_correspondence.py --coarse       # the main set's remeshes with 600 and 900 vertices (low-poly)
    python benchmarks/bench_correspondence.py --dense        # the main set's remeshes with 40000 vertices (scan-sized)

Cases come from the ground-truth generator (same topology, remeshed, point clouds with noise and holes;
styles cycled, self-contact and walk frames included). A point counts as flipped when its mapped template point
is closer to the mirror image of its true point than to the true point itself.
"""
import argparse
import time

import numpy as np

from o3dskin.correspondence import correspond
from o3dskin.geometry import as_shape, clean
from o3dskin.synth import Generator
from o3dskin.template import load_template


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=12, help="cases per kind")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--million", action="store_true", help="only time one 1M-point cloud (and its peak memory)")
    ap.add_argument("--million-cases", type=int, default=1, help="with --million: this many 1M-point clouds")
    ap.add_argument("--wide", action="store_true",
                    help="36 other hard cases instead: seeds 0-5 (other cases than the main set's), self-contact clouds of 20k and 40k points, "
                         "action and walk clouds, remeshed self-contact and action")
    ap.add_argument("--general", action="store_true",
                    help="the automatic map even for targets with the template's triangulation (same-topology "
                         "cases are otherwise mapped vertex for vertex)")
    ap.add_argument("--sparse", action="store_true",
                    help="the main set's --n point-cloud cases instead, sampled with 3000 and with 8000 points")
    ap.add_argument("--jointed", action="store_true",
                    help="the main set's --n same-topology cases instead, each cut into 14 separate parts (a jointed "
                         "mannequin's: head, torso, upper arms, forearms, hands, thighs, shins, feet)")
    ap.add_argument("--dense", action="store_true",
                    help="the main set's --n remeshed cases instead, with 40000 vertices (scan-sized meshes)")
    ap.add_argument("--coarse", action="store_true",
                    help="the main set's --n remeshed cases instead, with 600 and with 900 vertices (low-poly meshes)")
    ap.add_argument("--hand-search", action="store_true",
                    help="correspond(..., hand_search=True), as rig() runs it (off by default in correspond())")
    ap.add_argument("--repeat", type=int, default=1,
                    help="time each case this many times (the same map each time) and report the fastest, with the "
                         "first run's time beside it: the machine's speed drifts by up to ~1.5x")
    a = ap.parse_args()
    tpl = load_template()
    if a.million:
        return million(tpl, a.seed, a.million_cases)
    styles = ["apose", "relaxed", "raised", "action", "contact", "walk"]
    if a.wide:
        plan = [(seed, 10 * seed + j, kind, style, n, j) for seed in range(6) for j, (kind, style, n) in
                enumerate([("cloud", "contact", 20000), ("cloud", "contact", 40000), ("cloud", "action", 30000),
                           ("remeshed", "contact", None), ("cloud", "walk", 25000), ("remeshed", "action", None)])]
    elif a.sparse:
        plan = [(a.seed, i, "cloud", styles[i % len(styles)], n, i) for n in (3000, 8000) for i in range(a.n)]
    elif a.dense:
        plan = [(a.seed, i, "remeshed", styles[i % len(styles)], 40000, i) for i in range(a.n)]
    elif a.coarse:
        plan = [(a.seed, i, "remeshed", styles[i % len(styles)], n, i) for n in (600, 900) for i in range(a.n)]
    elif a.jointed:
        plan = [(a.seed, i, "jointed", styles[i % len(styles)], None, i) for i in range(a.n)]
    else:
        plan = [(a.seed, i, kind, styles[i % len(styles)], None, i) for kind in ("same", "remeshed", "cloud")
                for i in range(a.n)]
    rows = []
    ref = clean(as_shape(tpl.vertices, tpl.faces))
    correspond(tpl, ref, shared_topology=False)  # warm the template's cached spectral data
    ref_times = [reference_time(tpl, ref)]  # the machine's speed now (it varies by up to ~1.5x within a day)
    for seed, i, kind, style, npts, cseed in plan:
        c = Generator(seed).case(i, kind=kind, style=style, n_points=npts) if kind != "remeshed" else \
            Generator(seed).case(i, kind=kind, style=style, n_vertices=npts)
        times = []
        for rep in range(max(1, a.repeat)):
            t0 = time.perf_counter()
            sh = clean(as_shape(c.points, c.faces if len(c.faces) else None))
            cor = correspond(tpl, sh, seed=cseed, shared_topology=not a.general, hand_search=a.hand_search)
            times.append(time.perf_counter() - t0)
            if rep == 0:
                first = cor.template_points
            elif not np.array_equal(cor.template_points, first):
                raise RuntimeError(f"{kind} {c.style}: a repeated run gave another map")
        dt = min(times)
        gt = c.template_points[sh.index_map]
        e = np.linalg.norm(cor.template_points - gt, axis=1)
        em = np.linalg.norm(cor.template_points - gt * np.array([-1.0, 1.0, 1.0]), axis=1)
        rows.append((kind, c.style, sh.n_points, e.mean() * 100, float(np.mean(em < e)), dt, times[0]))
        print(f"{kind:9s} {c.style:8s} {sh.n_points:6d} pts  err {e.mean()*100:6.2f} cm  "
              f"flipped {np.mean(em < e):5.2f}  {dt:5.1f} s" + (f" (first run {times[0]:.1f} s)" if len(times) > 1 else ""),
              flush=True)
    ref_times.append(reference_time(tpl, ref))
    print("\n| kind | cases | mean error (cm) | median case error (cm) | flipped targets (>50% points) | time / case (s, median) "
          "| time / case (s, max) |")
    print("|---|---|---|---|---|---|---|")
    groups = [(f"cloud {n // 1000}k", lambda x, n=n: x[0] == "cloud" and x[2] == n) for n in (3000, 8000)] \
        if a.sparse else [(f"remeshed, {n} vertices", lambda x, n=n: abs(x[2] - n) < 0.2 * n) for n in (600, 900)] \
        if a.coarse else [(k, lambda x, k=k: x[0] == k) for k in ("same", "remeshed", "cloud", "jointed")]
    for kind, sel in groups:
        r = [x for x in rows if sel(x)]
        if not r:
            continue
        err = np.array([x[3] for x in r])
        fl = np.array([x[4] for x in r])
        t = np.array([x[5] for x in r])
        print(f"| {kind} | {len(r)} | {err.mean():.2f} | {np.median(err):.2f} | {int(np.sum(fl > 0.5))} | {np.median(t):.1f} "
              f"| {t.max():.1f} |")
    t = np.array([x[5] for x in rows])
    if a.repeat > 1:
        t1 = np.array([x[6] for x in rows])
        print(f"\nfastest of {a.repeat} runs per case (the table); first runs alone: median {np.median(t1):.2f} s, "
              f"max {t1.max():.2f} s, {int(np.sum(t1 > 3.0))} over 3 s")
    print(f"\nall {len(rows)} cases: time median {np.median(t):.2f} s, max {t.max():.2f} s, {int(np.sum(t > 3.0))} over 3 s; "
          f"reference case (the template onto itself, automatic map) {ref_times[0]:.2f} s before and "
          f"{ref_times[1]:.2f} s after (the machine's speed)")


def reference_time(tpl, ref) -> float:
    """Wall time of a fixed workload: the template mapped onto itself by the automatic map (best of 2)."""
    ts = []
    for _ in range(2):
        t0 = time.perf_counter()
        correspond(tpl, ref, shared_topology=False)
        ts.append(time.perf_counter() - t0)
    return min(ts)


def million(tpl, seed: int, cases: int = 1) -> None:
    """1M-point clouds: time, peak memory and error; the first is the action cloud timed in every session, the
    next ``cases - 1`` the main set's next bodies and styles."""
    import resource

    styles = ["action", "relaxed", "raised", "action", "contact", "walk"]
    correspond(tpl, clean(as_shape(tpl.vertices, tpl.faces)), shared_topology=False)  # template caches
    errs = []
    for i in range(cases):
        c = Generator(seed).case(i, kind="cloud", style=styles[i % len(styles)], n_points=1_000_000)
        t0 = time.perf_counter()
        sh = clean(as_shape(c.points, None))
        t1 = time.perf_counter()
        cor = correspond(tpl, sh, seed=seed)
        t2 = time.perf_counter()
        e = np.linalg.norm(cor.template_points - c.template_points[sh.index_map], axis=1)
        errs.append(e.mean())
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
        # the forked helper's peak (the pages it shares with this process counted in both: an upper bound)
        child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2 ** 20
        print(f"1M-point cloud {i} ({c.style}, {sh.n_points} points after cleaning): clean {t1 - t0:.1f} s, "
              f"correspond {t2 - t1:.1f} s, total {t2 - t0:.1f} s, mean error {e.mean() * 100:.2f} cm, "
              f"confidence {cor.info['mean_confidence']:.3f}, peak memory so far {peak:.1f} GiB "
              f"(+ at most {child:.1f} GiB in the forked helper)", flush=True)
    if cases > 1:
        print(f"{cases} clouds: mean error {np.mean(errs) * 100:.2f} cm, median {np.median(errs) * 100:.2f} cm")


if __name__ == "__main__":
    main()
