"""load_mano on small synthetic pickles in MANO's layout (no MANO data is shipped)."""

from __future__ import annotations

import contextlib
import io
import pickle
import struct
import sys
import types

import numpy as np
import pytest
import scipy.sparse as sp

from vrmi.errors import VrmiError
from vrmi.hand import lbs, load_hand_model
from vrmi.hand.mano import PARENTS, load_mano
from vrmi.hand.model import HandShape

# --- a tiny hand: one box per bone, in MANO's joint order ------------------------------------

_CUBE = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
# Outward, counter-clockwise faces of the unit cube above (corner id = 4x + 2y + z).
_CUBE_FACES = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                        [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


def _synthetic_hand(pad_to: int | None = None, seed: int = 0) -> dict:
    """A right hand in MANO's layout, in a tilted source frame (not vrmi's)."""
    rng = np.random.default_rng(seed)
    # Model-frame layout: fingers +y, back of the hand +z, a right hand's index at -x.
    joints = np.zeros((16, 3))
    tips = {}
    for first, x in ((1, -0.03), (4, -0.01), (10, 0.01), (7, 0.03)):  # index middle ring little
        joints[first] = (x, 0.09, 0)
        for k, length in enumerate((0.03, 0.025, 0.02)):
            end = joints[first + k] + (0, length, 0)
            if k < 2:
                joints[first + k + 1] = end
            else:
                tips[first + 2] = end
    direction = np.array([-0.6, 0.8, 0.0])
    joints[13] = (-0.025, 0.02, 0)
    for k, length in enumerate((0.035, 0.03, 0.025)):
        end = joints[13 + k] + length * direction
        if k < 2:
            joints[14 + k] = end
        else:
            tips[15] = end

    verts, faces, bone = [], [], []
    boxes = [(0, np.array([-0.04, 0, -0.012]), np.diag([0.08, 0.09, 0.024]))]
    for j in range(1, 16):
        u = (tips[j] if j in tips else joints[j + 1]) - joints[j]
        side = np.cross(u, (0, 0, 1)) / np.linalg.norm(u) * 0.016
        boxes.append((j, joints[j] - side / 2 - (0, 0, 0.007), np.stack([side, u, (0, 0, 0.014)])))
    for j, corner, axes in boxes:
        if np.linalg.det(axes) < 0:  # keep every box's faces outward
            corner, axes = corner + axes[0], axes * [[-1], [1], [1]]
        box = corner + _CUBE @ axes
        if j in tips:  # one far corner sticks out: a unique fingertip vertex
            box[3] += 0.1 * axes[1]
        faces.append(_CUBE_FACES + len(verts))
        verts.extend(box)
        bone += [j] * 8
    verts = np.asarray(verts)
    bone = np.asarray(bone)
    regress = np.zeros((16, len(verts)))
    for j in range(16):
        # The joint is the mean of its box's proximal face (y=0 corners: 0, 1, 4, 5).
        regress[j, 8 * j + np.array([0, 1, 4, 5])] = 0.25
    faces = np.concatenate(faces)
    if pad_to is not None:  # unreferenced extra vertices, to reach MANO's 778
        extra = pad_to - len(verts)
        verts = np.vstack([verts, rng.normal(0, 0.01, (extra, 3)) + (0, 0.04, 0)])
        bone = np.concatenate([bone, np.zeros(extra, dtype=int)])
        regress = np.hstack([regress, np.zeros((16, extra))])
    weights = np.zeros((len(verts), 16))
    weights[np.arange(len(verts)), bone] = 1.0

    # MANO's own frame is arbitrary to vrmi: tilt and shift everything.
    q = rng.normal(size=4)
    rot = lbs.quat_to_rotmat(q / np.linalg.norm(q))
    src_v = verts @ rot.T + (0.1, -0.2, 0.3)
    assert np.allclose(regress @ verts, joints)
    return {
        "v_template": src_v,
        "shapedirs": rng.normal(0, 0.002, (len(verts), 3, 10)),
        "posedirs": np.zeros((len(verts), 3, 135)),
        "J_regressor": sp.csc_matrix(regress),
        "weights": weights,
        "kintree_table": np.stack([PARENTS.astype(np.int64) % 2**32, np.arange(16)]).astype(
            np.uint32),  # MANO stores the root's parent as 4294967295
        "f": faces.astype(np.uint32),
        "hands_components": np.eye(45),
        "hands_mean": np.zeros(45),
        "bs_style": "lbs",
        "_model_joints": joints,  # test-only: the layout before the tilt
        "_rot": rot,
    }


def _mirror(mano: dict) -> dict:
    """A left hand as MANO_LEFT.pkl has it: mirrored vertices, and (the bug) the
    right hand's shapedirs. Faces are kept, so the mirrored mesh is inside out."""
    left = dict(mano)
    left["v_template"] = mano["v_template"] * (-1, 1, 1)
    return left


# --- writing pickles with fake chumpy --------------------------------------------------------


@contextlib.contextmanager
def _fake_modules(**modules: dict[str, type]):
    """Register modules (name -> {class name: class}) that pickle must find by
    name, only while pickling: the loader then runs without them."""
    saved = {name: sys.modules.get(name) for name in modules}
    try:
        for name, classes in modules.items():
            mod = types.ModuleType(name)
            for cls in classes.values():
                cls.__module__ = name
                setattr(mod, cls.__qualname__, cls)
            sys.modules[name] = mod
        yield
    finally:
        for name, old in saved.items():
            if old is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = old


def _pickled_class(name: str) -> type:
    """A class pickled as NEWOBJ + state dict, as chumpy's and scipy's are."""

    def reduce_ex(self, protocol):
        import copyreg

        return copyreg.__newobj__, (type(self),), self.__dict__

    cls = type(name, (), {"__reduce_ex__": reduce_ex})
    cls.__qualname__ = name
    return cls


class _Py2Pickler(pickle._Pickler):
    """Writes bytes as Python 2's str (BINSTRING), as in MANO's files: array data
    then reaches the loader as latin1-decoded text."""

    dispatch = dict(pickle._Pickler.dispatch)

    def _save_py2_str(self, obj: bytes) -> None:
        n = len(obj)
        head = pickle.SHORT_BINSTRING + bytes([n]) if n < 256 else (
            pickle.BINSTRING + struct.pack("<i", n))
        self.write(head + obj)
        self.memoize(obj)

    dispatch[bytes] = _save_py2_str


def _write(tmp_path, mano: dict, name: str = "MANO_RIGHT.pkl", select: bool = False,
           old_sparse: bool = False):
    """Pickle like MANO's files: Ch-wrapped arrays, Python 2 strings, protocol 2."""
    Ch, Select = _pickled_class("Ch"), _pickled_class("Select")
    OldCsc = _pickled_class("csc_matrix")
    data = {k: v for k, v in mano.items() if not k.startswith("_")}

    def ch(x):
        obj = Ch()
        obj.__dict__.update(x=x, _dirty_vars=set(), _itr=None, _depends_on_deps={})
        return obj

    for key in ("v_template", "posedirs", "shapedirs"):
        data[key] = ch(data[key])
    if select:  # shapedirs as chumpy's Select of a flat Ch: taken from its input
        flat = mano["shapedirs"].ravel()
        perm = np.random.default_rng(1).permutation(flat.size)
        inverse = np.argsort(perm)
        node = Select()
        node.__dict__.update(a=ch(flat[perm]), idxs=inverse,
                             preferred_shape=mano["shapedirs"].shape)
        data["shapedirs"] = node
    if old_sparse:  # a scipy of MANO's day: scipy.sparse.csc.csc_matrix, raw state
        m = mano["J_regressor"]
        old = OldCsc()
        old.__dict__.update(_shape=m.shape, maxprint=50, indices=m.indices, indptr=m.indptr,
                            data=m.data)
        data["J_regressor"] = old
    mods = {"chumpy": {}, "chumpy.ch": {"Ch": Ch}, "chumpy.reordering": {"Select": Select}}
    if old_sparse:
        mods["scipy.sparse.csc"] = {"csc_matrix": OldCsc}
    buf = io.BytesIO()
    with _fake_modules(**mods):
        _Py2Pickler(buf, protocol=2).dump(data)
    blob = buf.getvalue()
    path = tmp_path / name
    path.write_bytes(blob)
    assert b"chumpy.ch" in blob and b"_codecs" not in blob
    assert "chumpy" not in sys.modules  # loading below must not need it
    return path


@pytest.fixture(scope="module")
def mano() -> dict:
    return _synthetic_hand()


@pytest.fixture(scope="module")
def right(mano, tmp_path_factory):
    return load_mano(_write(tmp_path_factory.mktemp("r"), mano), "right")


# --- tests -----------------------------------------------------------------------------------


def test_loads_without_chumpy_into_a_hand_model(right, mano):
    nv = len(mano["v_template"])
    m = right
    assert m.name == "mano" and m.side == "right"
    n = len(m.v_template)
    assert n > nv  # seam vertices were appended
    assert m.shapedirs.shape == (n, 3, 10) and m.j_shapedirs.shape == (16, 3, 10)
    assert m.j_template.shape == (16, 3)
    assert m.faces.dtype == np.int32 and m.faces.shape == mano["f"].shape
    assert m.faces.max() == n - 1
    assert m.uvs.dtype == np.float32 and m.uvs.shape == (n, 2)
    assert m.weights.dtype == np.float32 and np.allclose(m.weights.sum(axis=1), 1)
    assert m.parents.tolist() == [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]
    assert m.finger_joints.tolist() == [[13, 14, 15], [1, 2, 3], [4, 5, 6], [10, 11, 12],
                                        [7, 8, 9]]
    assert len(m.joint_names) == 16 and m.joint_names[0] == "wrist"
    # Not 778 vertices: tips found on the distal bones, at the far end of each finger.
    assert m.tip_vertices.tolist() == [8 * j + 3 for j in m.finger_joints[:, 2]]
    assert "chumpy" not in sys.modules


def test_moved_to_the_model_frame(right, mano):
    m, joints = right, mano["_model_joints"]
    assert np.allclose(m.j_template[0], 0) and np.allclose(m.j_shapedirs[0], 0)
    # Rigid: the source's tilt is gone, distances are kept.
    d = np.linalg.norm(m.j_template[:, None] - m.j_template[None], axis=-1)
    assert np.allclose(d, np.linalg.norm(joints[:, None] - joints[None], axis=-1))
    # +y to the middle MCP, back of the hand (+z in the layout) towards +z.
    mcp = m.j_template[4]
    assert mcp[1] > 0 and np.allclose(mcp[[0, 2]], 0, atol=1e-12)
    nv = len(mano["v_template"])
    layout_v = (mano["v_template"] - (0.1, -0.2, 0.3)) @ mano["_rot"]
    back = layout_v[:nv, 2] > 0
    assert m.v_template[:nv][back, 2].min() > m.v_template[:nv][~back, 2].max()
    # Original vertices keep their ids: the map that takes the source joints to
    # the model's takes the source vertices there too.
    src_j = mano["J_regressor"] @ mano["v_template"]

    def basis(j):  # the joints are coplanar: add their plane's normal
        a, b = j[1] - j[0], j[7] - j[0]
        return np.stack([a, b, np.cross(a, b)])

    rot = np.linalg.solve(basis(src_j), basis(m.j_template))
    assert np.allclose(m.v_template[:nv], (mano["v_template"] - src_j[0]) @ rot)
    # Shape offsets rotate with the mesh and keep the wrist in place for every shape.
    betas = np.random.default_rng(3).normal(size=10)
    rest = m.rest(HandShape(betas))
    assert np.allclose(rest.joints[0], 0)
    # Shaped joints still regress from the shaped mesh (vertices and joints agree).
    assert np.allclose(mano["J_regressor"] @ rest.vertices[:nv], rest.joints)


def test_uv_charts_fill_the_square_and_no_face_straddles(right, mano):
    m, nv = right, len(mano["v_template"])
    assert m.uvs.min() >= 0 and m.uvs.max() <= 1
    assert np.ptp(m.uvs, axis=0).max() > 0.9  # the texture square is used
    tri = m.v_template[m.faces]
    normal_z = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]
    uv = m.uvs[m.faces].astype(np.float64)
    # Back and palm faces lie in two separate rectangles of the square...
    back, palm = uv[normal_z > 1e-12].reshape(-1, 2), uv[normal_z < -1e-12].reshape(-1, 2)
    assert len(back) and len(palm)
    gaps = np.maximum(palm.min(0) - back.max(0), back.min(0) - palm.max(0))
    k = int(np.argmax(gaps))  # the axis the charts are laid out along
    assert gaps[k] > 0.01
    first, second = (back, palm) if back[:, k].max() < palm[:, k].min() else (palm, back)
    lo, hi = first[:, k].max(), second[:, k].min()
    # ...and no face, even an edge-on one, has corners on both sides of the gap.
    side = uv[:, :, k] > (lo + hi) / 2
    assert np.all(side.all(axis=1) | ~side.any(axis=1))
    # No triangle is mirrored in texture space (v points down in glTF); edge-on
    # faces are flat there, up to float32 rounding.
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    area = e2[:, 0] * e1[:, 1] - e2[:, 1] * e1[:, 0]
    assert area.min() > -1e-6 * area.max()
    # Appended vertices are copies of original ones (seams), not new geometry.
    copies = m.v_template[nv:]
    d = np.linalg.norm(copies[:, None] - m.v_template[None, :nv], axis=-1).min(axis=1)
    assert len(copies) and np.allclose(d, 0)


