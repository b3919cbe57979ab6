"""Joint angles in the clinical convention, per frame, from a fitted hand.

The fit solves for anatomical angles within limits (hand/articulation.py) and a session keeps
the joint rotations they make; this module reads the angles back out of those rotations, so
any pose (fitted or true) is measured the same way:

1. Chain the session's local rotations (quaternions) through the hand model's forward
   kinematics: each joint's rotation and position in camera space.
2. Decompose each finger joint's local rotation on the articulation's own axes (flexion
   first, then abduction, then the thumb's axial turn, the order the articulation composes
   them in): the angle per degree of freedom, 0 at the model's rest (straight) pose.
3. Turn the articulation's signs into the clinical ones: flexion positive and
   hyperextension negative; MCP abduction positive away from the middle finger (the middle
   finger's own: radial deviation positive); thumb CMC abduction positive away from the
   index; opposition positive when the first metacarpal turns its pad towards the fingers.
4. Confidence per value in [0, 1]: the detector's hand score, times how squarely the joint's
   motion faces the camera (foreshortening), 0 for a lost frame. A joint turns about its
   axis, so its motion lies in the plane normal to that axis: the plane is seen face-on
   when the axis lies along the camera ray to the joint and edge-on (the motion all in
   depth, which one camera cannot see) when the axis is across the ray. The factor is
   |cos| of the angle between the camera ray and the rotation axis (for flexion: the normal
   of the plane the two bones span). A session does not record occlusion, so it is not in
   the confidence (docs/measures.md says so).
5. A value at the fit's joint limit (within AT_LIMIT_DEG) is the solver's bound, not a
   measurement: the fit wanted to go further (or the joint really does, beyond the model's
   range), so its confidence is cut to AT_LIMIT_FACTOR of itself. Limits within
   STRAIGHT_DEG of 0 (PIP -5, DIP -10) are left alone: a straight finger rests there.

The wrist: a session holds the hand's rotation relative to the camera, not to the forearm,
and the 21 keypoints have no forearm point, so no wrist flexion or deviation is defined.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from vrmi.hand import HandModel, HandShape, lbs
from vrmi.hand.articulation import Articulation
from vrmi.records import AngleFrame, PoseFrame

# Index of each finger DoF in the articulation's 22 (its parameter vector less the root's 6).
_FINGER_NAMES = ("index", "middle", "ring", "little")
# Articulation abduction is positive towards the thumb: flip the ring and little fingers so
# abduction is away from the middle finger, as a goniometer reads it.
_ABDUCTION_SIGN = {"index": 1.0, "middle": 1.0, "ring": -1.0, "little": -1.0}


@dataclass(frozen=True)
class AngleSpec:
    """One measured angle: its name, the finger, the articulation DoF and the clinical sign."""

    name: str  # e.g. "index_pip_flexion"
    finger: str  # thumb, index, middle, ring, little
    joint: str  # cmc, mcp, pip, dip, ip
    motion: str  # flexion, abduction, opposition
    dof: int  # 0..21, the articulation's finger DoF
    sign: float  # clinical = sign * articulation angle


def _specs() -> tuple[AngleSpec, ...]:
    specs = [
        AngleSpec("thumb_cmc_flexion", "thumb", "cmc", "flexion", 0, 1.0),
        AngleSpec("thumb_cmc_abduction", "thumb", "cmc", "abduction", 1, 1.0),
        # The articulation's positive twist turns the pad away from the fingers.
        AngleSpec("thumb_cmc_opposition", "thumb", "cmc", "opposition", 2, -1.0),
        AngleSpec("thumb_mcp_flexion", "thumb", "mcp", "flexion", 3, 1.0),
        AngleSpec("thumb_mcp_abduction", "thumb", "mcp", "abduction", 4, 1.0),
        AngleSpec("thumb_ip_flexion", "thumb", "ip", "flexion", 5, 1.0),
    ]
    for f, name in enumerate(_FINGER_NAMES):
        o = 6 + 4 * f
        specs += [
            AngleSpec(f"{name}_mcp_flexion", name, "mcp", "flexion", o, 1.0),
            AngleSpec(f"{name}_mcp_abduction", name, "mcp", "abduction", o + 1, _ABDUCTION_SIGN[name]),
            AngleSpec(f"{name}_pip_flexion", name, "pip", "flexion", o + 2, 1.0),
            AngleSpec(f"{name}_dip_flexion", name, "dip", "flexion", o + 3, 1.0),
        ]
    return tuple(specs)


ANGLES: tuple[AngleSpec, ...] = _specs()
ANGLE_NAMES: tuple[str, ...] = tuple(s.name for s in ANGLES)
AT_LIMIT_DEG = 1.5
AT_LIMIT_FACTOR = 0.25
STRAIGHT_DEG = 15.0
_SIGNS = np.array([s.sign for s in ANGLES])
_DOFS = np.array([s.dof for s in ANGLES])


@dataclass(frozen=True)
class PosedHand:
    """A recording's hand posed in camera space (N frames, J joints); NaN where lost."""

    local: np.ndarray  # (N, J, 3, 3) local joint rotations (identity where lost)
    rotations: np.ndarray  # (N, J, 3, 3) joint rotations, model frame -> camera
    joints: np.ndarray  # (N, J, 3) joint positions, camera space, metres
    keypoints: np.ndarray  # (N, 21, 3) the 21 keypoints, camera space, metres
    tracked: np.ndarray  # (N,) bool: a pose for the frame


