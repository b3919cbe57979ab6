"""The JSON form of each session message, and the JSON Schemas that describe it.

Encoders and decoders raise ValueError (or KeyError for a missing field) naming the
offending field; session.py adds the path. Decoders check every field's type, size and
range (vrmi.limits), and each encoder decodes what it made, so the writer refuses what
a reader would. Arrays travel as nested lists of floats, None as JSON null.
"""

from __future__ import annotations

import base64
import json
import math
from typing import Any

import numpy as np

from vrmi import json_fields as fields
from vrmi import limits
from vrmi.records import AngleFrame, Intrinsics, MeshSessionHeader, PoseFrame, SessionHeader

FORMAT = "vrmi.session/1.3"
FORMAT_PREFIX = "vrmi.session/"
FORMAT_MAJOR = 1
# The header's "kind" (since 1.1): a hand's poses, or per-frame meshes with no hand model.
# A 1.0 header has no kind and is a hand's.
KIND_HAND = "hand"
KIND_MESH = "mesh"

HEADER_TOPIC = "/vrmi/header"
POSE_TOPIC = "/vrmi/pose"
SUMMARY_TOPIC = "/vrmi/summary"
ANGLES_TOPIC = "/vrmi/angles"  # since 1.2
# A second hand (since 1.3): its header, poses and angles as the first hand's, on its own topics.
SECOND_HEADER_TOPIC = "/vrmi/hand/1/header"
SECOND_POSE_TOPIC = "/vrmi/hand/1/pose"
SECOND_ANGLES_TOPIC = "/vrmi/hand/1/angles"
# Each hand's pose and angles topics, the first hand's first.
HAND_TOPICS = ((POSE_TOPIC, ANGLES_TOPIC), (SECOND_POSE_TOPIC, SECOND_ANGLES_TOPIC))
RESERVED_TOPICS = frozenset({HEADER_TOPIC, POSE_TOPIC, SUMMARY_TOPIC, ANGLES_TOPIC,
                             SECOND_HEADER_TOPIC, SECOND_POSE_TOPIC, SECOND_ANGLES_TOPIC})
MAX_ANGLES = 64  # angles in one /vrmi/angles message (vrmi.measure has 22)
N_KEYPOINTS = 21
# Blob channels whose first blob has one of these formats are named foxglove.CompressedImage,
# so Foxglove's Image panel shows them as they are.
IMAGE_FORMATS = frozenset({"jpeg", "png", "webp", "avif"})
HAND_MODELS = ("anny", "mano")
SIDES = ("right", "left")

_DRAFT = "https://json-schema.org/draft/2020-12/schema"
# Every object schema lists "properties", even empty: Foxglove's schema reader iterates it
# unguarded and fails the whole channel when it is missing.


def _number_array(description: str, *dims: int | None, nullable: bool = False) -> dict:
    """JSON Schema of a nested list of numbers; dims are sizes from the outside in, None = any."""
    schema: dict[str, Any] = {"type": "number"}
    for size in reversed(dims):
        schema = {"type": "array", "items": schema}
        if size is not None:
            schema |= {"minItems": size, "maxItems": size}
    if nullable:
        schema["type"] = ["array", "null"]
    return schema | {"description": description}


_INTRINSICS_SCHEMA: dict = {
    "type": "object",
    "required": ["fx", "fy", "cx", "cy", "width", "height", "source"],
    "properties": {
        "fx": {"type": "number", "description": "pixels"},
        "fy": {"type": "number", "description": "pixels"},
        "cx": {"type": "number", "description": "pixels"},
        "cy": {"type": "number", "description": "pixels"},
        "width": {"type": "integer", "minimum": 0, "description": "pixels"},
        "height": {"type": "integer", "minimum": 0, "description": "pixels"},
        "source": {"type": "string", "description": "file or default-fov"},
    },
}
_FORMAT_SCHEMA: dict = {"type": "string", "description": "vrmi.session/<major>[.<minor>]"}
_FPS_SCHEMA: dict = {"type": "number", "description": "input frame rate, 0 if unknown"}