def test_faces_wind_outwards(right, mano, tmp_path):
    def volume(m):
        p = m.v_template[m.faces]
        return np.einsum("fi,fi->", p[:, 0], np.cross(p[:, 1], p[:, 2]))

    assert volume(right) > 0
    # An inside-out source (mirrored vertices, same faces) comes out outward too.
    left = load_mano(_write(tmp_path, _mirror(mano), "MANO_LEFT.pkl"), "left")
    assert volume(left) > 0


def test_left_hand_shapedirs_fix_makes_it_the_mirror_of_the_right(right, mano, tmp_path):
    left = load_mano(_write(tmp_path, _mirror(mano), "MANO_LEFT.pkl"), "left")
    nv = len(mano["v_template"])
    for betas in np.random.default_rng(5).normal(0, 2, (3, 10)):
        shape = HandShape(betas)
        r, l_ = right.rest(shape), left.rest(shape)
        # Without negating the left shapedirs' x, these differ for any betas.
        assert np.allclose(l_.vertices[:nv], r.vertices[:nv] * (-1, 1, 1), atol=1e-12)
        assert np.allclose(l_.keypoints, r.keypoints * (-1, 1, 1), atol=1e-12)
    # In the model frame: the left's x shape offsets are the right's, negated.
    assert np.allclose(left.shapedirs[:nv, 0], -right.shapedirs[:nv, 0])
    assert np.allclose(left.shapedirs[:nv, 1:], right.shapedirs[:nv, 1:])


