"""Box geometry: corners (inmp.core.boxes), exact rotated IoU, rotated NMS and the box coding
(inmp.model.boxes)."""

import math

import pytest
import torch

from inmp.core.boxes import box_corners
from inmp.model.boxes import (
    decode_boxes,
    encode_boxes,
    rotated_iou_matrix,
    rotated_iou_pairs,
    rotated_nms,
    wrap_angle,
)


def _box(x, y, w, l, yaw):
    return torch.tensor([[x, y, w, l, yaw]], dtype=torch.float64)


def _random_boxes(n: int, gen: torch.Generator, extent: float = 3.0) -> torch.Tensor:
    xy = (torch.rand(n, 2, generator=gen, dtype=torch.float64) * 2 - 1) * extent
    wl = 0.5 + 4 * torch.rand(n, 2, generator=gen, dtype=torch.float64)
    yaw = (torch.rand(n, 1, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
    return torch.cat((xy, wl, yaw), 1)


def _sampled_iou(a, b, k=300):
    """Brute-force IoU without clipping: the fraction of a k x k midpoint grid over box a
    (in a's own frame) that falls inside box b gives the intersection area."""
    x, y, w, l, yaw = a.tolist()
    u = (torch.arange(k, dtype=torch.float64) + 0.5) / k - 0.5
    pu, pv = torch.meshgrid(u * l, u * w, indexing="ij")
    px = x + pu * math.cos(yaw) - pv * math.sin(yaw)
    py = y + pu * math.sin(yaw) + pv * math.cos(yaw)
    bx, by, bw, bl, byaw = b.tolist()
    du, dv = px - bx, py - by
    along = du * math.cos(byaw) + dv * math.sin(byaw)
    across = -du * math.sin(byaw) + dv * math.cos(byaw)
    inside = (along.abs() <= bl / 2) & (across.abs() <= bw / 2)
    inter = inside.double().mean().item() * w * l
    return inter / (w * l + bw * bl - inter)


def test_corners_are_ccw_and_placed():
    c = box_corners(_box(1.0, 2.0, 2.0, 4.0, math.pi / 2))[0]
    # yaw 90 deg: the heading is +y, so the front-right corner is at (x + w/2, y + l/2).
    expected = torch.tensor([[2.0, 4.0], [0.0, 4.0], [0.0, 0.0], [2.0, 0.0]], dtype=torch.float64)
    assert torch.allclose(c, expected, atol=1e-12)
    shoelace = 0.5 * sum(
        c[i, 0] * c[(i + 1) % 4, 1] - c[i, 1] * c[(i + 1) % 4, 0] for i in range(4)
    )
    assert shoelace.item() == pytest.approx(8.0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_iou_analytic_cases(dtype):
    a = torch.tensor(
        [
            [0, 0, 2, 4, 0.3],
            [0, 0, 2, 4, 0],
            [0, 0, 2, 4, 0],
            [3, -1, 2, 2, 0.7],
            [0, 0, 2, 2, 0],
            [5, 5, 1, 3, 1.0],
        ],
        dtype=dtype,
    )
    b = torch.tensor(
        [
            [0, 0, 2, 4, 0.3],  # identical
            [1, 0.5, 2, 4, 0],  # axis-aligned: overlap 3 x 1.5 = 4.5, union 16 - 4.5
            [10, 0, 2, 4, 0],  # disjoint
            [3, -1, 2, 2, 0.7 + math.pi / 2],  # square rotated 90 deg is itself
            [0, 0, 2, 2, math.pi / 4],  # 45 deg square: octagon 8 (sqrt2 - 1), IoU 1/sqrt2
            [5, 5, 1, 3, 1.0 + math.pi],  # heading flipped: same footprint
        ],
        dtype=dtype,
    )
    expected = torch.tensor([1.0, 4.5 / 11.5, 0.0, 1.0, 1 / math.sqrt(2), 1.0], dtype=dtype)
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    assert torch.allclose(rotated_iou_pairs(a, b), expected, atol=tol)
    # IoU is symmetric.
    assert torch.allclose(rotated_iou_pairs(b, a), expected, atol=tol)


def test_iou_contained_box():
    a, b = _box(0, 0, 4, 6, 0.4), _box(0.2, -0.1, 1, 2, 1.3)  # b fully inside a
    assert rotated_iou_pairs(a, b).item() == pytest.approx(2.0 / 24.0, abs=1e-12)


def test_iou_matches_point_sampling():
    gen = torch.Generator().manual_seed(3)
    a, b = _random_boxes(24, gen), _random_boxes(24, gen)
    got = rotated_iou_pairs(a, b)
    ref = torch.tensor([_sampled_iou(a[i], b[i]) for i in range(len(a))], dtype=torch.float64)
    assert (ref > 0.05).sum() >= 10, "the random pairs must mostly overlap to test anything"
    assert torch.allclose(got, ref, atol=1e-3)
    # float32 agrees with float64.
    assert torch.allclose(rotated_iou_pairs(a.float(), b.float()).double(), got, atol=1e-5)


def test_iou_matrix_matches_pairs():
    gen = torch.Generator().manual_seed(4)
    a, b = _random_boxes(7, gen, 2.5), _random_boxes(5, gen, 5.0)
    m = rotated_iou_matrix(a, b)
    ref = rotated_iou_pairs(a.repeat_interleave(5, 0), b.repeat(7, 1)).view(7, 5)
    assert m.shape == (7, 5)
    assert torch.allclose(m, ref, atol=1e-12)
    assert (m == 0).any() and (m > 0).any()


def test_bad_box_shape_raises():
    with pytest.raises(ValueError, match="x, y, w, l, yaw"):
        rotated_iou_pairs(torch.zeros(3, 4), torch.zeros(3, 5))


def test_nms_keeps_best_of_overlapping_and_separate_boxes():
    boxes = torch.tensor(
        [[0, 0, 2, 4, 0], [0.2, 0, 2, 4, 0.05], [10, 0, 2, 4, 0], [0, 0, 2, 4, 1.0]]
    )
    scores = torch.tensor([0.6, 0.9, 0.5, 0.1])
    keep = rotated_nms(boxes, scores, iou_thresh=0.3)
    # box 1 beats box 0 (overlapping); box 2 is far away; box 3 overlaps box 1 at 0.3 < IoU.
    assert rotated_iou_pairs(boxes[1:2], boxes[3:4]).item() > 0.3
    assert keep.tolist() == [1, 2]
    # Class-wise: box 3 of another class survives.
    keep_cls = rotated_nms(boxes, scores, 0.3, labels=torch.tensor([1, 1, 1, 2]))
    assert keep_cls.tolist() == [1, 2, 3]
    assert rotated_nms(boxes[:0], scores[:0], 0.3).numel() == 0


def test_nms_matches_python_greedy_reference():
    gen = torch.Generator().manual_seed(5)
    boxes = _random_boxes(60, gen, extent=6.0)
    scores = torch.rand(60, generator=gen, dtype=torch.float64)
    labels = torch.randint(1, 3, (60,), generator=gen)
    iou = (
        rotated_iou_pairs(boxes.repeat_interleave(60, 0), boxes.repeat(60, 1)).view(60, 60).tolist()
    )
    for thr in (0.1, 0.4):
        for lab in (None, labels):
            order = sorted(range(60), key=lambda i: -scores[i].item())
            keep_ref = []
            for i in order:
                if all(
                    (lab is not None and lab[i] != lab[j]) or iou[i][j] <= thr for j in keep_ref
                ):
                    keep_ref.append(i)
            got = rotated_nms(boxes, scores, thr, labels=lab).tolist()
            assert got == keep_ref
            assert 1 < len(got) < 60


def test_encode_decode_round_trip():
    gen = torch.Generator().manual_seed(6)
    boxes = torch.cat(
        (_random_boxes(50, gen, 40.0), torch.randn(50, 2, generator=gen, dtype=torch.float64) * 8),
        1,
    )
    anchors = _random_boxes(50, gen, 40.0)
    for vel_scale in (1.0, 10.0):
        reg = encode_boxes(boxes, anchors, vel_scale)
        assert reg.shape == (50, 8)
        assert torch.allclose(reg[:, 4] ** 2 + reg[:, 5] ** 2, torch.ones(50, dtype=torch.float64))
        back = decode_boxes(reg, anchors, vel_scale)
        assert torch.allclose(back[:, [0, 1, 2, 3, 5, 6]], boxes[:, [0, 1, 2, 3, 5, 6]], atol=1e-9)
        assert torch.allclose(
            wrap_angle(back[:, 4] - boxes[:, 4]), torch.zeros(50, dtype=torch.float64), atol=1e-9
        )
    # Hand case: the anchor itself encodes to zeros (cos 1) and dx is normalised by the diagonal.
    a = torch.tensor([[1.0, 2.0, 3.0, 4.0, 0.5]])
    reg = encode_boxes(torch.tensor([[6.0, 2.0, 3.0, 4.0, 0.5, 0.0, 0.0]]), a)
    assert torch.allclose(reg, torch.tensor([[1.0, 0, 0, 0, 0, 1, 0, 0]]), atol=1e-6)