HEADER_SCHEMA: dict = {
    "$schema": _DRAFT,
    "title": "vrmi.SessionHeader",
    "type": "object",
    "required": ["format", "hand_model", "side", "betas", "scale", "scale_source",
                 "joint_names", "parents", "intrinsics", "source_fps"],
    "properties": {
        "format": _FORMAT_SCHEMA,
        "kind": {"type": "string", "description": "hand; absent before 1.1"},
        "hand_model": {"type": "string", "description": "anny or mano"},
        "side": {"type": "string", "description": "right or left"},
        "betas": _number_array("(B,) shape coefficients", None),
        "scale": {"type": "number", "description": "uniform metric scale of the shape"},
        "scale_source": {"type": "string", "description": "user-hand-length or model-average"},
        "joint_names": {"type": "array", "items": {"type": "string"}, "description": "(J,)"},
        "parents": {"type": "array", "items": {"type": "integer"},
                    "description": "(J,) parent joint index, -1 for the root"},
        "intrinsics": _INTRINSICS_SCHEMA,
        "source_fps": _FPS_SCHEMA,
    },
}

MESH_HEADER_SCHEMA: dict = {
    "$schema": _DRAFT,
    "title": "vrmi.MeshSessionHeader",
    "type": "object",
    "required": ["format", "kind", "intrinsics", "source_fps"],
    "properties": {
        "format": _FORMAT_SCHEMA,
        "kind": {"type": "string", "description": "mesh"},
        "intrinsics": _INTRINSICS_SCHEMA,
        "source_fps": _FPS_SCHEMA,
    },
}

POSE_SCHEMA: dict = {
    "$schema": _DRAFT,
    "title": "vrmi.PoseFrame",
    "type": "object",
    "required": ["index", "time_s", "tracked", "confidence", "quats", "translation",
                 "keypoints2d"],
    "properties": {
        "index": {"type": "integer", "minimum": 0, "description": "input frame number"},
        "time_s": {"type": "number", "description": "capture time from the start, seconds"},
        "tracked": {"type": "boolean"},
        "confidence": {"type": "number", "description": "hand score in [0, 1], 0 when lost"},
        "quats": _number_array("(J, 4) local joint rotations (x, y, z, w)", None, 4,
                               nullable=True),
        "translation": _number_array("(3,) wrist position, camera space, metres", 3,
                                     nullable=True),
        "keypoints2d": _number_array("(21, 2) detected keypoints, pixels", N_KEYPOINTS, 2,
                                     nullable=True),
        "filled": {"type": "boolean", "description": "not seen: the motion prior's pose "
                                                     "(absent in older files: false)"},
    },
}


ANGLES_SCHEMA: dict = {
    "$schema": _DRAFT,
    "title": "vrmi.JointAngles",
    "type": "object",
    "required": ["index", "time_s", "tracked", "degrees", "confidence"],
    "properties": {
        "index": {"type": "integer", "minimum": 0, "description": "the pose frame's index"},
        "time_s": {"type": "number", "description": "capture time from the start, seconds"},
        "tracked": {"type": "boolean"},
        # Objects keyed by angle name, not arrays: Foxglove plots them by name.
        "degrees": {"type": ["object", "null"], "properties": {}, "additionalProperties": {"type": "number"},
                    "description": "clinical degrees per angle (docs/measures.md); null when lost"},
        "confidence": {"type": "object", "properties": {}, "additionalProperties": {"type": "number"},
                       "description": "per angle, in [0, 1], 0 when lost"},
    },
}


def blob_schema(title: str) -> dict:
    """Schema of a blob message; the field names match foxglove.CompressedImage."""
    return {
        "$schema": _DRAFT,
        "title": title,
        "type": "object",
        "required": ["time_s", "timestamp", "format", "meta", "data"],
        "properties": {
            "time_s": {"type": "number", "description": "seconds from the start (exact)"},
            "timestamp": {
                "type": "object",
                "description": "time_s as sec + nsec",
                "properties": {"sec": {"type": "integer", "minimum": 0},
                               "nsec": {"type": "integer", "minimum": 0,
                                        "maximum": 999_999_999}},
            },
            "format": {"type": "string", "description": "meta['format'], or empty"},
            "meta": {"type": "object", "properties": {},
                     "description": "the writer's meta dict, verbatim"},
            "data": {"type": "string", "contentEncoding": "base64"},
        },
    }


SUMMARY_SCHEMA: dict = {
    "$schema": _DRAFT,
    "title": "vrmi.Summary",
    "type": "object",
    "properties": {},
    "description": "free-form report written once at the end",
}


