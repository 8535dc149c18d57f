"""Detection (paper §3.2) and its losses (L_OC, L_OR) and distillation losses (§3.4)."""

import math

import pytest
import torch
import torch.nn.functional as F

from inmp import BACKGROUND, PEDESTRIAN, VEHICLE
from inmp.core.grid import BevGrid
from inmp.losses.detection import l_oc, l_oc_focal, l_or
from inmp.losses.distill import l_df, l_doc, l_dor
from inmp.model.boxes import decode_boxes, rotated_iou_pairs
from inmp.model.detection import AnchorConfig, DetectionHead, assign_targets, detect, make_anchors

GRID = BevGrid(-5.0, 5.0, -4.0, 4.0, 0.5)  # 20 x 16 cells
CFG = AnchorConfig()


def _gt(gen: torch.Generator):
    """Two samples: random vehicles / pedestrians plus padding rows (invalid, class 0)."""
    boxes = torch.zeros(2, 6, 7)
    cls = torch.zeros(2, 6, dtype=torch.long)
    valid = torch.zeros(2, 6, dtype=torch.bool)
    for b, n in ((0, 4), (1, 3)):
        c = torch.tensor([VEHICLE, PEDESTRIAN, VEHICLE, PEDESTRIAN][:n])
        veh = (c == VEHICLE).float()
        w = veh * (1.7 + 0.4 * torch.rand(n, generator=gen)) + (1 - veh) * (
            0.5 + 0.3 * torch.rand(n, generator=gen)
        )
        l = veh * (4.0 + torch.rand(n, generator=gen)) + (1 - veh) * w
        xy = (torch.rand(n, 2, generator=gen) * 2 - 1) * torch.tensor([4.0, 3.0])
        yaw = (torch.rand(n, generator=gen) * 2 - 1) * math.pi
        boxes[b, :n] = torch.cat(
            (xy, w[:, None], l[:, None], yaw[:, None], torch.randn(n, 2, generator=gen) * 3), 1
        )
        cls[b, :n], valid[b, :n] = c, True
    boxes[0, 5] = torch.tensor(
        [0.0, 0.0, 2.0, 4.0, 0.0, 0.0, 0.0]
    )  # padding that overlaps: must be ignored
    return boxes, cls, valid


def _reference_assignment(anchors, boxes, cls, valid, cfg):
    """Dense brute force: IoU of every anchor with every GT, the rules applied in plain Python."""
    flat = anchors.reshape(-1, 5)
    labels, matched = [], []
    for b in range(boxes.shape[0]):
        idx = [n for n in range(boxes.shape[1]) if valid[b, n] and cls[b, n] > 0]
        g = boxes[b, idx]
        iou = rotated_iou_pairs(flat.repeat_interleave(len(idx), 0), g.repeat(len(flat), 1)).view(
            len(flat), len(idx)
        )
        best, arg = iou.max(1)
        lab = torch.zeros(len(flat), dtype=torch.long)
        mat = torch.full((len(flat),), -1, dtype=torch.long)
        for a in range(len(flat)):
            if best[a] > 0:
                n = idx[arg[a]]
                c = int(cls[b, n])
                mat[a] = n
                lab[a] = (
                    c
                    if best[a] >= cfg.pos_iou[c - 1]
                    else (0 if best[a] < cfg.neg_iou[c - 1] else -1)
                )
        for col, n in enumerate(idx):
            a = int(iou[:, col].argmax())
            lab[a], mat[a] = cls[b, n], n
        labels.append(lab)
        matched.append(mat)
    shape = (boxes.shape[0],) + tuple(anchors.shape[:3])
    return torch.stack(labels).view(shape), torch.stack(matched).view(shape)


def test_make_anchors_layout():
    anchors = make_anchors(GRID, CFG)
    assert anchors.shape == (20, 16, 3, 5)
    xs, ys = GRID.cell_centres()
    assert torch.allclose(anchors[:, 3, 1, 0], torch.tensor(xs, dtype=torch.float32))
    assert torch.allclose(anchors[7, :, 2, 1], torch.tensor(ys, dtype=torch.float32))
    assert torch.allclose(anchors[4, 5, :, 2:], torch.tensor(CFG.sizes))


