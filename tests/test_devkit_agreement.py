"""``inmp.metrics.DetectionAP`` against nuscenes-devkit's ``DetectionEval`` on the generated
fixture.

Made-up detections (GT jittered by 0-2 m, random scores, some dropped, some duplicated, false
positives in and beyond the class ranges) go through the devkit as a results JSON; our metric
gets exactly the boxes the devkit evaluates after its range / points filtering (read back from
the ``DetectionEval`` object). Per-class AP must agree at every devkit threshold.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytest.importorskip("nuscenes")

from nuscenes.eval.common.config import config_factory  # noqa: E402
from nuscenes.eval.common.data_classes import EvalBoxes  # noqa: E402
from nuscenes.eval.common.loaders import load_gt  # noqa: E402
from nuscenes.eval.detection.data_classes import DetectionBox  # noqa: E402
from nuscenes.eval.detection.evaluate import DetectionEval  # noqa: E402

from inmp import PEDESTRIAN, VEHICLE  # noqa: E402
from inmp.data import nuscenes_fixture as fx  # noqa: E402
from inmp.data.nuscenes import load_nuscenes  # noqa: E402
from inmp.metrics import DetectionAP  # noqa: E402

THRESHOLDS = (0.5, 1.0, 2.0, 4.0)  # detection_cvpr_2019's dist_ths
CLASSES = {"car": (VEHICLE, "vehicle"), "pedestrian": (PEDESTRIAN, "pedestrian")}
ATTRIBUTE = {"car": "vehicle.moving", "pedestrian": "pedestrian.moving"}
EVAL_SET = "mini_train"  # fixture scenes 0 and 2


@pytest.fixture(scope="module")
def nusc(tmp_path_factory):
    root = fx.make_nuscenes_fixture(
        tmp_path_factory.mktemp("nusc_ap"), n_scenes=3, n_samples=16, image_size=(18, 32)
    )
    return load_nuscenes(str(root), "v1.0-mini")


def _box(token: str, xy, name: str, score: float, size, rotation) -> dict:
    return {
        "sample_token": token,
        "translation": [float(xy[0]), float(xy[1]), 1.0],
        "size": list(size),
        "rotation": list(rotation),
        "velocity": [0.0, 0.0],
        "detection_name": name,
        "detection_score": float(score),
        "attribute_name": ATTRIBUTE[name],
    }


def make_results(nusc, gt: EvalBoxes, rng: np.random.Generator, tied_scores: bool) -> dict:
    """Detections for every sample of the split: jittered GT of car / pedestrian (and 'car' on
    trucks), 20% dropped, 15% duplicated, ~2 false positives per sample within 60 m of the ego.
    Scores are uniform, higher on average near a GT box (else AP barely rises above 0); with
    ``tied_scores`` they are rounded to 0.2 steps, so the devkit's tie order matters."""

    def score(lo: float, hi: float) -> float:
        s = rng.uniform(lo, hi)
        return round(s * 5) / 5 if tied_scores else s

    def jitter(xy) -> np.ndarray:
        r, a = rng.uniform(0.0, 2.0), rng.uniform(0.0, 2 * np.pi)
        return np.asarray(xy[:2]) + r * np.array([np.cos(a), np.sin(a)])

    results = {}
    for tok in gt.sample_tokens:
        boxes = []
        for g in gt[tok]:
            name = "car" if g.detection_name == "truck" else g.detection_name
            if name not in CLASSES or rng.random() < 0.2:
                continue
            for _ in range(2 if rng.random() < 0.15 else 1):
                boxes.append(
                    _box(tok, jitter(g.translation), name, score(0.2, 1.0), g.size, g.rotation)
                )
        lidar = nusc.get("sample_data", nusc.get("sample", tok)["data"]["LIDAR_TOP"])
        ego = np.asarray(nusc.get("ego_pose", lidar["ego_pose_token"])["translation"][:2])
        for _ in range(rng.poisson(2.0)):
            r, a = 60.0 * np.sqrt(rng.random()), rng.uniform(0.0, 2 * np.pi)
            name = str(rng.choice(list(CLASSES)))
            boxes.append(
                _box(
                    tok,
                    ego + r * np.array([np.cos(a), np.sin(a)]),
                    name,
                    score(0.0, 0.7),
                    (1.9, 4.6, 1.7),
                    (1.0, 0.0, 0.0, 0.0),
                )
            )
        results[tok] = boxes
    meta = {
        "use_camera": True,
        "use_lidar": False,
        "use_radar": False,
        "use_map": False,
        "use_external": False,
    }
    return {"meta": meta, "results": results}


