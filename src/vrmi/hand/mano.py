"""Build a HandModel from a user's own MANO_RIGHT.pkl / MANO_LEFT.pkl.

MANO's files are licensed per user and never shipped with vrmi. They are
Python-2 pickles whose arrays are partly chumpy objects; we read them without
chumpy: a restricted unpickler maps every ``chumpy.*`` class to a stand-in that
keeps the pickled state and later yields its array (a ``Ch`` keeps it under
``'x'``; ``Select``, ``Reshape`` and ``transpose`` nodes are evaluated from
their input). ``scipy.sparse`` matrices (the J_regressor) are read the same
way and densified with numpy, so no private scipy module path matters. Any
other class in the file is refused: a pickle can run code, and a MANO model
needs nothing beyond numpy arrays, sparse matrices and chumpy nodes.

What we keep: ``v_template``, ``shapedirs`` (the first B shape coefficients),
``J_regressor``, ``weights``, ``kintree_table`` and ``f``. ``posedirs`` and the
PCA pose space (``hands_components``, ``hands_mean``) are ignored: vrmi poses
with plain linear blend skinning and full joint rotations.

Fixes and conventions:
- MANO_LEFT.pkl's shapedirs carry the right hand's x components instead of
  mirrored ones; like smplx and manopth we negate ``shapedirs[:, 0, :]`` for
  the left model, so the left hand of any shape is the mirror image of the right.
- Faces are reoriented, if needed, to be counter-clockwise seen from outside
  (positive signed volume); a mirrored mesh that kept the right hand's faces
  would otherwise be inside out.
- The model is moved to vrmi's frame (wrist at the origin for every shape,
  axes from ``canonical_frame``), as the Anny builder does.
- MANO joint order: 0 wrist, 1-3 index, 4-6 middle, 7-9 little, 10-12 ring,
  13-15 thumb. Fingertips are the usual vertices of the 778-vertex mesh
  (manopth's, as used by FreiHAND and HO-3D: the left mesh's middle tip is
  vertex 445, not 444); for another mesh they are found geometrically. The
  MANO-based datasets define their keypoints as these joints and vertices, so
  the model has no keypoint offsets.

Texture coordinates: MANO has none, so we make a two-chart atlas. Each face
goes to the back chart (+z, the back of the hand) or the palm chart (-z) by the
sign of its normal's z in the model frame; each chart is projected flat along
z, the palm seen from below (x mirrored, so neither picture is mirror-written),
and the two are laid side by side or one above the other, whichever fills the
square better, at one common scale, fingers up. Vertices keep their MANO ids;
a vertex whose normal falls in one chart but that also belongs to faces of the
other is duplicated (appended after the original vertices) so that no face
straddles the charts. The price of a planar projection: faces along the sides
of the fingers get few texels.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np

from vrmi.errors import VrmiError
from vrmi.hand.canonical import canonical_frame, fingertip_vertices, pack_uvs_square
from vrmi.hand.model import HandModel

NUM_BETAS = 10  # MANO ships 10 shape coefficients
NUM_JOINTS = 16
JOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "index1", "index2", "index3",
    "middle1", "middle2", "middle3",
    "pinky1", "pinky2", "pinky3",
    "ring1", "ring2", "ring3",
    "thumb1", "thumb2", "thumb3",
)  # fmt: skip
PARENTS = np.array([-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14], dtype=np.int32)
# thumb, index, middle, ring, little
FINGER_JOINTS = np.array([[13, 14, 15], [1, 2, 3], [4, 5, 6], [10, 11, 12], [7, 8, 9]])
MANO_NUM_VERTICES = 778
TIP_VERTICES = {"right": (745, 317, 444, 556, 673), "left": (745, 317, 445, 556, 673)}
_REQUIRED = ("v_template", "shapedirs", "J_regressor", "weights", "kintree_table", "f")


def load_mano(path: str | Path, side: str) -> HandModel:
    """A HandModel from a MANO pickle; side "right" or "left" must match the file."""
    if side not in ("right", "left"):
        raise ValueError(f"hand side must be 'right' or 'left', not {side!r}")
    path = Path(path)
    named = _side_from_name(path)
    if named is not None and named != side:
        raise VrmiError(f"{path}: this is the {named}-hand MANO model, but the {side} hand "
                        f"was asked for (use MANO_{side.upper()}.pkl)")
    raw = _read_pickle(path)
    a = _mano_arrays(raw, path)

    shapedirs = a["shapedirs"].copy()
    if side == "left":
        shapedirs[:, 0, :] *= -1  # MANO_LEFT's known bug: unmirrored x components
    j_reg, v = a["J_regressor"], a["v_template"]
    joints = j_reg @ v
    j_dirs = np.einsum("jv,vcb->jcb", j_reg, shapedirs)

    # Wrist at the origin of every shape, axes from the mean hand.
    frame = canonical_frame(joints[0], joints[FINGER_JOINTS[1, 0]], joints[FINGER_JOINTS[2, 0]],
                            joints[FINGER_JOINTS[4, 0]], side)
    v = (v - joints[0]) @ frame.T
    joints = (joints - joints[0]) @ frame.T
    shapedirs = np.einsum("ac,vcb->vab", frame, shapedirs - j_dirs[:1])
    j_dirs = np.einsum("ac,jcb->jab", frame, j_dirs - j_dirs[:1])

    faces = a["f"]
    if _signed_volume(v, faces) < 0:
        faces = faces[:, [0, 2, 1]]
    weights = a["weights"]
    if len(v) == MANO_NUM_VERTICES:
        tips = np.asarray(TIP_VERTICES[side], dtype=np.int64)
    else:
        tips = fingertip_vertices(v, weights, FINGER_JOINTS, joints)

    source, faces, uvs = _two_chart_uvs(v, faces)
    return HandModel(
        name="mano",
        side=side,
        v_template=v[source],
        shapedirs=shapedirs[source],
        j_template=joints,
        j_shapedirs=j_dirs,
        faces=faces.astype(np.int32),
        uvs=uvs,
        weights=weights[source],
        parents=PARENTS.copy(),
        joint_names=JOINT_NAMES,
        finger_joints=FINGER_JOINTS.copy(),
        tip_vertices=tips,  # original vertices keep their ids (duplicates are appended)
        wrist_joint=0,
    )


def _side_from_name(path: Path) -> str | None:
    stem = path.stem.upper()
    left, right = "LEFT" in stem, "RIGHT" in stem
    return "left" if left and not right else "right" if right and not left else None


# --- reading the pickle without chumpy -------------------------------------------------------


class _ChumpyNode:
    """Stand-in for any chumpy class: keeps the pickled state, evaluates to an array."""

    chumpy_class = "chumpy.ch.Ch"

    def __init__(self, *args: object, **kwargs: object) -> None:
        self._state = dict(kwargs)
        if args:
            self._state.setdefault("x", args[0])

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict state, slot state)
            state = {**(state[0] or {}), **(state[1] or {})}
        self._state = dict(state) if isinstance(state, dict) else {"x": state}

    def array(self, depth: int = 0) -> np.ndarray:
        s = getattr(self, "_state", {})
        kind = self.chumpy_class.rsplit(".", 1)[-1]
        if depth > 50:
            raise ValueError("chumpy nodes nested too deeply")
        if s.get("x") is not None:
            return _to_array(s["x"], depth + 1)
        if "a" in s:
            a = _to_array(s["a"], depth + 1)
            if kind == "Select":
                out = a.ravel()[np.asarray(s["idxs"]).ravel()]
                shape = s.get("preferred_shape")
                return out.reshape(shape) if shape is not None else out
            if kind == "Reshape":
                return a.reshape(s["newshape"])
            if kind == "transpose":
                return np.transpose(a, s.get("axes"))
        raise ValueError(f"unsupported chumpy node {self.chumpy_class}")


class _SparseMatrix:
    """Stand-in for a pickled scipy.sparse matrix: its index arrays, densified by numpy."""

    fmt = "csc"

    def __init__(self, *args: object, **kwargs: object) -> None:
        self._state: dict[str, Any] = {}

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2:
            state = {**(state[0] or {}), **(state[1] or {})}
        self._state = dict(state)

    def array(self) -> np.ndarray:
        s = self._state
        shape = tuple(int(n) for n in (s["_shape"] if "_shape" in s else s["shape"]))
        data = np.asarray(s["data"], dtype=np.float64)
        out = np.zeros(shape)
        if self.fmt == "coo":
            rows, cols = np.asarray(s["row"]), np.asarray(s["col"])
        else:
            indptr, indices = np.asarray(s["indptr"]), np.asarray(s["indices"])
            outer = np.repeat(np.arange(len(indptr) - 1), np.diff(indptr))
            rows, cols = (indices, outer) if self.fmt == "csc" else (outer, indices)
        np.add.at(out, (rows, cols), data)
        return out


_BUILTINS = {"set", "frozenset", "object", "list", "dict", "tuple", "int", "long", "float",
             "complex", "bool", "str", "unicode", "bytes", "bytearray", "slice", "range", "xrange"}
_NUMPY = {"_reconstruct", "scalar", "ndarray", "dtype", "_frombuffer"}
_SPARSE = {f"{fmt}_{kind}": fmt for fmt in ("csc", "csr", "coo") for kind in ("matrix", "array")}


class _ManoUnpickler(pickle.Unpickler):
    """Resolves only what a MANO file needs; chumpy and scipy.sparse become stand-ins."""

    _stand_ins: dict[tuple[str, str], type] = {}

    def find_class(self, module: str, name: str) -> Any:
        top = module.split(".")[0]
        if top == "chumpy":
            return self._stand_in(module, name, _ChumpyNode, chumpy_class=f"{module}.{name}")
        if module.startswith("scipy.sparse") and name in _SPARSE:
            return self._stand_in(module, name, _SparseMatrix, fmt=_SPARSE[name])
        allowed = (
            (module in ("__builtin__", "builtins") and name in _BUILTINS)
            or (module in ("copy_reg", "copyreg") and name == "_reconstructor")
            or (module == "_codecs" and name == "encode")
            or (top == "numpy" and name in _NUMPY)
        )
        if not allowed:
            raise _Refused(f"{module}.{name}")
        return super().find_class(module, name)

    @classmethod
    def _stand_in(cls, module: str, name: str, base: type, **attrs: str) -> type:
        key = (module, name)
        if key not in cls._stand_ins:
            cls._stand_ins[key] = type(name, (base,), attrs)
        return cls._stand_ins[key]


class _Refused(Exception):
    pass


def _read_pickle(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            raw = _ManoUnpickler(fh, encoding="latin1").load()
    except FileNotFoundError:
        raise VrmiError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise VrmiError(f"{path}: is a folder, not a MANO .pkl file") from None
    except OSError as exc:
        raise VrmiError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    except _Refused as exc:
        raise VrmiError(f"{path}: not a MANO model (it holds an unexpected object, {exc}; "
                        "refusing to load it)") from None
    except Exception as exc:  # pickle raises many types on garbage input
        raise VrmiError(f"{path}: not a readable pickle ({type(exc).__name__}: {exc})") from None
    if not isinstance(raw, dict):
        raise VrmiError(f"{path}: not a MANO model (a pickle of {type(raw).__name__}, "
                        "not a dict of arrays)")
    return raw


def _to_array(value: Any, depth: int = 0) -> np.ndarray:
    if isinstance(value, _ChumpyNode):
        return value.array(depth)
    if isinstance(value, _SparseMatrix):
        return value.array()
    return np.asarray(value)


def _mano_arrays(raw: dict, path: Path) -> dict[str, np.ndarray]:
    """The arrays vrmi uses, checked against MANO's layout."""

    def bad(msg: str) -> VrmiError:
        return VrmiError(f"{path}: not a MANO model ({msg})")

    out = {}
    for key in _REQUIRED:
        if key not in raw:
            raise bad(f"missing {key!r}")
        try:
            arr = _to_array(raw[key])
        except Exception as exc:
            raise bad(f"cannot read {key!r}: {exc}") from None
        if arr.dtype == object or not np.issubdtype(arr.dtype, np.number):
            raise bad(f"{key!r} is not a numeric array")
        out[key] = arr

    def check(key: str, expected: tuple, what: str) -> None:
        shape = out[key].shape
        if len(shape) != len(expected) or any(e is not None and s != e
                                               for s, e in zip(shape, expected)):
            raise bad(f"{key!r} has shape {shape}, expected {what}")

    v = out["v_template"]
    check("v_template", (None, 3), "(V, 3)")
    nv, nj = v.shape[0], NUM_JOINTS
    if nv < 4:
        raise bad(f"'v_template' has only {nv} vertices")
    check("shapedirs", (nv, 3, None), f"({nv}, 3, B)")
    check("J_regressor", (nj, nv), f"({nj}, {nv})")
    check("weights", (nv, nj), f"({nv}, {nj})")
    check("kintree_table", (2, nj), f"(2, {nj})")
    check("f", (None, 3), "(F, 3)")
    if out["shapedirs"].shape[2] < 1:
        raise bad("'shapedirs' has no shape directions")
    for key in ("v_template", "shapedirs", "J_regressor", "weights"):
        out[key] = out[key].astype(np.float64)
        if not np.all(np.isfinite(out[key])):
            raise bad(f"{key!r} has non-finite values")
    out["shapedirs"] = out["shapedirs"][:, :, :NUM_BETAS]

    faces = out["f"]
    if not np.issubdtype(faces.dtype, np.integer):
        if not np.all(np.isfinite(faces)) or np.any(faces != np.round(faces)):
            raise bad("'f' holds non-integer vertex indices")
    faces = faces.astype(np.int64)
    if len(faces) == 0 or faces.min() < 0 or faces.max() >= nv:
        raise bad(f"'f' indexes vertices outside 0..{nv - 1}")
    out["f"] = faces

    kt = out["kintree_table"].astype(np.int64)
    parents = np.full(nj, -2, dtype=np.int64)
    if sorted(kt[1].tolist()) != list(range(nj)):
        raise bad("'kintree_table' does not list joints 0..15")
    parents[kt[1]] = np.where((kt[0] < 0) | (kt[0] >= 2**31 - 1), -1, kt[0])
    if not np.array_equal(parents, PARENTS):
        raise bad(f"'kintree_table' is not MANO's joint tree (parents {parents.tolist()})")

    w = out["weights"]
    total = w.sum(axis=1, keepdims=True)
    if np.any(w < -1e-6) or np.any(total <= 0):
        raise bad("'weights' has negative entries or empty rows")
    out["weights"] = (np.clip(w, 0, None) / total).astype(np.float32)
    return out


