"""The hand model every stage shares: plain arrays, MANO-like.

A HandModel is built once (from Anny or MANO) and cached; posing it needs only
numpy (see lbs.py). Keypoints follow the 21-point order used by MediaPipe and
the MANO-based datasets (FreiHAND, HO-3D): wrist, then thumb CMC, MCP, IP, tip,
then index, middle, ring and little finger MCP, PIP, DIP, tip.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vrmi.hand import lbs

KEYPOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "little_mcp", "little_pip", "little_dip", "little_tip",
)  # fmt: skip
FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")
# Bones between keypoints, for drawing and for bone-length statistics.
KEYPOINT_BONES: tuple[tuple[int, int], ...] = tuple(
    pair
    for f in range(5)
    for pair in ((0, 1 + 4 * f),) + tuple((1 + 4 * f + i, 2 + 4 * f + i) for i in range(3))
)


@dataclass(frozen=True)
class HandShape:
    """One person's hand: shape coefficients and a uniform metric scale."""

    betas: np.ndarray  # (B,) shape coefficients, ~N(0, 1) over the model's population
    scale: float = 1.0  # uniform scale about the wrist


@dataclass(frozen=True)
class RestHand:
    """A shaped hand at rest (identity rotations), model frame, metres."""

    vertices: np.ndarray  # (V, 3)
    joints: np.ndarray  # (J, 3)
    keypoints: np.ndarray  # (21, 3)


