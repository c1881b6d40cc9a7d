"""Test helper: a RiggedTarget built from a synth case's ground truth (no rigging involved)."""
from __future__ import annotations

import numpy as np

from o3dskin.rig import RiggedTarget
from o3dskin.synth import Generator


def gt_rig(seed: int = 0, index: int = 0, kind: str = "cloud", **case_kw) -> tuple[RiggedTarget, object]:
    """(rig, case): the case's true weights, rest points, joints and pose as a RiggedTarget."""
    gen = Generator(seed)
    case = gen.case(index, kind=kind, **case_kw)
    sk = gen.model.template(**case.shape).skeleton
    rig = RiggedTarget(points=case.points, faces=case.faces, weights=case.weights, bone_names=case.bone_names,
                       parents=case.parents, joints=case.joints, rest_points=case.rest_points,
                       rest_joints=case.rest_joints, pose=case.poses, trans=case.trans,
                       template_points=case.template_points, confidence=np.ones(case.n_points),
                       rest_tails=sk.tails, rest_frames=sk.frames, template="makehuman/game_engine")
    return rig, case


def gt_corr(case, shape=None, template=None, *, with_pose: bool = False):
    """The generator's true correspondence as a Correspondence (so a test tests the transfer, not the map).

    ``shape``: the cleaned target (arrays follow its point order; default: the case's own order); ``template``:
    also fill ``p2p`` (each point's nearest triangle corner); ``with_pose``: carry the case's true pose."""
    from o3dskin.correspondence import Correspondence

    im = np.arange(case.n_points) if shape is None else shape.index_map
    tri, bary = case.template_tri[im], case.template_bary[im]
    p2p = None if template is None else template.faces[tri, np.argmax(bary, 1)]
    return Correspondence(C=None, p2p=p2p, template_tri=tri, template_bary=bary, confidence=np.ones(len(im)),
                          pose=case.poses if with_pose else None, trans=case.trans if with_pose else None,
                          template_points=case.template_points[im])