def _padded(per_sample: list[list], with_scores: bool) -> tuple[torch.Tensor, ...]:
    """Boxes of car / pedestrian per sample, in the devkit's list order -> padded tensors."""
    S, D = len(per_sample), max(1, max(len(b) for b in per_sample))
    xy = torch.zeros(S, D, 7, dtype=torch.float64)
    cls = torch.zeros(S, D, dtype=torch.long)
    score = torch.zeros(S, D, dtype=torch.float64)
    ok = torch.zeros(S, D, dtype=torch.bool)
    for s, boxes in enumerate(per_sample):
        for d, b in enumerate(boxes):
            xy[s, d, :2] = torch.tensor(b.translation[:2], dtype=torch.float64)
            cls[s, d] = CLASSES[b.detection_name][0]
            score[s, d] = b.detection_score
            ok[s, d] = True
    return (xy, score, cls, ok) if with_scores else (xy, cls, ok)


def ours(ev: DetectionEval) -> dict[str, torch.Tensor]:
    """Our DetectionAP on the devkit's filtered GT and predictions (global BEV centres)."""
    tokens = ev.gt_boxes.sample_tokens
    assert list(ev.pred_boxes.sample_tokens) == list(tokens)  # sample ids in the devkit's order
    keep = lambda boxes: [b for b in boxes if b.detection_name in CLASSES]  # noqa: E731
    preds = _padded([keep(ev.pred_boxes[t]) for t in tokens], with_scores=True)
    gts = _padded([keep(ev.gt_boxes[t]) for t in tokens], with_scores=False)
    metric = DetectionAP(thresholds=THRESHOLDS)
    metric.update(*preds, *gts, sample_ids=torch.arange(len(tokens)))
    return metric.compute()


@pytest.mark.parametrize("tied_scores", [False, True], ids=["random_scores", "tied_scores"])
def test_per_class_ap_equals_devkit(nusc, tmp_path, tied_scores):
    rng = np.random.default_rng(7 if tied_scores else 3)
    gt_all = load_gt(nusc, EVAL_SET, DetectionBox)
    results = make_results(nusc, gt_all, rng, tied_scores)
    path = tmp_path / "results.json"
    path.write_text(json.dumps(results))
    ev = DetectionEval(
        nusc,
        config_factory("detection_cvpr_2019"),
        str(path),
        eval_set=EVAL_SET,
        output_dir=str(tmp_path / "eval"),
        verbose=False,
    )
    metrics, _ = ev.evaluate()
    mine = ours(ev)

    # the comparison means something: both classes present, the range filter removed boxes
    n_gt = {c: sum(b.detection_name == c for b in ev.gt_boxes.all) for c in CLASSES}
    n_all = {c: sum(b.detection_name == c for b in gt_all.all) for c in CLASSES}
    assert len(ev.gt_boxes.sample_tokens) == 32 and min(n_gt.values()) >= 32
    assert n_gt["car"] < n_all["car"]  # the 'far' car, 120 m ahead, is beyond the 50 m car range
    n_pred = sum(len(v) for v in results["results"].values())
    assert len(ev.pred_boxes.all) < n_pred  # false positives beyond the class ranges dropped
    for name, (_, ours_name) in CLASSES.items():
        devkit = [metrics.get_label_ap(name, th) for th in THRESHOLDS]
        got = [float(mine[f"AP_{ours_name}@{th:.1f}"]) for th in THRESHOLDS]
        np.testing.assert_allclose(got, devkit, rtol=0, atol=1e-6, err_msg=name)
        assert devkit[0] < devkit[1] < devkit[2] <= devkit[3] < 1.0  # the thresholds differ here
