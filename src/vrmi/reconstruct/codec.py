"""Per-frame mesh compression with Google Draco (DracoPy).

Positions are quantised on a grid of 2^bits over the mesh's bounding box: at 12
bits a 25 cm hand gets a 0.06 mm step, far below depth-sensor noise.
Draco may reorder vertices and faces; the geometry is the same.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vrmi.errors import VrmiError
from vrmi.reconstruct.geometry import Mesh


@dataclass(frozen=True)
class CodecParams:
    quantization_bits: int = 12  # position grid bits per axis
    compression_level: int = 7  # 0 (fast) .. 10 (small); 7 is Draco's usual trade-off
    colors: bool = True  # keep per-vertex colour when the mesh has it


def encode_mesh(mesh: Mesh, params: CodecParams = CodecParams()) -> bytes:
    """Mesh -> Draco bytes."""
    import DracoPy

    if mesh.num_faces == 0:
        raise VrmiError("mesh: nothing to encode (no faces)")
    colors = mesh.colors if (params.colors and mesh.colors is not None) else None
    return DracoPy.encode(
        np.ascontiguousarray(mesh.vertices, dtype=np.float32),
        faces=np.ascontiguousarray(mesh.faces, dtype=np.uint32),
        quantization_bits=params.quantization_bits,
        compression_level=params.compression_level,
        colors=None if colors is None else np.ascontiguousarray(colors, dtype=np.uint8),
    )


def decode_mesh(data: bytes) -> Mesh:
    """Draco bytes -> Mesh (vertices float32, faces int32, colours uint8 when stored)."""
    import DracoPy

    try:
        m = DracoPy.decode(data)
    except Exception as e:  # DracoPy raises its own types; report them as bad input
        raise VrmiError(f"mesh: not a Draco mesh ({type(e).__name__}: {e})") from None
    faces = np.asarray(getattr(m, "faces", np.zeros((0, 3))), dtype=np.int32).reshape(-1, 3)
    colors = getattr(m, "colors", None)
    if colors is not None:
        colors = np.asarray(colors, dtype=np.uint8).reshape(-1, np.asarray(colors).shape[-1])[:, :3]
    return Mesh(np.asarray(m.points, dtype=np.float32).reshape(-1, 3), faces, colors)