def test_assignment_matches_dense_reference():
    gen = torch.Generator().manual_seed(0)
    anchors = make_anchors(GRID, CFG)
    boxes, cls, valid = _gt(gen)
    t = assign_targets(anchors, boxes, cls, valid, CFG)
    ref_labels, ref_matched = _reference_assignment(anchors, boxes, cls, valid, CFG)
    assert t.labels.shape == (2, 20, 16, 3) and t.labels.dtype == torch.long
    assert t.reg_targets.shape == (2, 20, 16, 3, 8)
    assert torch.equal(t.labels, ref_labels)
    assert torch.equal(t.matched, ref_matched)
    assert {-1, 0, VEHICLE, PEDESTRIAN} <= set(t.labels.unique().tolist())
    # Every valid GT owns a positive anchor of its class; the padding row owns none.
    for b in range(2):
        for n in range(6):
            owned = (t.matched[b] == n) & (t.labels[b] == cls[b, n])
            assert bool(owned.any()) == bool(valid[b, n]), (b, n)
    # Positive targets decode back to their GT box; the rest are zero.
    pos = t.labels > 0
    b_idx = torch.arange(2)[:, None, None, None].expand_as(t.labels)[pos]
    decoded = decode_boxes(t.reg_targets[pos], anchors.expand(2, -1, -1, -1, -1)[pos])
    gt = boxes[b_idx, t.matched[pos]]
    assert torch.allclose(decoded[:, [0, 1, 2, 3, 5, 6]], gt[:, [0, 1, 2, 3, 5, 6]], atol=1e-4)
    assert torch.allclose(torch.cos(decoded[:, 4] - gt[:, 4]), torch.ones(len(gt)), atol=1e-5)
    assert (t.reg_targets[~pos] == 0).all()


def test_assignment_hand_case_thresholds_and_far_background():
    anchors = make_anchors(GRID, CFG)
    xs, ys = GRID.cell_centres()
    # A vehicle exactly on anchor (i=4, j=8, a=0) and a pedestrian 0.25 m off anchor (14, 3, a=2):
    # IoU(ped) = 0.45 * 0.7 / (0.98 - 0.315) = 0.47, positive only thanks to pedestrian's 0.3
    # threshold.
    veh = [xs[4], ys[8], 1.9, 4.5, 0.0, 5.0, -1.0]
    ped = [xs[14] + 0.25, ys[3], 0.7, 0.7, 0.0, 0.0, 1.0]
    boxes = torch.tensor([[veh, ped]], dtype=torch.float32)
    t = assign_targets(
        anchors, boxes, torch.tensor([[VEHICLE, PEDESTRIAN]]), torch.ones(1, 2, dtype=torch.bool)
    )
    assert t.labels[0, 4, 8, 0] == VEHICLE and t.matched[0, 4, 8, 0] == 0
    assert torch.allclose(
        t.reg_targets[0, 4, 8, 0], torch.tensor([0, 0, 0, 0, 0, 1, 5, -1.0]), atol=1e-6
    )
    assert (
        t.labels[0, 4, 8, 1] == BACKGROUND
    )  # the 90-deg anchor: IoU 1.9^2 / (2 * 8.55 - 3.61) = 0.27
    assert t.labels[0, 14, 3, 2] == PEDESTRIAN and t.labels[0, 15, 3, 2] == PEDESTRIAN
    # Anchors that barely touch an agent are background; those beyond reach match nothing.
    assert (t.labels[0, 9:12] == BACKGROUND).all() and (t.matched[0, 9:12] >= 0).any()
    assert (t.labels[0, :, 15:] == BACKGROUND).all() and (t.matched[0, :, 15:] == -1).all()


def test_no_agents_gives_background_and_finite_losses():
    anchors = make_anchors(GRID, CFG)
    for n in (0, 2):  # no rows at all, or only padding rows
        t = assign_targets(
            anchors,
            torch.zeros(1, n, 7),
            torch.zeros(1, n, dtype=torch.long),
            torch.zeros(1, n, dtype=torch.bool),
        )
        assert (
            (t.labels == BACKGROUND).all()
            and (t.matched == -1).all()
            and (t.reg_targets == 0).all()
        )
    logits = torch.zeros(1, 20, 16, 3, 3)
    # No positives: OHEM keeps neg_ratio x 1 negatives, normalised by 1.
    assert l_oc(logits, t.labels, neg_ratio=3.0).item() == pytest.approx(3 * math.log(3), rel=1e-5)
    assert l_or(torch.ones(1, 20, 16, 3, 8), t.reg_targets, t.labels).item() == 0.0


def test_assignment_rejects_bad_shapes():
    anchors = make_anchors(GRID, CFG)
    with pytest.raises(ValueError, match="gt_boxes"):
        assign_targets(
            anchors,
            torch.zeros(1, 3, 5),
            torch.zeros(1, 3, dtype=torch.long),
            torch.zeros(1, 3, dtype=torch.bool),
        )
    with pytest.raises(ValueError, match="pos_iou"):
        AnchorConfig(pos_iou=(0.5,))


