"""Body geometry on hand-computed shapes."""

import numpy as np
import pytest

from stages.common import skeleton as sk


def straight(length_per_segment=1.0, half_width=0.5):
    """A straight larva along +x, tail at the origin: nodes every `length_per_segment`."""
    nodes = np.stack([np.arange(12) * length_per_segment, np.zeros(12)], axis=-1)
    return sk.contour_from_centerline(nodes, np.full(10, half_width)), nodes


def test_keypoint_convention():
    assert sk.N_KEYPOINTS == 22 and sk.TAIL == 0 and sk.HEAD == 11
    assert sk.PAIRS.tolist()[0] == [1, 21] and sk.PAIRS.tolist()[-1] == [10, 12]
    assert sk.GRID_INDEX[0].tolist() == list(range(11))
    assert sk.GRID_INDEX[1].tolist() == [21, 20, 19, 18, 17, 16, 15, 14, 13, 12, 11]
    assert len(sk.KEYPOINT_NAMES) == 22 and sk.KEYPOINT_NAMES[11] == "head"


def test_straight_body_geometry():
    kp, nodes = straight(2.0, 0.5)
    np.testing.assert_allclose(sk.centerline(kp), nodes, atol=1e-12)
    np.testing.assert_allclose(sk.segment_lengths(kp), np.full(11, 2.0))
    assert sk.body_length(kp) == pytest.approx(22.0)
    np.testing.assert_allclose(sk.joint_angles(kp), np.zeros(10), atol=1e-12)
    np.testing.assert_allclose(sk.widths(kp), np.full(10, 1.0))
    # side A lies at y < 0 (left of the tail->head direction on screen, y down)
    assert (kp[1:11, 1] < 0).all() and (kp[12:22, 1] > 0).all()


def test_right_angle_bend_has_the_signed_angle():
    # tail along +x for 6 nodes, then turning to +y (down on screen: clockwise)
    nodes = np.array([[i, 0.0] for i in range(6)] + [[5.0, i] for i in range(1, 7)])
    kp = sk.contour_from_centerline(nodes, np.full(10, 0.1))
    angles = sk.joint_angles(kp)
    assert angles[4] == pytest.approx(np.pi / 2)
    np.testing.assert_allclose(np.delete(angles, 4), 0.0, atol=1e-12)
    assert sk.body_length(kp) == pytest.approx(11.0)


def test_vectorized_over_leading_axes():
    kp, _ = straight()
    batch = np.broadcast_to(kp, (4, 3, 22, 2))
    assert sk.centerline(batch).shape == (4, 3, 12, 2)
    assert sk.segment_lengths(batch).shape == (4, 3, 11)
    assert sk.body_length(batch).shape == (4, 3)
    assert sk.joint_angles(batch).shape == (4, 3, 10)
    assert sk.to_grid(batch).shape == (4, 3, 2, 11, 2)


def test_grid_round_trip_and_columns_pair_across_the_body():
    rng = np.random.default_rng(0)
    kp = rng.normal(size=(5, 22, 2))
    grid = sk.to_grid(kp)
    np.testing.assert_array_equal(sk.from_grid(grid), kp)
    np.testing.assert_array_equal(grid[:, 1, 1], kp[:, 20])  # column 1: keypoints 1 and 21
    np.testing.assert_array_equal(grid[:, 0, 1], kp[:, 1])


def test_nmpjpe_known_value_and_nan():
    kp, _ = straight(1.0)
    shifted = kp + np.array([0.11, 0.0])
    assert sk.nmpjpe(shifted, kp) == pytest.approx(0.11 / 11.0)
    shifted[3] = np.nan
    assert np.isnan(sk.nmpjpe(shifted, kp))


def test_bad_shape_names_the_shape():
    with pytest.raises(ValueError, match=r"\(\.\.\., 22, 2\), got \(21, 2\)"):
        sk.centerline(np.zeros((21, 2)))