def test_pose_identity_is_rest_and_a_joint_moves_only_its_vertices(right):
    m = right
    rest = m.rest(m.mean_shape())
    quats = np.tile([0.0, 0, 0, 1], (16, 1))
    verts, kp = m.pose(rest, quats)
    assert np.allclose(verts, rest.vertices) and np.allclose(kp, rest.keypoints)
    axis = np.array([1.0, 2, 3]) / np.sqrt(14)
    quats[1] = np.append(np.sin(0.3) * axis, np.cos(0.3))  # bend index1
    moved = np.linalg.norm(m.pose(rest, quats)[0] - rest.vertices, axis=1) > 1e-9
    assert np.array_equal(moved, m.weights[:, [1, 2, 3]].sum(axis=1) > 0)


def test_mano_sized_mesh_uses_the_standard_tip_vertices(tmp_path):
    mano = _synthetic_hand(pad_to=778)
    r = load_mano(_write(tmp_path, mano), "right")
    assert r.tip_vertices.tolist() == [745, 317, 444, 556, 673]
    left = load_mano(_write(tmp_path, _mirror(mano), "MANO_LEFT.pkl"), "left")
    assert left.tip_vertices.tolist() == [745, 317, 445, 556, 673]  # left mesh's middle tip


def test_select_nodes_and_old_scipy_pickles(right, mano, tmp_path):
    path = _write(tmp_path, mano, select=True, old_sparse=True)
    assert b"chumpy.reordering" in path.read_bytes() and b"scipy.sparse.csc" in path.read_bytes()
    m = load_mano(path, "right")
    assert np.allclose(m.shapedirs, right.shapedirs) and np.allclose(m.j_template,
                                                                     right.j_template)


