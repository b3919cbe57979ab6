"""The hand model as a stream carries it: the stream's hello and the shaped hand's GLB."""

from __future__ import annotations

import numpy as np

from vrmi.export.gltf import glb_bytes
from vrmi.export.skin_texture import neutral_skin_png
from vrmi.hand import HandModel, HandShape
from vrmi.hand.articulation import Articulation


def stream_info(model: HandModel, art: Articulation, fps: float) -> dict:
    """The hello every pose stream starts with (see docs/protocol.md)."""
    return {"hand_model": model.name, "side": model.side, "joint_names": list(model.joint_names),
            "moving": [int(j) for j in art.moving_joints], "fps": float(fps)}


def model_glb(model: HandModel, shape: HandShape) -> bytes:
    """The shaped hand at rest as a skinned GLB, with a tiny neutral texture: the real
    texture travels on its own, as it is large and changes on its own schedule."""
    quats = np.tile([0.0, 0.0, 0.0, 1.0], (1, model.num_joints, 1))
    return glb_bytes(model, shape, np.zeros(1), quats, np.zeros((1, 3)), neutral_skin_png(64))
