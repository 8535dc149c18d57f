"""inmp.core.boxes: one implementation for numpy and torch callers, in one field layout."""

import math

import numpy as np
import pytest
import torch

from inmp.core.boxes import BOX_FIELDS, box_corners, boxes_overlap, footprint, to_frame


def _random_boxes(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate(
        [
            rng.uniform(-4, 4, (n, 2)),
            rng.uniform(0.5, 4.5, (n, 2)),
            rng.uniform(-math.pi, math.pi, (n, 1)),
            rng.normal(0, 3, (n, 2)),  # velocities: ignored by the footprint functions
        ],
        1,
    )


def test_numpy_and_torch_agree():
    a, b = _random_boxes(300, 0), _random_boxes(300, 1)
    got_np = boxes_overlap(a, b)
    got_t = boxes_overlap(torch.from_numpy(a), torch.from_numpy(b))
    assert isinstance(got_np, np.ndarray) and got_t.dtype == torch.bool
    assert got_np.tolist() == got_t.tolist() and 30 < got_np.sum() < 270
    c_np, c_t = box_corners(a), box_corners(torch.from_numpy(a))
    assert c_np.shape == (300, 4, 2) and np.allclose(c_np, c_t.numpy(), atol=1e-12)


def test_corners_of_a_known_box_and_broadcasting():
    # 4 m long along +y (yaw 90 deg), 2 m wide, centred at (1, 2): front-right is (2, 4).
    box = footprint(1.0, 2.0, 2.0, 4.0, math.pi / 2)
    assert box.shape == (5,)
    want = [[2.0, 4.0], [0.0, 4.0], [0.0, 0.0], [2.0, 0.0]]
    assert np.allclose(box_corners(box), want, atol=1e-12)
    # one box against [N] boxes broadcasts; a box overlaps itself, a far one does not
    others = np.stack([box, box + np.array([10.0, 0, 0, 0, 0])])
    assert boxes_overlap(box, others).tolist() == [True, False]


def test_overlap_is_symmetric_and_touching_counts():
    a = footprint(0.0, 0.0, 2.0, 4.0, 0.0)
    touching = footprint(4.0, 0.0, 2.0, 4.0, 0.0)  # rear edge on a's front edge
    apart = footprint(4.01, 0.0, 2.0, 4.0, 0.0)
    assert bool(boxes_overlap(a, touching)) and not bool(boxes_overlap(a, apart))
    x, y = _random_boxes(200, 2), _random_boxes(200, 3)
    assert boxes_overlap(x, y).tolist() == boxes_overlap(y, x).tolist()


def test_to_frame_rotates_then_translates():
    local = np.array([[[1.0, 0.0], [0.0, 1.0]]])
    out = to_frame(np.array([[3.0, 4.0]]), np.array([math.pi / 2]), local)
    assert np.allclose(out, [[[3.0, 5.0], [2.0, 4.0]]])


def test_bad_layout_names_the_fields():
    with pytest.raises(ValueError, match=r"\('x', 'y', 'w', 'l', 'yaw'\)"):
        box_corners(np.zeros((3, 4)))
    assert BOX_FIELDS[:5] == ("x", "y", "w", "l", "yaw")