def test_head_shapes_and_prior():
    torch.manual_seed(0)
    head = DetectionHead(16, num_anchors=3, hidden=32)
    cls, reg = head(torch.randn(2, 16, 20, 20))
    assert cls.shape == (2, 20, 20, 3, 3) and reg.shape == (2, 20, 20, 3, 8)
    p_bg = cls.softmax(-1)[..., BACKGROUND]
    assert p_bg.mean().item() == pytest.approx(0.99, abs=5e-3)
    assert p_bg.min().item() > 0.95
    assert reg.abs().max().item() < 1.0


def test_detect_suppresses_duplicates_and_pads():
    anchors = make_anchors(GRID, CFG)
    cls = torch.full((1, 20, 16, 3, 3), -10.0)
    cls[..., BACKGROUND] = 10.0
    reg = torch.zeros(1, 20, 16, 3, 8)
    reg[..., 5] = 1.0  # cos = 1: the anchor's own heading
    cls[0, 5, 5, 0] = torch.tensor([0.0, 3.0, 0.0])  # vehicle, p = 0.91
    cls[0, 5, 6, 0] = torch.tensor([0.0, 2.0, 0.0])  # its neighbour 0.5 m away: duplicate
    cls[0, 15, 2, 2] = torch.tensor([0.0, 0.0, 1.5])  # pedestrian, p = 0.69
    reg[0, 15, 2, 2, 6] = 2.0  # vx
    det = detect(cls, reg, anchors, score_thresh=0.3, nms_iou=0.2, max_det=5)
    assert det.boxes.shape == (1, 5, 7) and det.cls.dtype == torch.long
    assert det.valid[0].tolist() == [True, True, False, False, False]
    assert det.cls[0, :2].tolist() == [VEHICLE, PEDESTRIAN]
    assert det.scores[0, 0].item() == pytest.approx(math.exp(3) / (2 + math.exp(3)), abs=1e-5)
    assert torch.allclose(det.boxes[0, 0, :5], anchors[5, 5, 0])
    assert torch.allclose(det.boxes[0, 1], torch.cat((anchors[15, 2, 2], torch.tensor([2.0, 0.0]))))
    # A class-agnostic duplicate of the vehicle as a pedestrian is kept (class-wise NMS).
    cls[0, 5, 5, 1] = torch.tensor([0.0, 0.0, 2.5])
    det = detect(cls, reg, anchors, score_thresh=0.3, nms_iou=0.2, max_det=5)
    assert det.valid[0].sum() == 3
    det = detect(cls, reg, anchors, score_thresh=0.99, max_det=5)
    assert not det.valid.any() and (det.cls == 0).all()


def test_l_oc_matches_cross_entropy():
    gen = torch.Generator().manual_seed(1)
    logits = torch.randn(1, 2, 3, 1, 3, generator=gen)
    labels = torch.tensor([[[[1], [0], [-1]], [[2], [0], [0]]]])
    flat, lab = logits.view(-1, 3), labels.view(-1)
    keep = lab >= 0
    ref_all = F.cross_entropy(flat[keep], lab[keep], reduction="sum") / 2
    assert l_oc(logits, labels, neg_ratio=None).item() == pytest.approx(ref_all.item(), rel=1e-6)
    # OHEM with ratio 1: two positives keep the two hardest of the three negatives.
    ce = F.cross_entropy(flat, lab.clamp(min=0), reduction="none")
    neg = (lab == 0).nonzero().squeeze(1)
    hardest = neg[ce[neg].argsort(descending=True)[:2]]
    ref_ohem = (ce[lab > 0].sum() + ce[hardest].sum()) / 2
    assert l_oc(logits, labels, neg_ratio=1.0).item() == pytest.approx(ref_ohem.item(), rel=1e-6)


