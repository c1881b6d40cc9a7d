"""Natural pose sampler with joint limits (for data augmentation and the ground-truth generator).

Poses are built from anatomical angles and returned in the library convention (axis-angle per bone,
relative to the parent, in the rest pose's world axes):

* ball joints (hips, shoulders, spine, neck, head, clavicles, wrists, ankles) use world axes of the rest pose:
  ``flex`` about the lateral axis (limbs forward / spine bends forward), ``abd`` about the frontal axis (limbs
  away from the midline / spine bends sideways), ``twist`` about the bone;
* hinges (knees, elbows, finger joints) bend about the bone's own local X axis, in one direction only.

Bones are recognised by role from their names (game_engine, cmu_mb and mixamo names, and common others), so the
sampler works on any human template whose bone names follow a usual convention.
"""
from __future__ import annotations

import re

import numpy as np

from .skeleton import Skeleton, axis_angle_to_matrix, matrix_to_axis_angle

STYLES = ("apose", "relaxed", "raised", "action", "contact", "walk")

# role -> limits in degrees: dict(flex=(lo, hi), abd=(lo, hi), twist=(lo, hi)) or dict(hinge=(lo, hi), twist=...)
LIMITS: dict[str, dict[str, tuple[float, float]]] = {
    "pelvis": dict(flex=(-10, 25), abd=(-8, 8), twist=(-15, 15)),
    "spine": dict(flex=(-12, 25), abd=(-12, 12), twist=(-15, 15)),
    "neck": dict(flex=(-25, 35), abd=(-20, 20), twist=(-40, 40)),
    "head": dict(flex=(-20, 25), abd=(-15, 15), twist=(-30, 30)),
    "clavicle": dict(flex=(-10, 15), abd=(-10, 20), twist=(0, 0)),
    "upperarm": dict(flex=(-40, 140), abd=(-45, 120), twist=(-50, 50)),
    "forearm": dict(hinge=(0, 140), twist=(-50, 50)),
    "hand": dict(flex=(-45, 45), abd=(-25, 25), twist=(0, 0)),
    "thigh": dict(flex=(-20, 100), abd=(-15, 40), twist=(-30, 30)),
    "shin": dict(hinge=(0, 135), twist=(0, 0)),
    "foot": dict(flex=(-25, 35), abd=(-12, 12), twist=(0, 0)),
    "toe": dict(hinge=(-20, 30), twist=(0, 0)),
    "finger": dict(hinge=(0, 50), twist=(0, 0)),
}

_ROLE_PATTERNS = [
    ("finger", r"(thumb|index|middle|ring|pinky|finger|hand.*\d|lthumb|rthumb)"),
    ("toe", r"(ball|toe)"),
    ("foot", r"(foot|ankle)"),
    ("shin", r"(calf|shin|lowerleg|lower_leg|knee|^(left|right)leg$|:(left|right)leg$|leftleg$|rightleg$)"),
    ("thigh", r"(thigh|upleg|upperleg|upper_leg)"),
    ("forearm", r"(lowerarm|forearm|lower_arm)"),
    ("upperarm", r"(upperarm|upper_arm|^(left|right)arm$|:(left|right)arm$|leftarm$|rightarm$)"),
    ("hand", r"(hand|wrist)"),
    ("clavicle", r"(clavicle|shoulder|collar)"),
    ("head", r"head"),
    ("neck", r"neck"),
    ("spine", r"(spine|lowerback|chest|abdomen|torso)"),
    ("pelvis", r"(pelvis|hips?$|:hips$)"),
]


def bone_role(name: str) -> str | None:
    """Anatomical role of a bone from its name (None for roots / unknown bones, which stay fixed)."""
    n = name.lower()
    if n in ("root",) or n.endswith("hipjoint"):
        return None
    for role, pat in _ROLE_PATTERNS:
        if re.search(pat, n):
            return role
    return None


def bone_side(head_x: float, tol: float = 0.03) -> float:
    """+1 for the character's left (+X), -1 for its right, 0 near the midline (rest pose, library frame)."""
    return float(np.sign(head_x)) if abs(head_x) > tol else 0.0