def dumps(message: dict) -> bytes:
    """Compact UTF-8 JSON; NaN and infinity are refused because JSON has no such numbers."""
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode()


def to_ns(time_s: float, name: str) -> int:
    """Seconds to MCAP log time (ns); MCAP times are unsigned, so negatives are refused."""
    try:
        t = float(time_s)
    except (TypeError, ValueError):
        t = math.nan
    if not 0 <= t <= limits.MAX_TIME_S:  # NaN fails too
        raise ValueError(f"{name}: expected a time of 0 to {limits.MAX_TIME_S:g} s, got {time_s!r}")
    return round(t * 1e9)


def _array(value: Any, shape: tuple[int | None, ...], name: str) -> np.ndarray:
    """value as a finite float64 array of the given shape (None = any size)."""
    array = np.asarray(value, dtype=np.float64)
    fits = array.ndim == len(shape) and all(s in (None, n) for s, n in zip(shape, array.shape))
    if not fits:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: holds NaN or infinity")
    return array


def max_message_bytes(topic: str) -> int:
    """The largest message a reader takes on topic (and the writer writes)."""
    return {HEADER_TOPIC: limits.MAX_HEADER_MESSAGE_BYTES, POSE_TOPIC: limits.MAX_POSE_MESSAGE_BYTES,
            ANGLES_TOPIC: limits.MAX_POSE_MESSAGE_BYTES,
            SECOND_HEADER_TOPIC: limits.MAX_HEADER_MESSAGE_BYTES,
            SECOND_POSE_TOPIC: limits.MAX_POSE_MESSAGE_BYTES,
            SECOND_ANGLES_TOPIC: limits.MAX_POSE_MESSAGE_BYTES,
            SUMMARY_TOPIC: limits.MAX_SUMMARY_BYTES}.get(topic, limits.MAX_BLOB_MESSAGE_BYTES)


def n_joints(header: SessionHeader | MeshSessionHeader) -> int:
    """J, the joints of every pose's quats; 0 for a mesh-only header, which takes no poses."""
    return len(header.joint_names) if isinstance(header, SessionHeader) else 0


def header_schema(header: SessionHeader | MeshSessionHeader) -> dict:
    """The JSON Schema of the /vrmi/header channel that carries header."""
    return MESH_HEADER_SCHEMA if isinstance(header, MeshSessionHeader) else HEADER_SCHEMA


def _intrinsics_to_json(k: Intrinsics) -> dict:
    return {"fx": float(k.fx), "fy": float(k.fy), "cx": float(k.cx), "cy": float(k.cy),
            "width": int(k.width), "height": int(k.height), "source": str(k.source)}


def header_to_json(header: SessionHeader | MeshSessionHeader) -> dict:
    """The /vrmi/header message of a header."""
    if isinstance(header, MeshSessionHeader):
        message = {"format": FORMAT, "kind": KIND_MESH,
                   "intrinsics": _intrinsics_to_json(header.intrinsics),
                   "source_fps": float(header.source_fps)}
        header_from_json(message)
        return message
    n_joints = len(header.joint_names)
    parents = np.asarray(header.parents)
    if parents.shape != (n_joints,) or not np.issubdtype(parents.dtype, np.integer):
        raise ValueError(f"header.parents: expected ({n_joints},) integers, "
                         f"got {parents.shape} {parents.dtype}")
    message = {
        "format": FORMAT,
        "kind": KIND_HAND,
        "hand_model": str(header.hand_model),
        "side": str(header.side),
        "betas": _array(header.betas, (None,), "header.betas").tolist(),
        "scale": float(header.scale),
        "scale_source": str(header.scale_source),
        "joint_names": [str(name) for name in header.joint_names],
        "parents": parents.astype(int).tolist(),
        "intrinsics": _intrinsics_to_json(header.intrinsics),
        "source_fps": float(header.source_fps),
    }
    header_from_json(message)
    return message


def check_format(message: dict) -> str:
    """The header's format string, if this reader understands its major version."""
    fmt = message.get("format")
    if not isinstance(fmt, str) or not fmt.startswith(FORMAT_PREFIX):
        raise ValueError(f"header format is {fields.show(fmt)}, expected {FORMAT}")
    major = fmt[len(FORMAT_PREFIX):].split(".")[0]
    if major != str(FORMAT_MAJOR):
        raise ValueError(f"unsupported format {fmt[:40]}; this reader reads {FORMAT}")
    return fmt


