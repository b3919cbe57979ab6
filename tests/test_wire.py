import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vrmi.streaming.wire import WireError, WirePose, decode_pose, encode_pose


def _frame(n=16, seed=0):
    q = Rotation.random(n, random_state=seed).as_quat()
    return WirePose(7, 1_700_000_000_123_456, True, 0.93, np.array([0.0123, -0.2, 0.45]), q)


def test_round_trip_size_and_angular_error():
    f = _frame(2000)
    f = WirePose(f.seq, f.capture_us, f.tracked, f.confidence, f.translation, f.quats[:255])
    g = decode_pose(encode_pose(f))
    assert (g.seq, g.capture_us, g.tracked) == (7, 1_700_000_000_123_456, True)
    assert abs(g.confidence - 0.93) < 1 / 255 and np.abs(g.translation - f.translation).max() <= 5e-5
    err = (Rotation.from_quat(g.quats) * Rotation.from_quat(f.quats).inv()).magnitude()
    assert np.degrees(err).max() < 0.2
    assert len(encode_pose(_frame(16))) == 87  # 16 moving joints of the hand


@pytest.mark.parametrize("mutate, cause", [
    (lambda b: b[:10], "truncated"),
    (lambda b: bytes([9]) + b[1:], "unsupported version"),
    (lambda b: b[:1] + bytes([5]) + b[2:], "not a pose"),
    (lambda b: b + b"\0", "expected"),
])
def test_malformed_frames_are_rejected(mutate, cause):
    with pytest.raises(WireError, match=cause):
        decode_pose(mutate(encode_pose(_frame())))
