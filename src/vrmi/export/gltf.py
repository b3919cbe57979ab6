"""An animated, skinned, textured hand as one binary glTF 2.0 file (.glb).

Node tree (glTF is Y-up, metres, right-handed; vrmi's camera space is x right,
y down, z forward):

    scene
    ├── "camera_space"   rotation 180° about X: camera space -> glTF, so the
    │   │                recording camera sits at the origin looking down -Z
    │   └── root joint   translation = rest root + wrist translation (animated),
    │       └── ...      rotation = root quat (animated); every other joint has
    │                    translation = rest offset from its parent and an
    │                    animated rotation
    └── "hand"           the skinned mesh (no transform, as glTF requires)

The bind pose is the shaped rest pose with identity rotations (the convention
of vrmi.hand.lbs), so each inverse bind matrix is a translation by minus the
joint's rest position, and a joint's glTF local rotation is exactly the
model's local quaternion.
"""

from __future__ import annotations

import io
import os

import numpy as np
import pygltflib as g

from vrmi import __version__
from vrmi.errors import VrmiError
from vrmi.files import write_atomic
from vrmi.hand.model import HandModel, HandShape, RestHand

# glTF enums
_FLOAT, _UBYTE, _USHORT, _UINT = 5126, 5121, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_LINEAR, _LINEAR_MIPMAP_LINEAR, _CLAMP_TO_EDGE = 9729, 9987, 33071
_TRIANGLES = 4
# (x, y, z, w): 180° about X maps camera (x right, y down, z forward) to glTF
# (x right, y up, z backward).
CAMERA_TO_GLTF_QUAT = (1.0, 0.0, 0.0, 0.0)
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
MAX_INFLUENCES = 4


def write_glb(
    path: str | os.PathLike,
    model: HandModel,
    shape: HandShape,
    times: np.ndarray,
    quats: np.ndarray,
    translations: np.ndarray,
    texture_png: bytes | None = None,
) -> None:
    """Write the hand's animation as a .glb, atomically.

    times: (N,) capture times in seconds, strictly increasing (gaps allowed:
    untracked frames are simply left out; the animation starts at times[0]);
    quats: (N, J, 4) local joint rotations (x, y, z, w); translations: (N, 3)
    wrist positions in camera space, metres. texture_png: base colour PNG
    (laid out on model.uvs); None for a neutral skin tone.
    Raises VrmiError on bad input or when the file cannot be written.
    """
    data = glb_bytes(model, shape, times, quats, translations, texture_png)
    write_atomic(path, data)


def glb_bytes(
    model: HandModel,
    shape: HandShape,
    times: np.ndarray,
    quats: np.ndarray,
    translations: np.ndarray,
    texture_png: bytes | None = None,
) -> bytes:
    """The .glb file write_glb writes, as bytes (the arguments as write_glb's).

    1. Check the keyframes and the texture (a neutral skin tone when none is given).
    2. Shape the rest pose; find the one root joint.
    3. Into the binary buffer, in this order: the mesh's vertex arrays and indices, the
       inverse bind matrices, the animation's keyframes, the texture's PNG.
    4. The node tree, then the document that ties nodes, mesh, skin, animation and
       material to the buffer.
    """
    t, q, tr = _check_animation(model, times, quats, translations)
    png = _texture(texture_png)
    rest = model.rest(shape)
    root = _root_joint(model)
    buffer = _Buffer()
    mesh = _add_mesh(buffer, model, rest)
    skin = _add_skin(buffer, rest, root)
    animation = _add_animation(buffer, rest, root, t, q, tr)
    image_view = buffer.view(png)
    buffer.pad()
    nodes = _nodes(model, rest, root)
    gltf = _document(model, buffer, nodes, mesh, skin, animation, image_view)
    gltf.set_binary_blob(bytes(buffer.blob))
    return b"".join(gltf.save_to_bytes())


def _texture(texture_png: bytes | None) -> bytes:
    """The base colour PNG, checked; the neutral skin tone for None."""
    if texture_png is None:
        from vrmi.export.skin_texture import neutral_skin_png

        texture_png = neutral_skin_png(512)
    _check_png(texture_png)
    return texture_png


