"""Anatomical pose parameters: joint angles within limits -> joint rotations.

The fitter searches this space, not free quaternions, so that fingers bend
only the ways fingers bend:
- index to little finger: MCP flexion and abduction (2 DoF), PIP and DIP
  flexion (1 DoF each); metacarpals stay rigid;
- thumb: CMC flexion, abduction and a limited axial twist (3 DoF), MCP
  flexion and abduction (2 DoF), IP flexion (1 DoF);
- the root: a free rotation (rotation vector) plus the wrist's translation.

Axes come from the rest skeleton, so the same code serves Anny and MANO and
both sides: flexion turns a bone towards the palm (-z in the model frame).

Parameter vector layout (P = 28): [root rotvec (3), translation (3),
thumb CMC (3), thumb MCP (2), thumb IP (1), then for index, middle, ring,
little: MCP flexion, MCP abduction, PIP, DIP].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vrmi.hand import lbs
from vrmi.hand.model import HandModel

NUM_PARAMS = 28
_DEG = np.pi / 180
# (low, high) in degrees, per finger DoF; abduction sign is mirrored per side.
_THUMB_LIMITS = [(-45, 60), (-40, 40), (-30, 30), (-30, 70), (-20, 20), (-25, 90)]
_FINGER_LIMITS = [(-30, 95), (-25, 25), (-5, 115), (-10, 90)]


@dataclass(frozen=True)
class Articulation:
    """Per-DoF joint, axis and limits, derived from one rest skeleton."""

    num_joints: int
    dof_joint: np.ndarray  # (D,) joint each finger DoF rotates, D = P - 6
    dof_axis: np.ndarray  # (D, 3) unit axis in the rest frame
    lower: np.ndarray  # (P,) radians (metres for the translation, +-inf)
    upper: np.ndarray  # (P,)
    root_joint: int
    _slots: tuple = field(init=False, repr=False)
    _skew: np.ndarray = field(init=False, repr=False)
    _skew2: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        slots: list[tuple[list[int], list[int]]] = []
        seen: dict[int, int] = {}
        for d, j in enumerate(self.dof_joint):
            k = seen.get(j, 0)
            seen[j] = k + 1
            if k == len(slots):
                slots.append(([], []))
            slots[k][0].append(j)
            slots[k][1].append(d)
        object.__setattr__(self, "_slots", tuple((np.array(j), np.array(d)) for j, d in slots))
        x, y, z = self.dof_axis.T
        o = np.zeros_like(x)
        skew = np.stack([o, -z, y, z, o, -x, -y, x, o], axis=-1).reshape(-1, 3, 3)
        object.__setattr__(self, "_skew", skew)
        object.__setattr__(self, "_skew2", skew @ skew)

    def local_rotmats(self, params: np.ndarray) -> np.ndarray:
        """(..., P) parameters -> (..., J, 3, 3) local joint rotations."""
        batch = params.shape[:-1]
        rot = np.broadcast_to(np.eye(3), batch + (self.num_joints, 3, 3)).copy()
        rot[..., self.root_joint, :, :] = lbs.rotvec_to_rotmat(params[..., 0:3])
        # Rodrigues with the fixed axes' cross-product matrices precomputed.
        angles = params[..., 6:, None, None]
        dof = np.eye(3) + np.sin(angles) * self._skew + (1 - np.cos(angles)) * self._skew2
        # A joint's DoFs are listed flexion first; composing R_later @ R_earlier
        # lets abduction swing the already-flexed bone, as the MCP does. Slot k
        # holds every joint's k-th DoF, so each slot is one batched matmul.
        for joints, dofs in self._slots:
            rot[..., joints, :, :] = dof[..., dofs, :, :] @ rot[..., joints, :, :]
        return rot

    @property
    def moving_joints(self) -> np.ndarray:
        """Joints whose rotation can differ from identity: all a pose stream sends."""
        return np.unique(np.concatenate([[self.root_joint], self.dof_joint]))

    def quats(self, params: np.ndarray) -> np.ndarray:
        """(..., P) -> (..., J, 4) local joint quaternions (x, y, z, w)."""
        return lbs.rotmat_to_quat(self.local_rotmats(params))

    def clip(self, params: np.ndarray) -> np.ndarray:
        return np.clip(params, self.lower, self.upper)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def build_articulation(model: HandModel) -> Articulation:
    """Axes and limits for one hand model, from its mean shape's rest pose.

    Fixing the axes to the mean shape keeps parameters and quaternions
    interchangeable whatever shape a recording is fitted with.
    """
    rest = model.rest(model.mean_shape())
    palm_normal = np.array([0.0, 0.0, -1.0])  # model frame: palm faces -z
    # Turning about the palm normal (-z) swings a right hand's fingers away from
    # its thumb (at -x); flip so positive abduction is towards the thumb on both sides.
    towards_thumb = -1.0 if model.side == "right" else 1.0
    joints, axes, limits = [], [], []
    for f in range(5):
        chain = model.finger_joints[f]
        # Bone directions from rotation centres (not keypoints, which may be offset).
        points = np.vstack([rest.joints[chain], rest.vertices[model.tip_vertices[f]]])
        bone_dirs = [_unit(points[i + 1] - points[i]) for i in range(3)]
        flex_axes = [_unit(np.cross(d, palm_normal - d * (d @ palm_normal))) for d in bone_dirs]
        if f == 0:
            d0 = bone_dirs[0]
            twist = d0
            abd0 = _unit(np.cross(flex_axes[0], d0))
            per_joint = [
                (chain[0], [flex_axes[0], abd0 * towards_thumb, twist]),
                (chain[1], [flex_axes[1], _unit(np.cross(flex_axes[1], bone_dirs[1])) * towards_thumb]),
                (chain[2], [flex_axes[2]]),
            ]
            lims = _THUMB_LIMITS
        else:
            abd = _unit(np.cross(flex_axes[0], bone_dirs[0])) * towards_thumb
            per_joint = [(chain[0], [flex_axes[0], abd]), (chain[1], [flex_axes[1]]),
                         (chain[2], [flex_axes[2]])]
            lims = _FINGER_LIMITS
        for joint, joint_axes in per_joint:
            for a in joint_axes:
                joints.append(joint)
                axes.append(a)
        limits += lims
    lim = np.asarray(limits, dtype=float) * _DEG
    big = np.full(6, np.inf)
    lower = np.concatenate([[-np.inf] * 3, -big[:3], lim[:, 0]])
    upper = np.concatenate([[np.inf] * 3, big[:3], lim[:, 1]])
    root = int(np.flatnonzero(model.parents < 0)[0])
    return Articulation(model.num_joints, np.asarray(joints), np.asarray(axes), lower, upper, root)
