#!/usr/bin/env python3
"""Hand search benchmark: `correspond(..., hand_search=True)` against the default on the generated clouds.

    python benchmarks/bench_hands.py [--n 12] [--seed 0] [--kind cloud] [--points N]

Per target: the skeleton's joint error (rig()'s default joints, the registration's, mm: mean and worst over the
skinned bones), the map's mean error (cm) and the correspondence's time, with and without the search; the table
averages them (the worst joint averaged over targets, as docs/benchmarks_rig.md does).
"""
import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from o3dskin.correspondence import correspond  # noqa: E402
from o3dskin.geometry import as_shape, clean  # noqa: E402
from o3dskin.rig import skeleton_joints  # noqa: E402
from o3dskin.synth import Generator  # noqa: E402
from o3dskin.template import load_template  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kind", default="cloud", choices=("cloud", "remeshed"))
    ap.add_argument("--points", type=int, default=None, help="clouds of this many points (e.g. 3000: sparse scans)")
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    tpl = load_template()
    styles = ("apose", "relaxed", "raised", "action", "contact", "walk")
    correspond(tpl, clean(as_shape(tpl.vertices, tpl.faces)), shared_topology=False)  # warm the caches
    res = {False: [], True: []}
    for i in range(a.n):
        c = Generator(a.seed).case(i, kind=a.kind, style=styles[i % len(styles)], n_points=a.points)
        sh = clean(as_shape(c.points, c.faces if len(c.faces) else None))
        skinned = np.asarray(c.weights.sum(0)).ravel() > 0
        line = f"{a.kind} {i:2d} {c.style:8s}"
        for hs in (False, True):
            t0 = time.perf_counter()
            cor = correspond(tpl, sh, seed=i, hand_search=hs)
            dt = time.perf_counter() - t0
            e = np.linalg.norm(skeleton_joints(tpl, sh, cor, "auto") - c.joints, axis=1)[skinned] * 1000
            m = np.linalg.norm(cor.template_points - c.template_points[sh.index_map], axis=1).mean() * 100
            res[hs].append((e.mean(), e.max(), m, dt))
            line += f" | {'search' if hs else 'default'}: joints {e.mean():5.1f} / {e.max():6.1f} mm, map {m:.2f} cm, {dt:.1f} s"
        print(line, flush=True)
    print("\n| hands | targets | joints mean (mm) | joints max (mm, mean of per-target worst) | map (cm) | time (s, median) |")
    print("|---|---|---|---|---|---|")
    for hs in (False, True):
        r = np.array(res[hs])
        print(f"| {'searched' if hs else 'default'} | {len(r)} | {r[:, 0].mean():.1f} | {r[:, 1].mean():.1f} | "
              f"{r[:, 2].mean():.2f} | {np.median(r[:, 3]):.1f} |")


if __name__ == "__main__":
    main()