def _intrinsics_from_json(message: dict) -> Intrinsics:
    k = fields.obj(message["intrinsics"], "intrinsics")
    intrinsics = Intrinsics(
        fx=fields.number(k["fx"], "intrinsics.fx", 0, limits.MAX_FOCAL_PX),
        fy=fields.number(k["fy"], "intrinsics.fy", 0, limits.MAX_FOCAL_PX),
        cx=fields.number(k["cx"], "intrinsics.cx", 0, limits.MAX_IMAGE_SIDE),
        cy=fields.number(k["cy"], "intrinsics.cy", 0, limits.MAX_IMAGE_SIDE),
        width=fields.integer(k["width"], "intrinsics.width", 1, limits.MAX_IMAGE_SIDE),
        height=fields.integer(k["height"], "intrinsics.height", 1, limits.MAX_IMAGE_SIDE),
        source=fields.text(k["source"], "intrinsics.source", limits.MAX_NAME_CHARS))
    try:
        return intrinsics.check()
    except ValueError as exc:
        raise ValueError(f"intrinsics: {exc}") from None


def _fps(message: dict) -> float:
    return fields.number(message["source_fps"], "source_fps", 0, limits.MAX_FPS)


def header_from_json(message: dict) -> SessionHeader | MeshSessionHeader:
    """The header of a /vrmi/header message whose format check_format accepted:
    a MeshSessionHeader for kind "mesh", else (kind "hand", or none before 1.1) a SessionHeader."""
    kind = message.get("kind", KIND_HAND)
    if kind == KIND_MESH:
        return MeshSessionHeader(intrinsics=_intrinsics_from_json(message), source_fps=_fps(message))
    if kind != KIND_HAND:
        raise ValueError(f"header kind {fields.show(kind)}: expected {KIND_HAND!r} or {KIND_MESH!r}")
    names = fields.sized_list(message["joint_names"], "joint_names", 1, limits.MAX_JOINTS)
    joint_names = tuple(fields.text(n, "joint name", limits.MAX_NAME_CHARS) for n in names)
    if len(set(joint_names)) != len(joint_names):
        raise ValueError("joint_names: the same name twice")
    # Each joint after its parent: forward kinematics walks them in order.
    parents = [fields.integer(p, f"parents[{i}]", -1, i - 1) for i, p in
               enumerate(fields.sized_list(message["parents"], "parents", len(names),
                                           len(names)))]
    betas = fields.sized_list(message["betas"], "betas", 0, limits.MAX_BETAS)
    return SessionHeader(
        hand_model=fields.text(message["hand_model"], "hand_model", limits.MAX_NAME_CHARS,
                               HAND_MODELS),
        side=fields.text(message["side"], "side", limits.MAX_NAME_CHARS, SIDES),
        betas=fields.array(betas, (len(betas),), "betas"),
        scale=fields.number(message["scale"], "scale", 1e-6, 1e6),
        scale_source=fields.text(message["scale_source"], "scale_source", limits.MAX_NAME_CHARS),
        joint_names=joint_names,
        parents=np.array(parents, dtype=np.int64),
        intrinsics=_intrinsics_from_json(message),
        source_fps=_fps(message),
    )


def _optional(value: Any, shape: tuple[int | None, ...], name: str) -> list | None:
    return None if value is None else _array(value, shape, name).tolist()


def frame_to_json(frame: PoseFrame, n_joints: int) -> dict:
    """The /vrmi/pose message of a frame; an untracked frame must carry no pose."""
    name = f"frame {frame.index}"
    message = {
        "index": int(frame.index),
        "time_s": float(frame.time_s),
        "tracked": bool(frame.tracked),
        "confidence": float(frame.confidence),
        "quats": _optional(frame.quats, (n_joints, 4), f"{name}.quats"),
        "translation": _optional(frame.translation, (3,), f"{name}.translation"),
        "keypoints2d": _optional(frame.keypoints2d, (N_KEYPOINTS, 2), f"{name}.keypoints2d"),
        "filled": bool(frame.filled),
    }
    try:
        frame_from_json(message, n_joints)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None
    return message


def _restore(message: dict, key: str, shape: tuple[int, ...]) -> np.ndarray | None:
    value = message.get(key)
    return None if value is None else fields.array(value, shape, key)