def test_l_oc_focal_matches_a_hand_computed_case():
    """Two anchors by hand, then a loop reference: -a_t (1 - p_t)^g log p_t over non-ignored
    anchors / positives; gamma 0 with alpha 0.5 is half the plain cross-entropy."""
    logits = torch.log(torch.tensor([[0.7, 0.2, 0.1], [0.5, 0.4, 0.1], [0.2, 0.2, 0.6]]))
    labels = torch.tensor([0, 1, -1]).view(1, 1, 3, 1)
    x = logits.view(1, 1, 3, 1, 3)
    hand = (0.75 * 0.3**2 * -math.log(0.7) + 0.25 * 0.6**2 * -math.log(0.4)) / 1
    assert l_oc_focal(x, labels, gamma=2.0, alpha=0.25).item() == pytest.approx(hand, rel=1e-6)
    gen = torch.Generator().manual_seed(2)
    logits = torch.randn(2, 3, 2, 2, 3, generator=gen)
    labels = torch.randint(-1, 3, (2, 3, 2, 2), generator=gen)
    ref, npos = 0.0, max(int((labels > 0).sum()), 1)
    for lg, lb in zip(logits.view(-1, 3), labels.view(-1)):
        if lb >= 0:
            p = lg.softmax(-1)[lb]
            ref += -(0.3 if lb > 0 else 0.7) * (1 - p) ** 1.5 * torch.log(p)
    assert l_oc_focal(logits, labels, 1.5, 0.3).item() == pytest.approx(float(ref) / npos, rel=1e-5)
    ce = l_oc(logits, labels, neg_ratio=None)
    assert l_oc_focal(logits, labels, 0.0, 0.5).item() == pytest.approx(0.5 * ce.item(), rel=1e-5)
    with pytest.raises(ValueError, match="focal_alpha"):
        l_oc_focal(logits, labels, 2.0, 1.0)


def test_l_or_and_l_dor_values():
    labels = torch.tensor([1, 0, 2, -1]).view(1, 2, 2, 1)
    target = torch.randn(1, 2, 2, 1, 8)
    assert l_or(target.clone(), target, labels).item() == 0.0
    pred = target.clone()
    pred[0, 0, 0, 0, 3] += 1.0  # positive: SL1(1) with beta 1/9 is 1 - 1/18
    pred[0, 0, 1, 0] += 5.0  # background: not counted
    assert l_or(pred, target, labels).item() == pytest.approx((1 - 1 / 18) / 2, rel=1e-6)

    gt = torch.zeros(1, 2, 2, 1, 8)
    student = torch.zeros(1, 2, 2, 1, 8)
    teacher = torch.zeros(1, 2, 2, 1, 8)
    student[0, 0, 0, 0, 0], teacher[0, 0, 0, 0, 0] = 0.1, 1.0  # student closer: 0
    student[0, 0, 0, 0, 1], teacher[0, 0, 0, 0, 1] = 2.0, 0.5  # student further: SL1(1.5)
    student[0, 1, 0, 0, 2], teacher[0, 1, 0, 0, 2] = (
        -0.05,
        0.0,
    )  # further, inside beta: 0.5 d^2 / beta
    student[0, 0, 1, 0, 4], teacher[0, 0, 1, 0, 4] = 3.0, 0.0  # background anchor: not counted
    expected = ((1.5 - 1 / 18) + 0.5 * 0.05**2 * 9) / 2
    assert l_dor(student, teacher, gt, labels).item() == pytest.approx(expected, rel=1e-5)
    assert l_dor(teacher, teacher, gt, labels).item() == 0.0


def test_l_doc_and_l_df_values():
    gen = torch.Generator().manual_seed(2)
    s, t = torch.randn(2, 3, 3, 2, 3, generator=gen), torch.randn(2, 3, 3, 2, 3, generator=gen)
    manual = -(t.softmax(-1) * s.log_softmax(-1)).sum(-1).mean()
    assert l_doc(s, t).item() == pytest.approx(manual.item(), rel=1e-6)
    manual_t2 = -((t / 2).softmax(-1) * (s / 2).log_softmax(-1)).sum(-1).mean() * 4
    assert l_doc(s, t, temperature=2.0).item() == pytest.approx(manual_t2.item(), rel=1e-6)
    mask = torch.zeros(2, 3, 3, 2, dtype=torch.bool)
    mask[1, 2, 0, 1] = True
    one = -(t[1, 2, 0, 1].softmax(-1) * s[1, 2, 0, 1].log_softmax(-1)).sum()
    assert l_doc(s, t, mask=mask).item() == pytest.approx(one.item(), rel=1e-6)

    f = torch.randn(2, 4, 5, 5, generator=gen)
    assert l_df(f, f.clone()).item() == 0.0
    assert l_df(f, f + 0.5).item() == pytest.approx(0.5, rel=1e-6)
    with pytest.raises(ValueError, match="F_b"):
        l_df(f, f[:, :2])