def pose_hand(model: HandModel, shape: HandShape, quats: np.ndarray, translations: np.ndarray) -> PosedHand:
    """Step 1. quats: (N, J, 4) local rotations (x, y, z, w), NaN rows for lost frames;
    translations: (N, 3) wrist positions, camera space, metres."""
    tracked = np.isfinite(quats).all(axis=(1, 2)) & np.isfinite(translations).all(axis=1)
    q = np.where(tracked[:, None, None], quats, np.array([0.0, 0.0, 0.0, 1.0]))
    local = lbs.quat_to_rotmat(q)
    rest = model.rest(shape)
    rots, pos = lbs.forward_kinematics(local, rest.joints, model.parents)
    kp = lbs.transform_attached(rots, pos, rest.joints, rest.keypoints, model.keypoint_joints)
    t = np.where(tracked[:, None], translations, 0.0)[:, None, :]
    lost = ~tracked[:, None, None]
    return PosedHand(local, rots, np.where(lost, np.nan, pos + t), np.where(lost, np.nan, kp + t), tracked)


def _joint_bases(art: Articulation) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Per articulated joint: (joint, its DoFs in order, a right-handed basis whose first
    columns are those DoFs' axes)."""
    out = []
    for joint in dict.fromkeys(art.dof_joint.tolist()):
        dofs = np.flatnonzero(art.dof_joint == joint)
        axes = list(art.dof_axis[dofs])
        if len(axes) == 1:  # complete a single axis with any perpendicular pair
            helper = np.eye(3)[np.argmin(np.abs(axes[0]))]
            axes.append(np.cross(axes[0], helper) / np.linalg.norm(np.cross(axes[0], helper)))
        if len(axes) == 2:
            axes.append(np.cross(axes[0], axes[1]))
        out.append((joint, dofs, np.stack(axes, axis=1)))
    return out


def articulation_angles(art: Articulation, local: np.ndarray) -> np.ndarray:
    """Step 2. local: (N, J, 3, 3) local joint rotations -> (N, 22) articulation angles, radians.

    The articulation composes a joint's DoFs as R = R_3 R_2 R_1 about axes fixed in the
    parent's frame; in a basis of those axes that is scipy's extrinsic "xyz" Euler order.
    A basis that comes out left-handed gets its third axis flipped, and that angle's sign.
    """
    n = local.shape[0]
    out = np.zeros((n, len(art.dof_joint)))
    for joint, dofs, basis in _joint_bases(art):
        flip = np.linalg.det(basis) < 0
        b = basis * np.array([1.0, 1.0, -1.0 if flip else 1.0])
        in_basis = np.einsum("ab,nbc,cd->nad", b.T, local[:, joint], b)
        euler = Rotation.from_matrix(in_basis).as_euler("xyz")
        if flip:
            euler[:, 2] *= -1
        out[:, dofs] = euler[:, : len(dofs)]
    return out


def clinical_angles(art: Articulation, hand: PosedHand) -> np.ndarray:
    """Steps 2-3: (N, 22) clinical angles in degrees, in ANGLES' order; NaN where lost."""
    deg = np.degrees(articulation_angles(art, hand.local))[:, _DOFS] * _SIGNS
    return np.where(hand.tracked[:, None], deg, np.nan)


def view_factors(art: Articulation, model: HandModel, hand: PosedHand) -> np.ndarray:
    """Step 4's foreshortening: (N, 22) |cos| of the angle between the camera ray to each
    joint and its rotation axis in camera space (1: motion face-on, 0: all in depth); 0 where lost."""
    joint = art.dof_joint[_DOFS]
    parent = model.parents[joint]
    # The axes are fixed in the parent joint's frame (the DoFs compose extrinsically).
    axes = np.einsum("nkab,kb->nka", hand.rotations[:, parent], art.dof_axis[_DOFS])
    rays = hand.joints[:, joint]
    rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    cos = np.abs(np.einsum("nka,nka->nk", axes, rays))
    return np.where(hand.tracked[:, None], np.nan_to_num(cos), 0.0)


def clinical_limits(art: Articulation) -> np.ndarray:
    """(22, 2) the fit's (lowest, highest) value of each angle, clinical degrees."""
    lims = np.degrees(np.stack([art.lower[6:][_DOFS], art.upper[6:][_DOFS]], axis=1)) * _SIGNS[:, None]
    return np.sort(lims, axis=1)


def at_limit(angles: np.ndarray, limits: np.ndarray) -> np.ndarray:
    """(N, 22) clinical degrees, (22, 2) from clinical_limits -> (N, 22) bool: at a limit
    that is not near straight."""
    far = np.where(np.abs(limits) >= STRAIGHT_DEG, limits, np.nan)
    with np.errstate(invalid="ignore"):
        return (np.abs(angles - far[:, 0]) < AT_LIMIT_DEG) | (np.abs(angles - far[:, 1]) < AT_LIMIT_DEG)


def confidences(scores: np.ndarray, view: np.ndarray, pinned: np.ndarray) -> np.ndarray:
    """Steps 4-5. scores: (N,) the detector's hand score per frame (0 when lost); view: (N, 22)
    from view_factors; pinned: (N, 22) from at_limit -> (N, 22) confidence in [0, 1]."""
    conf = np.nan_to_num(scores)[:, None] * view * np.where(pinned, AT_LIMIT_FACTOR, 1.0)
    return np.clip(conf, 0.0, 1.0)


@dataclass(frozen=True)
class HandAngles:
    """A recording's angles and their confidence (N frames, 22 angles in ANGLES' order)."""

    hand: PosedHand
    degrees: np.ndarray  # (N, 22) clinical degrees, NaN where lost
    confidence: np.ndarray  # (N, 22) in [0, 1]
    pinned: np.ndarray  # (N, 22) bool: at the fit's joint limit


def hand_angles(model: HandModel, art: Articulation, shape: HandShape, quats: np.ndarray,
                translations: np.ndarray, scores: np.ndarray) -> HandAngles:
    """Steps 1-5, the one computation of the angles (vrmi measure, vrmi process's /vrmi/angles
    channel, the clinic's live fit). quats: (N, J, 4), NaN rows where lost; translations: (N, 3)
    metres; scores: (N,) the detector's hand score; art: build_articulation(model)."""
    hand = pose_hand(model, shape, quats, translations)
    degrees = clinical_angles(art, hand)
    pinned = at_limit(degrees, clinical_limits(art))
    conf = confidences(np.where(hand.tracked, scores, 0.0), view_factors(art, model, hand), pinned)
    return HandAngles(hand, degrees, conf, pinned)


def angle_frames(model: HandModel, art: Articulation, shape: HandShape,
                 frames: Sequence[PoseFrame]) -> list[AngleFrame]:
    """Each frame's angles as a session's /vrmi/angles channel (and a live take) stores them."""
    if not frames:
        return []
    n = model.num_joints
    quats = np.stack([f.quats if f.quats is not None else np.full((n, 4), np.nan) for f in frames])
    trans = np.stack([f.translation if f.translation is not None else np.full(3, np.nan) for f in frames])
    a = hand_angles(model, art, shape, quats, trans, np.array([f.confidence for f in frames]))
    return [AngleFrame(f.index, f.time_s, ANGLE_NAMES, a.degrees[i] if a.hand.tracked[i] else None,
                       a.confidence[i]) for i, f in enumerate(frames)]