def frame_from_json(message: dict, n_joints: int) -> PoseFrame:
    """The PoseFrame of a /vrmi/pose message."""
    frame = PoseFrame(
        index=fields.integer(message["index"], "index", 0, limits.MAX_FRAME_INDEX),
        time_s=fields.number(message["time_s"], "time_s", 0, limits.MAX_TIME_S),
        tracked=fields.boolean(message["tracked"], "tracked"),
        confidence=fields.number(message["confidence"], "confidence", 0, 1),
        quats=_restore(message, "quats", (n_joints, 4)),
        translation=_restore(message, "translation", (3,)),
        keypoints2d=_restore(message, "keypoints2d", (N_KEYPOINTS, 2)),
        filled=fields.boolean(message.get("filled", False), "filled"),
    )
    if not frame.tracked and any(v is not None for v in
                                 (frame.quats, frame.translation, frame.keypoints2d)):
        raise ValueError("tracked is False but pose fields are set")
    if frame.filled and not frame.tracked:
        raise ValueError("filled is True but tracked is False")
    return frame


def angles_to_json(frame: AngleFrame) -> dict:
    """The /vrmi/angles message of one frame's angles (also a live take's angle record)."""
    names = [str(n) for n in frame.names]
    conf = _array(frame.confidence, (len(names),), f"angles {frame.index}.confidence")
    message = {
        "index": int(frame.index),
        "time_s": float(frame.time_s),
        "tracked": frame.degrees is not None,
        "degrees": None if frame.degrees is None else dict(zip(names, _array(
            frame.degrees, (len(names),), f"angles {frame.index}.degrees").tolist())),
        "confidence": dict(zip(names, conf.tolist())),
    }
    try:
        angles_from_json(message)
    except ValueError as exc:
        raise ValueError(f"angles {frame.index}: {exc}") from None
    return message


def angles_from_json(message: dict) -> AngleFrame:
    """The AngleFrame of a /vrmi/angles message."""
    conf = fields.obj(message["confidence"], "confidence")
    if not 1 <= len(conf) <= MAX_ANGLES:
        raise ValueError(f"confidence: expected 1 to {MAX_ANGLES} angles, got {len(conf)}")
    names = tuple(fields.text(n, "angle name", limits.MAX_NAME_CHARS) for n in conf)
    tracked = fields.boolean(message["tracked"], "tracked")
    degrees = message["degrees"]
    if tracked != (degrees is not None):
        raise ValueError("tracked and degrees disagree (degrees is null exactly when lost)")
    if degrees is not None and tuple(fields.obj(degrees, "degrees")) != names:
        raise ValueError("degrees: not the angles of confidence, in their order")
    return AngleFrame(
        index=fields.integer(message["index"], "index", 0, limits.MAX_FRAME_INDEX),
        time_s=fields.number(message["time_s"], "time_s", 0, limits.MAX_TIME_S),
        names=names,
        degrees=None if degrees is None else np.array(
            [fields.number(v, f"degrees.{k}", -360, 360) for k, v in degrees.items()]),
        confidence=np.array([fields.number(v, f"confidence.{k}", 0, 1) for k, v in conf.items()]),
    )


def blob_to_json(time_s: float, data: bytes, meta: dict) -> dict:
    """The message of one blob."""
    ns = to_ns(time_s, "blob time_s")
    if not isinstance(meta, dict):
        raise ValueError(f"blob meta: expected a dict, got {type(meta).__name__}")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ValueError(f"blob data: expected bytes, got {type(data).__name__}")
    # The reader's JSON limits (depth, numbers), on the meta a caller chose.
    limits.load_json(dumps(meta), limits.MAX_BLOB_MESSAGE_BYTES)
    return {
        "time_s": float(time_s),
        "timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
        "format": str(meta.get("format", "")),
        "meta": meta,
        "data": base64.b64encode(data).decode("ascii"),
    }


def blob_from_json(message: dict) -> tuple[float, dict, bytes]:
    """(time_s, meta, data) of a blob message."""
    data = message["data"]
    if not isinstance(data, str):
        raise ValueError(f"data: expected a base64 string, got {fields.show(data)}")
    return (fields.number(message["time_s"], "time_s", 0, limits.MAX_TIME_S),
            dict(fields.obj(message["meta"], "meta")), base64.b64decode(data, validate=True))