@dataclass(frozen=True, eq=False)
class HandModel:
    """A skinned, UV-mapped parametric hand in metres, wrist at the origin.

    The model frame: +y from the wrist towards the middle finger, +z out of the
    back of the hand, +x completing a right-handed frame.
    """

    name: str  # "anny" or "mano"
    side: str  # "right" or "left"
    v_template: np.ndarray  # (V, 3) rest vertices of the mean shape
    shapedirs: np.ndarray  # (V, 3, B) vertex offset per unit shape coefficient
    j_template: np.ndarray  # (J, 3) rest joint positions (rotation centres)
    j_shapedirs: np.ndarray  # (J, 3, B)
    faces: np.ndarray  # (F, 3) int32 triangles, counter-clockwise from outside
    uvs: np.ndarray  # (V, 2) float32 texture coordinates, glTF convention (v down)
    weights: np.ndarray  # (V, J) float32 skinning weights, rows sum to 1
    parents: np.ndarray  # (J,) int32, parents[j] < j, -1 for the root
    joint_names: tuple[str, ...]
    # (5, 3) joints of the three articulated bones of each finger, thumb first:
    # their rest positions are keypoints 1-3 of that finger.
    finger_joints: np.ndarray
    tip_vertices: np.ndarray  # (5,) vertex at each fingertip, keypoint 4 of its finger
    wrist_joint: int = 0  # joint whose position is keypoint 0 (the wrist)
    # (21, 3) rest-frame offset of each keypoint from its joint (or tip vertex), for
    # the mean-size hand: where a rig's rotation centres differ from the
    # anatomical landmarks the keypoint detectors and datasets mark.
    keypoint_offsets: np.ndarray = field(default_factory=lambda: np.zeros((21, 3)))
    _keypoint_source: np.ndarray = field(init=False, repr=False)
    _keypoint_joint: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        sources = [self.wrist_joint]
        for f in range(5):
            sources += list(self.finger_joints[f]) + [-1]
        src = np.asarray(sources, dtype=np.int64)
        # A keypoint at a joint rides on the parent bone: the joint's own rotation
        # turns about it, so it must not move it. Tips ride on the distal bone.
        attach = np.where(src >= 0, self.parents[np.maximum(src, 0)], 0)
        attach = np.where(attach >= 0, attach, src)
        attach[4::4] = self.finger_joints[:, 2]
        object.__setattr__(self, "_keypoint_source", src)
        object.__setattr__(self, "_keypoint_joint", attach)

    @property
    def num_joints(self) -> int:
        return len(self.parents)

    @property
    def keypoint_joints(self) -> np.ndarray:
        """(21,) the joint each keypoint moves with (RestHand.keypoints are rest positions)."""
        return self._keypoint_joint

    @property
    def num_betas(self) -> int:
        return self.shapedirs.shape[2]

    def mean_shape(self) -> HandShape:
        return HandShape(np.zeros(self.num_betas))

    def rest(self, shape: HandShape) -> RestHand:
        """Shape -> the rest geometry posing needs; compute once per recording."""
        v = lbs.shaped_rest(self.v_template, self.shapedirs, shape.betas, shape.scale)
        j = lbs.shaped_rest(self.j_template, self.j_shapedirs, shape.betas, shape.scale)
        kp = j[self._keypoint_source]
        kp[4::4] = v[self.tip_vertices]
        return RestHand(v, j, kp + shape.scale * self.keypoint_offsets)

    def keypoints(self, rest: RestHand, local_rotmats: np.ndarray) -> np.ndarray:
        """Posed 21 keypoints in the model frame, batched.

        local_rotmats: (..., J, 3, 3) -> (..., 21, 3). Only the skeleton is posed,
        which is what makes per-frame fitting cheap.
        """
        rots, pos = lbs.forward_kinematics(local_rotmats, rest.joints, self.parents)
        return lbs.transform_attached(rots, pos, rest.joints, rest.keypoints, self._keypoint_joint)

    def pose(
        self, rest: RestHand, quats: np.ndarray, translation: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pose one frame.

        quats: (J, 4) local joint rotations (x, y, z, w); translation: (3,) added
        after the root rotation (the wrist's position in camera space).
        Returns (vertices (V, 3), keypoints (21, 3)).
        """
        rots, pos = lbs.forward_kinematics(lbs.quat_to_rotmat(quats), rest.joints, self.parents)
        verts = lbs.skin(rest.vertices, self.weights, rots, pos, rest.joints)
        kp = lbs.transform_attached(rots, pos, rest.joints, rest.keypoints, self._keypoint_joint)
        if translation is not None:
            verts = verts + translation
            kp = kp + translation
        return verts, kp

    def hand_length(self, shape: HandShape) -> float:
        """Wrist to middle fingertip at rest, metres: the scale users know."""
        kp = self.rest(shape).keypoints
        return float(np.linalg.norm(kp[12] - kp[0]))

    def scale_for(self, hand_length_mm: float | None) -> tuple[float, str]:
        """(length in metres, its source) for a patient's measured hand length, or the
        model's average hand when none is given: "user-hand-length" / "model-average"."""
        if hand_length_mm:
            return hand_length_mm / 1000, "user-hand-length"
        return self.hand_length(self.mean_shape()), "model-average"

    def with_length(self, shape: HandShape, length_m: float) -> HandShape:
        """The same shape scaled to a given wrist-to-middle-tip length."""
        unit = HandShape(shape.betas, 1.0)
        return HandShape(shape.betas, length_m / self.hand_length(unit))

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for an .npz cache (see from_arrays)."""
        return {
            "name": np.array(self.name),
            "side": np.array(self.side),
            "v_template": self.v_template,
            "shapedirs": self.shapedirs,
            "j_template": self.j_template,
            "j_shapedirs": self.j_shapedirs,
            "faces": self.faces,
            "uvs": self.uvs,
            "weights": self.weights,
            "parents": self.parents,
            "joint_names": np.array(self.joint_names),
            "finger_joints": self.finger_joints,
            "tip_vertices": self.tip_vertices,
            "wrist_joint": np.array(self.wrist_joint),
            "keypoint_offsets": self.keypoint_offsets,
        }

    @staticmethod
    def from_arrays(a: dict[str, np.ndarray]) -> HandModel:
        return HandModel(
            name=str(a["name"]),
            side=str(a["side"]),
            v_template=a["v_template"],
            shapedirs=a["shapedirs"],
            j_template=a["j_template"],
            j_shapedirs=a["j_shapedirs"],
            faces=a["faces"],
            uvs=a["uvs"],
            weights=a["weights"],
            parents=a["parents"],
            joint_names=tuple(str(n) for n in a["joint_names"]),
            finger_joints=a["finger_joints"],
            tip_vertices=a["tip_vertices"],
            wrist_joint=int(a["wrist_joint"]),
            keypoint_offsets=a["keypoint_offsets"],
        )