def _raises(path, side="right") -> str:
    with pytest.raises(VrmiError) as info:
        load_mano(path, side)
    return str(info.value)


def test_errors_name_the_file_and_the_cause(mano, tmp_path):
    msg = _raises(tmp_path / "MANO_RIGHT.pkl")
    assert "MANO_RIGHT.pkl" in msg and "no such file" in msg

    junk = tmp_path / "junk" / "MANO_RIGHT.pkl"
    junk.parent.mkdir()
    junk.write_bytes(b"this is not a pickle\n")
    msg = _raises(junk)
    assert "MANO_RIGHT.pkl" in msg and "not a readable pickle" in msg

    missing = dict(mano)
    del missing["J_regressor"]
    msg = _raises(_write(tmp_path, missing))
    assert msg.endswith("MANO_RIGHT.pkl: not a MANO model (missing 'J_regressor')")

    wrong = dict(mano, weights=mano["weights"][:, :15])
    msg = _raises(_write(tmp_path, wrong))
    assert "MANO_RIGHT.pkl" in msg and "'weights' has shape" in msg

    tree = dict(mano, kintree_table=np.stack([np.r_[-1, np.zeros(15)], np.arange(16)]))
    assert "joint tree" in _raises(_write(tmp_path, tree))

    not_dict = tmp_path / "list" / "MANO_RIGHT.pkl"
    not_dict.parent.mkdir()
    not_dict.write_bytes(pickle.dumps([1, 2, 3], protocol=2))
    assert "not a MANO model" in _raises(not_dict)


def test_side_must_match_the_file(mano, tmp_path):
    path = _write(tmp_path, mano, "MANO_RIGHT.pkl")
    msg = _raises(path, "left")
    assert "MANO_RIGHT.pkl" in msg and "right-hand" in msg
    with pytest.raises(ValueError):
        load_mano(path, "both")
    # The public entry point hands the file to this loader.
    assert load_hand_model("right", mano_path=path).name == "mano"


class _Evil:
    def __reduce__(self):
        import os

        return os.system, ("echo pwned > /dev/null",)


def test_refuses_pickles_that_would_run_code(tmp_path):
    path = tmp_path / "MANO_RIGHT.pkl"
    path.write_bytes(pickle.dumps({"v_template": _Evil()}, protocol=2))
    msg = _raises(path)
    assert "unexpected object" in msg and "system" in msg