def test_teacher_gets_no_gradient():
    gen = torch.Generator().manual_seed(3)
    labels = torch.tensor([1, 0, 2, 1]).view(1, 2, 2, 1)
    cls_s = torch.randn(1, 2, 2, 1, 3, generator=gen, requires_grad=True)
    cls_t = torch.randn(1, 2, 2, 1, 3, generator=gen, requires_grad=True)
    reg_s = torch.randn(1, 2, 2, 1, 8, generator=gen, requires_grad=True)
    reg_t = torch.randn(1, 2, 2, 1, 8, generator=gen, requires_grad=True)
    f_s = torch.randn(1, 4, 3, 3, generator=gen, requires_grad=True)
    f_t = torch.randn(1, 4, 3, 3, generator=gen, requires_grad=True)
    gt = torch.randn(1, 2, 2, 1, 8, generator=gen)
    loss = l_doc(cls_s, cls_t) + l_dor(reg_s, reg_t, gt, labels) + l_df(f_s, f_t)
    loss.backward()
    assert cls_t.grad is None and reg_t.grad is None and f_t.grad is None
    for s in (cls_s, reg_s, f_s):
        assert s.grad is not None and s.grad.abs().sum() > 0


def test_end_to_end_losses_backprop_through_head():
    torch.manual_seed(4)
    head = DetectionHead(8, CFG.num_anchors, hidden=16)
    anchors = make_anchors(GRID, CFG)
    boxes, cls, valid = _gt(torch.Generator().manual_seed(5))
    t = assign_targets(anchors, boxes, cls, valid, CFG)
    c, r = head(torch.randn(2, 8, 20, 16))
    loss = l_oc(c, t.labels) + l_or(r, t.reg_targets, t.labels)
    loss.backward()
    assert torch.isfinite(loss) and loss.item() > 0
    assert head.cls[-1].weight.grad.abs().sum() > 0 and head.reg[-1].weight.grad.abs().sum() > 0


def test_relative_velocity_targets_decode_to_the_absolute_velocity():
    """AnchorConfig.vel_relative: targets are v - (v_sdv, 0); InmpNet.detect adds it back, so
    perfect relative targets decode to the true (absolute) velocities, padding untouched."""
    from inmp.jobs.config import group_config
    from inmp.jobs.schema import build_net

    m = group_config("model", "tiny", {"anchors": {"vel_relative": True, "vel_scale": 10.0}})
    net = build_net(m, group_config("planner", "interactive"))
    boxes = torch.zeros(2, 3, 7)
    boxes[:, :2] = torch.tensor(
        [[4.5, 0.5, 1.9, 4.5, 0.0, 21.0, 0.5], [-8.5, 4.5, 1.9, 4.5, 0.0, 17.0, 0.0]]
    )
    cls = torch.tensor([[VEHICLE, VEHICLE, 0]] * 2)
    valid = torch.tensor([[True, True, False]] * 2)
    ego_speed = torch.tensor([20.0, 15.0])
    rel = net.sdv_relative(boxes, ego_speed, valid)
    assert rel[0, 0, 5] == pytest.approx(1.0) and rel[1, 1, 5] == pytest.approx(2.0)
    assert torch.equal(rel[:, 2], boxes[:, 2])  # padding rows keep zeros
    tg = assign_targets(net.anchors, rel, cls, valid, net.anchor_cfg)
    pos = tg.labels > 0
    # vx targets / vel_scale: sample 0 (SDV 20 m/s) 0.1 and -0.3, sample 1 (15 m/s) 0.6 and 0.2
    for b, want in ((0, {0.1, -0.3}), (1, {0.6, 0.2})):
        got = {round(v, 4) for v in tg.reg_targets[b][..., 6][pos[b]].tolist()}
        assert got == want
    logits = torch.full((*tg.labels.shape, 3), -10.0)
    logits[..., 0] = 10.0
    logits[pos] = torch.tensor([-10.0, 10.0, -10.0])
    d = net.detect(logits, tg.reg_targets, ego_speed)
    for b in range(2):
        got = d.boxes[b, d.valid[b]]
        for want in boxes[b, :2]:
            near = (got[:, :2] - want[:2]).norm(dim=-1) < 1e-3
            assert near.any() and torch.allclose(got[near][0, 5:7], want[5:7], atol=1e-4)
    plain = build_net(group_config("model", "tiny"), group_config("planner", "interactive"))
    assert torch.equal(plain.sdv_relative(boxes, ego_speed, valid), boxes)
    # the head sees the SDV's speed (one more input channel) only with relative velocities
    C = net.bev_cfg.bev_channels
    assert net.head.cls[0].in_channels == C + 1 and plain.head.cls[0].in_channels == C
    F_b = torch.randn(2, C, *net.bev_cfg.grid.shape)
    _, r1 = net.heads(F_b, ego_speed)
    _, r2 = net.heads(F_b, ego_speed + 5.0)
    assert not torch.allclose(r1, r2)