def _root_joint(model: HandModel) -> int:
    """The index of the model's one root joint (parent < 0)."""
    roots = np.flatnonzero(np.asarray(model.parents) < 0)
    if len(roots) != 1:
        raise VrmiError(f"hand model {model.name!r} has {len(roots)} root joints, expected 1")
    return int(roots[0])


class _Buffer:
    """The file's one binary buffer, with its buffer views and accessors, filled in order."""

    def __init__(self) -> None:
        self.blob = bytearray()
        self.views: list[g.BufferView] = []
        self.accessors: list[g.Accessor] = []

    def pad(self) -> None:
        """Zero bytes up to a multiple of 4, where glTF wants each view to start."""
        while len(self.blob) % 4:
            self.blob.append(0)

    def view(self, data: bytes, target: int | None = None) -> int:
        """Append data as a new buffer view; its index."""
        self.pad()
        self.views.append(g.BufferView(buffer=0, byteOffset=len(self.blob),
                                       byteLength=len(data), target=target))
        self.blob.extend(data)
        return len(self.views) - 1

    def accessor(self, arr: np.ndarray, ctype: int, atype: str, target: int | None = None,
                 minmax: bool = False) -> int:
        """Append arr (N, ...) as a view and an accessor of N elements; the accessor's index.
        minmax: record the per-component bounds (glTF requires them for positions, times)."""
        arr = np.ascontiguousarray(arr)
        view = self.view(arr.tobytes(), target)
        acc = g.Accessor(bufferView=view, byteOffset=0, componentType=ctype, count=len(arr),
                         type=atype)
        if minmax:
            flat = arr.reshape(len(arr), -1)
            acc.min = [float(v) for v in flat.min(axis=0)]
            acc.max = [float(v) for v in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _add_mesh(buffer: _Buffer, model: HandModel, rest: RestHand) -> g.Mesh:
    """The skinned, textured triangle mesh of the rest pose (vertex arrays into buffer).

    Indices are 16-bit when the vertices allow, joint indices 8-bit when the joints do.
    """
    positions = np.asarray(rest.vertices, dtype=np.float32)
    normals = vertex_normals(rest.vertices, model.faces).astype(np.float32)
    joints4, weights4 = top_influences(model.weights, MAX_INFLUENCES)
    index_type = _USHORT if len(positions) <= 65535 else _UINT
    indices = np.asarray(model.faces).astype(
        np.uint16 if index_type == _USHORT else np.uint32).reshape(-1)
    joint_type = _UBYTE if model.num_joints <= 255 else _USHORT
    joints4 = joints4.astype(np.uint8 if joint_type == _UBYTE else np.uint16)
    attributes = g.Attributes(
        POSITION=buffer.accessor(positions, _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True),
        NORMAL=buffer.accessor(normals, _FLOAT, "VEC3", _ARRAY_BUFFER),
        TEXCOORD_0=buffer.accessor(np.asarray(model.uvs, dtype=np.float32), _FLOAT, "VEC2",
                                   _ARRAY_BUFFER),
        JOINTS_0=buffer.accessor(joints4, joint_type, "VEC4", _ARRAY_BUFFER),
        WEIGHTS_0=buffer.accessor(weights4, _FLOAT, "VEC4", _ARRAY_BUFFER))
    a_idx = buffer.accessor(indices, index_type, "SCALAR", _ELEMENT_ARRAY_BUFFER, minmax=True)
    return g.Mesh(name="hand", primitives=[g.Primitive(attributes=attributes, indices=a_idx,
                                                       material=0, mode=_TRIANGLES)])


def _add_skin(buffer: _Buffer, rest: RestHand, root: int) -> g.Skin:
    """The skin over joint nodes 1..J; each inverse bind matrix is a translation by minus the
    joint's rest position (the bind pose has identity rotations), stored column-major."""
    n_joints = len(rest.joints)
    ibm = np.tile(np.eye(4, dtype=np.float32), (n_joints, 1, 1))
    ibm[:, :3, 3] = -rest.joints
    a_ibm = buffer.accessor(np.ascontiguousarray(ibm.transpose(0, 2, 1)), _FLOAT, "MAT4")
    return g.Skin(name="hand", inverseBindMatrices=a_ibm, skeleton=1 + root,
                  joints=[1 + j for j in range(n_joints)])


def _add_animation(buffer: _Buffer, rest: RestHand, root: int, t: np.ndarray, q: np.ndarray,
                   tr: np.ndarray) -> g.Animation:
    """One linear animation: a rotation channel per joint node and the root's translation.

    t: (N,) float32 seconds from 0; q: (N, J, 4) unit quats (x, y, z, w); tr: (N, 3) wrist
    translations, metres (the root node's translation is its rest position plus tr).
    """
    n_joints = q.shape[1]
    a_time = buffer.accessor(t, _FLOAT, "SCALAR", minmax=True)
    outputs = [buffer.accessor(q[:, j], _FLOAT, "VEC4") for j in range(n_joints)]
    outputs.append(buffer.accessor(tr + rest.joints[root].astype(np.float32), _FLOAT, "VEC3"))
    targets = [g.AnimationChannelTarget(node=1 + j, path="rotation") for j in range(n_joints)]
    targets.append(g.AnimationChannelTarget(node=1 + root, path="translation"))
    samplers = [g.AnimationSampler(input=a_time, output=out, interpolation="LINEAR")
                for out in outputs]
    channels = [g.AnimationChannel(sampler=k, target=target) for k, target in enumerate(targets)]
    return g.Animation(name="recording", samplers=samplers, channels=channels)


def _nodes(model: HandModel, rest: RestHand, root: int) -> list[g.Node]:
    """Node 0 "camera_space" (camera space -> glTF), 1 + j joint j, 1 + J the skinned mesh."""
    parents = np.asarray(model.parents)

    def joint_node(j: int) -> g.Node:
        offset = rest.joints[j] - (rest.joints[parents[j]] if parents[j] >= 0 else 0.0)
        node = g.Node(name=model.joint_names[j],
                      children=[1 + int(c) for c in np.flatnonzero(parents == j)])
        if np.any(offset != 0):
            node.translation = [float(v) for v in offset]
        return node

    nodes = [g.Node(name="camera_space", rotation=list(CAMERA_TO_GLTF_QUAT), children=[1 + root])]
    nodes += [joint_node(j) for j in range(model.num_joints)]
    nodes.append(g.Node(name="hand", mesh=0, skin=0))
    return nodes


def _document(model: HandModel, buffer: _Buffer, nodes: list[g.Node], mesh: g.Mesh,
              skin: g.Skin, animation: g.Animation, image_view: int) -> g.GLTF2:
    """The glTF document: one scene of the camera_space tree and the mesh node (the last
    node), the skin material with the texture in buffer view image_view, and vrmi's notes."""
    gltf = g.GLTF2(
        asset=g.Asset(version="2.0", generator=f"vrmi {__version__}"),
        scene=0,
        scenes=[g.Scene(name="recording", nodes=[0, len(nodes) - 1])],
        nodes=nodes,
        meshes=[mesh],
        skins=[skin],
        animations=[animation],
        materials=[g.Material(
            name="skin",
            pbrMetallicRoughness=g.PbrMetallicRoughness(
                baseColorTexture=g.TextureInfo(index=0), metallicFactor=0.0,
                roughnessFactor=0.6),
        )],
        textures=[g.Texture(sampler=0, source=0)],
        samplers=[g.Sampler(magFilter=_LINEAR, minFilter=_LINEAR_MIPMAP_LINEAR,
                            wrapS=_CLAMP_TO_EDGE, wrapT=_CLAMP_TO_EDGE)],
        images=[g.Image(name="skin", bufferView=image_view, mimeType="image/png")],
        accessors=buffer.accessors,
        bufferViews=buffer.views,
        buffers=[g.Buffer(byteLength=len(buffer.blob))],
    )
    gltf.asset.extras = {
        "vrmi": {
            "hand_model": model.name,
            "side": model.side,
            "units": "metres",
            "camera_space": ("children of node 'camera_space' are in vrmi camera space "
                             "(x right, y down, z forward); the recording camera is at "
                             "the glTF origin looking down -Z"),
        }
    }
    return gltf


def _check_animation(
    model: HandModel, times: np.ndarray, quats: np.ndarray, translations: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated float32 keyframes: times from 0, sign-continuous unit quats, translations."""
    J = model.num_joints
    times = np.asarray(times, dtype=np.float64)
    quats = np.asarray(quats, dtype=np.float64)
    translations = np.asarray(translations, dtype=np.float64)
    if times.ndim != 1 or len(times) == 0:
        raise VrmiError(f"glTF export needs at least one frame: times has shape {times.shape}")
    N = len(times)
    if quats.shape != (N, J, 4):
        raise VrmiError(f"glTF export: quats has shape {quats.shape}, expected {(N, J, 4)}")
    if translations.shape != (N, 3):
        raise VrmiError(f"glTF export: translations has shape {translations.shape}, "
                        f"expected {(N, 3)}")
    for name, arr in (("times", times), ("quats", quats), ("translations", translations)):
        if not np.all(np.isfinite(arr)):
            raise VrmiError(f"glTF export: {name} contains NaN or infinite values")
    t = (times - times[0]).astype(np.float32)
    if N > 1 and not np.all(np.diff(t) > 0):
        bad = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise VrmiError(f"glTF export: times must be strictly increasing (frame {bad + 1}: "
                        f"{times[bad + 1]!r} s after {times[bad]!r} s)")
    norms = np.linalg.norm(quats, axis=-1, keepdims=True)
    if np.any(norms < 1e-6):
        raise VrmiError("glTF export: quats contains a zero quaternion")
    q = quats / norms
    # Same hemisphere as the previous key, so linear interpolation (and
    # engines that lerp rather than slerp) takes the short way round.
    if N > 1:
        dots = np.einsum("njc,njc->nj", q[1:], q[:-1])
        flips = np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)
        q[1:] *= flips[..., None]
    q32 = q.astype(np.float32)
    q32 /= np.linalg.norm(q32, axis=-1, keepdims=True)
    return t, q32, translations.astype(np.float32)


def _check_png(data: bytes) -> None:
    if not isinstance(data, (bytes, bytearray, memoryview)) or bytes(data[:8]) != _PNG_MAGIC:
        raise VrmiError("glTF export: texture_png is not a PNG file")
    from PIL import Image

    try:
        with Image.open(io.BytesIO(bytes(data))) as im:
            im.verify()
    except Exception as e:  # PIL raises many types for corrupt data
        raise VrmiError(f"glTF export: texture_png is not a readable PNG ({e})") from e


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit, area-weighted vertex normals of a counter-clockwise mesh."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 * area
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    # A vertex on no (or only degenerate) faces gets an arbitrary unit normal.
    return np.where(length > 1e-20, n / np.where(length > 1e-20, length, 1.0), [0.0, 0.0, 1.0])


def top_influences(weights: np.ndarray, k: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The k largest skinning weights per vertex, renormalised to sum to 1.

    weights: (V, J) -> (joints (V, k) int, weights (V, k) float32), largest first;
    unused slots have joint 0 and weight 0. The float32 weights sum to 1 as
    exactly as float32 allows (the largest absorbs the rounding).
    """
    w = np.asarray(weights, dtype=np.float64)
    V, J = w.shape
    k_eff = min(k, J)
    order = np.argsort(-w, axis=1, kind="stable")[:, :k_eff]
    top = np.take_along_axis(w, order, axis=1)
    top = np.where(top > 0, top, 0.0)
    total = top.sum(axis=1, keepdims=True)
    if np.any(total <= 0):
        n_bad = int((total <= 0).sum())
        raise VrmiError(f"hand model has {n_bad} vertices with no skinning weight")
    top /= total
    joints = np.zeros((V, k), dtype=np.int64)
    out = np.zeros((V, k), dtype=np.float32)
    used = top > 0
    joints[:, :k_eff] = np.where(used, order, 0)
    out[:, :k_eff] = top.astype(np.float32)
    out[:, 0] = np.float32(1.0) - out[:, 1:].sum(axis=1, dtype=np.float32)
    return joints, out
