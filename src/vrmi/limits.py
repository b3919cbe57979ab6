"""Every limit vrmi puts on the files it reads from outside (session files, camera intrinsics,
images), and the one JSON reader that applies the JSON limits. The relay's limits are in
vrmi.streaming; docs/limits.md tabulates both with their reasons and tests.

Each limit bounds the memory or time a hostile file could otherwise claim, and sits well
above what an honest file of its kind holds.
"""

from __future__ import annotations

import json
import math
from typing import Any

MIB = 1 << 20

# --- JSON, wherever a file holds it (session messages, intrinsics)
# Arrays and objects inside each other. A session's deepest message is 3 (a pose's quats);
# past about 1000 Python's parser itself fails, and consumers recurse too.
MAX_JSON_DEPTH = 32
# Values in one document, counted from its commas and brackets before parsing: each costs
# about 100 bytes of Python objects. A pose message holds about 400, a header 250.
MAX_JSON_ITEMS = 100_000
# Integers: beyond 64 bits no consumer (numpy, the page's JavaScript) takes them.
MAX_JSON_INT = 2**63 - 1

# --- Session files (MCAP, docs/session.md)
# One chunk, decompressed, and any one record as stored: the writer's chunks are 1 MiB
# around its largest message. Checked on the declared size, before decompressing.
MAX_CHUNK_BYTES = 320 * MIB
# All chunks of a file together decompress to at most this many times the file's size
# (plus one chunk): zstd on a session is under 10x, a decompression bomb is 1000x.
MAX_EXPANSION = 100
# One message's JSON, by channel. A blob message holds up to 192 MiB of data in base64
# (an 8192-texel PNG texture); the rest are small.
MAX_BLOB_MESSAGE_BYTES = 256 * MIB
MAX_HEADER_MESSAGE_BYTES = 64 * 1024
MAX_POSE_MESSAGE_BYTES = 64 * 1024
MAX_SUMMARY_BYTES = 1 * MIB
# Frames held in memory by open_session: two hours at 30 fps.
MAX_FRAMES = 216_000
# Channels in one file and the length of a topic (named in error messages).
MAX_CHANNELS = 256
MAX_TOPIC_CHARS = 256
# The header: joints (Anny's hand has 21, MANO 16), shape coefficients (10), the length of
# every name it holds (joints, hand model, sources).
MAX_JOINTS = 64
MAX_BETAS = 64
MAX_NAME_CHARS = 64
MAX_FPS = 1000.0
# A message's time: a week, far beyond a recording, well inside MCAP's unsigned 64-bit
# nanoseconds and a float's exact integers.
MAX_TIME_S = 7 * 24 * 3600.0
# A frame's index: exact as a float (the page's JavaScript numbers).
MAX_FRAME_INDEX = 2**53

# --- Camera intrinsics files (capture.load_intrinsics) and image sizes anywhere
MAX_INTRINSICS_FILE_BYTES = 1 * MIB
# An image's width or height, in intrinsics and headers: JPEG's own maximum.
MAX_IMAGE_SIDE = 65_535
# A focal length, pixels: a field of view of 0.06 degrees on the widest image; beyond it
# projections lose their precision.
MAX_FOCAL_PX = 1000.0 * MAX_IMAGE_SIDE

# --- Images (vrmi texture's photos, image folders and videos given to vrmi process)
# Pixels of one image: 80 megapixels is 240 MB decoded, below Pillow's own bomb warning
# (89 MP); a phone's default photo is 12 MP.
MAX_IMAGE_PIXELS = 80_000_000
# An image file, read whole before it is decoded.
MAX_IMAGE_FILE_BYTES = 256 * MIB


def load_json(data: bytes | str, max_bytes: int) -> Any:
    """data parsed as JSON within the limits above; ValueError with the cause otherwise.

    Refuses NaN and infinity (JSON has no such numbers; Python's parser takes them, and
    numbers such as 1e999 that overflow to infinity), integers beyond MAX_JSON_INT, more
    than max_bytes, MAX_JSON_ITEMS values or MAX_JSON_DEPTH levels.
    """
    raw = data.encode() if isinstance(data, str) else bytes(data)
    if len(raw) > max_bytes:
        raise ValueError(f"{len(raw)} bytes of JSON, more than the {max_bytes} allowed")
    # Every value but a container's first needs a comma, every container a bracket: an upper
    # bound on the values, found before the parser builds them.
    containers = raw.count(b"[") + raw.count(b"{")
    items = raw.count(b",") + containers
    if items > MAX_JSON_ITEMS:
        raise ValueError(f"more than {MAX_JSON_ITEMS} JSON values")
    try:
        value = json.loads(raw, parse_constant=_no_constant, parse_float=_finite,
                           parse_int=_bounded_int)
    except RecursionError:
        raise ValueError(f"JSON nested more than {MAX_JSON_DEPTH} deep") from None
    if containers > MAX_JSON_DEPTH:  # fewer containers cannot nest deeper
        _check_depth(value)
    return value


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a JSON number")


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"number {text[:32]} is out of range")
    return value


def _bounded_int(text: str) -> int:
    # Python refuses more than 4300 digits itself; 20 are enough for any 64-bit integer.
    value = int(text) if len(text) <= 20 else MAX_JSON_INT + 1
    if abs(value) > MAX_JSON_INT:
        raise ValueError(f"integer {text[:32]} is beyond 64 bits")
    return value


def _check_depth(value: Any) -> None:
    """ValueError if containers nest deeper than MAX_JSON_DEPTH (iteratively: no recursion)."""
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        children = item.values() if isinstance(item, dict) else item if isinstance(item, list) \
            else None
        if children is None:
            continue
        if depth > MAX_JSON_DEPTH:
            raise ValueError(f"JSON nested more than {MAX_JSON_DEPTH} deep")
        stack.extend((child, depth + 1) for child in children)