# --- geometry --------------------------------------------------------------------------------


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by the (possibly open) mesh, positive when faces wind outwards."""
    p = vertices - vertices.mean(axis=0)
    a, b, c = p[faces[:, 0]], p[faces[:, 1]], p[faces[:, 2]]
    return float(np.einsum("fi,fi->", a, np.cross(b, c)) / 6)


def _two_chart_uvs(vertices: np.ndarray,
                   faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Back/palm planar atlas (see the module docstring).

    Returns (source vertex of each output vertex (V',), faces (F, 3) into the
    output vertices, uvs (V', 2) float32 in glTF convention). The first V output
    vertices are the input vertices in order.
    """
    nv = len(vertices)
    v0 = vertices[faces[:, 0]]
    face_n = np.cross(vertices[faces[:, 1]] - v0, vertices[faces[:, 2]] - v0)
    face_palm = face_n[:, 2] < 0
    vert_n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vert_n, faces[:, k], face_n)
    vert_palm = vert_n[:, 2] < 0

    # Corners whose face lies in the other chart than their vertex use a copy of it.
    other = face_palm[:, None] != vert_palm[faces]
    dup = np.unique(faces[other])
    copy_of = np.full(nv, -1, dtype=np.int64)
    copy_of[dup] = nv + np.arange(len(dup))
    faces = faces.copy()
    faces[other] = copy_of[faces[other]]
    source = np.concatenate([np.arange(nv), dup])
    palm = np.concatenate([vert_palm, ~vert_palm[dup]])

    p = vertices[source]
    uv = np.where(palm[:, None], np.stack([-p[:, 0], p[:, 1]], axis=1), p[:, :2])
    if palm.any() and (~palm).any():
        lo_b, hi_b = uv[~palm].min(axis=0), uv[~palm].max(axis=0)
        lo_p, hi_p = uv[palm].min(axis=0), uv[palm].max(axis=0)
        size_b, size_p = hi_b - lo_b, hi_p - lo_p
        gap = 0.05 * max(size_b.max(), size_p.max())
        beside = max(size_b[0] + gap + size_p[0], size_b[1], size_p[1])
        above = max(size_b[1] + gap + size_p[1], size_b[0], size_p[0])
        if beside <= above:  # palm to the right of the back, wrists level
            shift = np.array([hi_b[0] + gap - lo_p[0], lo_b[1] - lo_p[1]])
        else:  # palm above the back
            shift = np.array([lo_b[0] - lo_p[0], hi_b[1] + gap - lo_p[1]])
        uv = uv + np.where(palm[:, None], shift, 0.0)
    return source, faces, pack_uvs_square(uv)
