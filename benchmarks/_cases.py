"""Shared by the benchmark scripts: ground-truth and (disk-cached) automatic correspondences of generated cases."""
from __future__ import annotations

import hashlib
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from o3dskin._io import atomic_output  # noqa: E402
from o3dskin.correspondence import Correspondence, correspond  # noqa: E402

# arrays a cached correspondence keeps (C is the point map's and is rebuilt lazily from the bases)
CORR_FIELDS = ("p2p", "template_tri", "template_bary", "confidence", "pose", "trans", "template_points",
               "adapted_vertices", "scale", "registered_vertices", "registered_joints")

# the source the running process imported (a file edited during a long run must not key results of the old code)
_CODE = b"".join((REPO / "o3dskin" / f).read_bytes()
                 for f in ("correspondence.py", "fitting.py", "basis.py", "geometry.py", "skeleton_transfer.py")
                 if (REPO / "o3dskin" / f).exists())


def gt_correspondence(case, shape, template) -> Correspondence:
    """The generator's true map as a Correspondence (C is rebuilt from p2p where a method needs it)."""
    im = shape.index_map
    tri = case.template_tri[im]
    bary = case.template_bary[im]
    p2p = template.faces[tri, np.argmax(bary, 1)]
    return Correspondence(C=None, p2p=p2p, template_tri=tri, template_bary=bary, confidence=np.ones(len(im)),
                          pose=case.poses, trans=case.trans, template_points=case.template_points[im],
                          _template=template, _target=shape)


def corr_key(shape, seed: int, shared_topology: bool = True, hand_search: bool = False) -> str:
    h = hashlib.sha1(_CODE)
    h.update(np.ascontiguousarray(shape.points).tobytes())
    h.update(np.ascontiguousarray(shape.faces).tobytes())
    h.update(str(seed).encode() + (b"" if shared_topology else b"-general") + (b"-hands" if hand_search else b""))
    return h.hexdigest()[:20]


def auto_correspondence(template, shape, seed: int, cache: Path | None, shared_topology: bool = True,
                        hand_search: bool = False) -> Correspondence:
    """correspond() with a disk cache (``info['t_total']`` is the uncached run's time); ``shared_topology=False``:
    the automatic map even for targets with the template's triangulation; ``hand_search`` as rig() passes it."""
    path = None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        path = cache / f"corr-{corr_key(shape, seed, shared_topology, hand_search)}.npz"
        if path.exists():
            with np.load(path, allow_pickle=False) as z:
                fields = {k: z[k] for k in CORR_FIELDS}
                fields["scale"] = float(fields["scale"])
                corr = Correspondence(C=None, **fields, _template=template, _target=shape)
                corr.info = {"t_total": float(z["t_total"]), "cached": True}
            return corr
    t0 = time.perf_counter()
    corr = correspond(template, shape, seed=seed, shared_topology=shared_topology, hand_search=hand_search)
    dt = time.perf_counter() - t0
    corr.info.setdefault("t_total", dt)
    if path is not None:
        with atomic_output(path) as tmp:
            np.savez(tmp, **{k: np.asarray(getattr(corr, k)) for k in CORR_FIELDS}, t_total=dt)
    return corr


def write_text(path: Path, text: str) -> None:
    """Write a benchmark document atomically (its folder made if needed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path) as tmp:
        Path(tmp).write_text(text)
    print(f"wrote {path}")