def bone_parts(skeleton: Skeleton) -> np.ndarray:
    """(B,) body part of each bone: ``head`` (neck and head), ``arm_l``/``arm_r`` (upper arm and forearm),
    ``hand_l``/``hand_r`` (hand and fingers), ``leg_l``/``leg_r`` (thigh to toes) or ``torso`` (the rest)."""
    kind = {"neck": "head", "head": "head", "upperarm": "arm", "forearm": "arm", "hand": "hand", "finger": "hand",
            "thigh": "leg", "shin": "leg", "foot": "leg", "toe": "leg"}
    out = []
    for q, nm in enumerate(skeleton.names):
        k = kind.get(bone_role(nm) or "", "torso")
        out.append(k if k in ("head", "torso") else f"{k}_{'l' if bone_side(skeleton.heads[q, 0]) > 0 else 'r'}")
    return np.array(out)


class PoseSampler:
    """Builds and samples poses for one skeleton: ``PoseSampler(template.skeleton).sample(rng, "action")``."""

    def __init__(self, skeleton: Skeleton):
        self.skeleton = skeleton
        self.roles = [bone_role(n) for n in skeleton.names]
        self.sides = np.array([bone_side(x) for x in 0.5 * (skeleton.heads[:, 0] + skeleton.tails[:, 0])])
        d = skeleton.tails - skeleton.heads
        self.dirs = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        self._by_role: dict[str, list[int]] = {}
        for q, r in enumerate(self.roles):
            if r is not None:
                self._by_role.setdefault(r, []).append(q)

    def bones(self, role: str, side: float | None = None) -> list[int]:
        out = self._by_role.get(role, [])
        return [q for q in out if side is None or self.sides[q] == side]

    # ------------------------------------------------------------------ angles -> pose
    def joint_rotation(self, q: int, flex=0.0, abd=0.0, twist=0.0, hinge=0.0) -> np.ndarray:
        """World-axes rotation matrix of bone q for anatomical angles in degrees (clipped to its limits)."""
        role = self.roles[q]
        lim = LIMITS.get(role, {}) if role else {}

        def clip(v, key):
            lo, hi = lim.get(key, (0.0, 0.0))
            return np.radians(np.clip(v, lo, hi))

        side = self.sides[q] if self.sides[q] != 0 else 1.0
        R = np.eye(3)
        if "hinge" in lim:
            R = axis_angle_to_matrix(self.skeleton.frames[q][:, 0] * clip(hinge, "hinge"))
        else:
            down = self.dirs[q][1] < 0  # limbs hanging down flex forward about -X
            fx = -1.0 if down else 1.0
            R = axis_angle_to_matrix(np.array([fx * clip(flex, "flex"), 0, 0])) @ R
            R = axis_angle_to_matrix(np.array([0, 0, side * clip(abd, "abd") * (1.0 if down else -1.0)])) @ R
        if lim.get("twist", (0, 0)) != (0, 0):
            R = R @ axis_angle_to_matrix(self.dirs[q] * side * clip(twist, "twist"))
        return R

    def pose_from_angles(self, angles: dict[int, dict[str, float]], root_rotation=None) -> np.ndarray:
        """(B, 3) axis-angle pose from {bone index: {flex, abd, twist, hinge}} in degrees."""
        # angles are relative to the parent: in the library convention that is the bone's own rotation
        R = np.tile(np.eye(3), (self.skeleton.n_bones, 1, 1))
        for q, a in angles.items():
            R[q] = self.joint_rotation(q, **a)
        if root_rotation is not None:
            R[0] = np.asarray(root_rotation) @ R[0]
        return matrix_to_axis_angle(R)

    # ------------------------------------------------------------------ sampling
    def sample(self, rng: np.random.Generator, style: str = "action") -> np.ndarray:
        """One random natural pose (B, 3) of the given style (see ``STYLES``; 'walk' needs a clip, use
        :func:`o3dskin.synth` which takes frames of the shipped walk)."""
        if style not in STYLES or style == "walk":
            raise ValueError(f"unknown pose style {style!r}; choose one of {', '.join(s for s in STYLES if s != 'walk')}")
        u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731
        A: dict[int, dict[str, float]] = {}

        def put(role, side=None, **kw):
            for q in self.bones(role, side):
                A.setdefault(q, {}).update({k: (v() if callable(v) else v) for k, v in kw.items()})

        # a little life everywhere
        for role in ("spine", "neck", "head", "pelvis"):
            put(role, flex=lambda: u(-5, 8), abd=lambda: u(-4, 4), twist=lambda: u(-5, 5))
        put("finger", hinge=lambda: u(0, 25))
        put("hand", flex=lambda: u(-15, 15), abd=lambda: u(-10, 10))
        put("forearm", hinge=lambda: u(2, 15), twist=lambda: u(-10, 10))
        put("shin", hinge=lambda: u(0, 8))
        if style == "apose":
            pass
        elif style == "relaxed":
            for s in (1.0, -1.0):
                put("upperarm", s, abd=u(-45, -25), flex=u(-10, 20), twist=u(-20, 20))
                put("forearm", s, hinge=u(5, 40))
                put("thigh", s, flex=u(-5, 10), abd=u(-5, 8))
        elif style == "raised":
            for s in (1.0, -1.0):
                put("upperarm", s, abd=u(60, 120), flex=u(-20, 50), twist=u(-30, 30))
                put("forearm", s, hinge=u(0, 70))
                put("clavicle", s, abd=u(5, 20))
                put("thigh", s, flex=u(-5, 15), abd=u(-5, 15))
        elif style == "action":
            kind = rng.choice(["stride", "crouch", "kick", "reach", "twist"])
            s = float(rng.choice([1.0, -1.0]))
            if kind == "stride":
                amp = u(15, 45)
                put("thigh", s, flex=amp, abd=u(-5, 8))
                put("thigh", -s, flex=-u(5, 20), abd=u(-5, 8))
                put("shin", s, hinge=u(5, 40))
                put("shin", -s, hinge=u(10, 70))
                put("upperarm", s, flex=-u(10, 40), abd=u(-40, -15))
                put("upperarm", -s, flex=u(10, 50), abd=u(-40, -15))
                put("forearm", hinge=lambda: u(20, 90))
            elif kind == "crouch":
                k = u(40, 100)
                put("thigh", flex=lambda: k * u(0.8, 1.0), abd=lambda: u(0, 20))
                put("shin", hinge=lambda: min(135, k * u(1.2, 1.5)))
                put("foot", flex=lambda: u(-20, 10))
                put("spine", flex=lambda: u(5, 20))
                put("upperarm", flex=lambda: u(20, 80), abd=lambda: u(-30, 10))
                put("forearm", hinge=lambda: u(10, 100))
            elif kind == "kick":
                put("thigh", s, flex=u(50, 95), abd=u(0, 25))
                put("shin", s, hinge=u(0, 60))
                put("thigh", -s, flex=u(-10, 5))
                put("upperarm", abd=lambda: u(0, 60), flex=lambda: u(-30, 40))
                put("forearm", hinge=lambda: u(10, 90))
                put("spine", flex=lambda: u(-10, 5), abd=lambda: u(-8, 8))
            elif kind == "reach":
                put("upperarm", s, flex=u(60, 140), abd=u(-10, 60), twist=u(-40, 40))
                put("forearm", s, hinge=u(0, 40))
                put("upperarm", -s, flex=u(-30, 60), abd=u(-40, 40))
                put("forearm", -s, hinge=u(0, 120))
                put("spine", flex=lambda: u(0, 20), abd=lambda: u(-10, 10), twist=lambda: u(-12, 12))
                put("thigh", flex=lambda: u(-10, 20), abd=lambda: u(0, 15))
            else:  # twist
                put("spine", twist=lambda: s * u(8, 15), flex=lambda: u(-5, 10))
                put("neck", twist=lambda: s * u(10, 35))
                put("upperarm", flex=lambda: u(-30, 90), abd=lambda: u(-30, 70), twist=lambda: u(-40, 40))
                put("forearm", hinge=lambda: u(10, 120), twist=lambda: u(-40, 40))
                put("thigh", flex=lambda: u(-10, 30), abd=lambda: u(0, 20))
                put("shin", hinge=lambda: u(0, 40))
        elif style == "contact":
            # hands on the thighs: arms down along the body; the generator closes the gap (see synth.contact_pose)
            for s in (1.0, -1.0):
                put("upperarm", s, abd=-45.0, flex=u(0, 10), twist=u(-10, 10))
                put("forearm", s, hinge=u(0, 15))
                put("hand", s, flex=u(-10, 10), abd=u(-5, 5))
            put("spine", flex=lambda: u(0, 12))
        return self.pose_from_angles(A)
