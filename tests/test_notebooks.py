"""The analysis notebooks run on a results dir (nbclient, as CI does) and are committed clean;
plus the pictures they are made of (inmp.report.figures, inmp.report.notebook) and their logger
callback (inmp.lit.media)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import nbformat
import numpy as np
import pytest
import torch

from inmp.core.grid import BevGrid
from tests.helpers.fakes import random_batch
from tests.helpers.notebooks import NOTEBOOKS, execute_notebook, notebook_outputs
from tests.helpers.results_dir import make_results_dir

NAMES = ("tables.ipynb", "qualitative.ipynb")


@pytest.fixture(scope="module")
def results_dir(tmp_path_factory) -> Path:
    return make_results_dir(tmp_path_factory.mktemp("results"))


@pytest.mark.parametrize("name", NAMES)
def test_committed_notebooks_have_no_outputs(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code[0].metadata.get("tags") == ["parameters"]
    assert 'RESULTS_DIR = os.environ.get("INMP_RESULTS_DIR", "../outputs")' in code[0].source
    for c in code:
        assert c.outputs == [] and c.execution_count is None, (
            f"{name}: strip the outputs before committing"
        )


def test_tables_notebook_runs(results_dir, monkeypatch):
    nb = execute_notebook("tables.ipynb", results_dir, monkeypatch)
    outs = notebook_outputs(nb)
    assert not [o for o in outs if o.output_type == "error"]
    pngs = [o for o in outs if "image/png" in o.get("data", {})]
    assert len(pngs) == 2  # SR per Table 4 variant, SR per Table 3 approach
    html = "".join(o.get("data", {}).get("text/html", "") for o in outs)
    for row in (
        "NINMP-S",
        "INMP-S-ND",
        "INMP-T",
        "CIL",
        "VTP",
        "(a) INMP-S",
        "(e) INMP-S",
        "FCOS3D",
        "DSDNet",
    ):
        assert row in html
    assert "non-finite loss" in html and "truncated" in html  # the failures table
    text = "".join(o.get("text", "") for o in outs)
    assert "26 run dirs" in text and "3 failed" in text


def test_qualitative_notebook_runs_on_ground_truth(results_dir, monkeypatch):
    nb = execute_notebook("qualitative.ipynb", results_dir, monkeypatch)
    outs = notebook_outputs(nb)
    assert not [o for o in outs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outs)
    assert "checkpoint: None" in text
    assert (
        "no closed-loop episode with a video from each of ['ninmp_s', 'inmp_s']" in text
    )  # Fig. 5
    assert (
        len([o for o in outs if "image/png" in o.get("data", {})]) == 2 + 1 + 1
    )  # 2 BEV, cameras, strip


def test_bev_image_draws_boxes_and_plan_where_they_are():
    from inmp.report import figures
    from inmp.world.preview import CLASS_COLOURS, EGO_COLOUR

    grid = BevGrid(-24.0, 24.0, -24.0, 24.0, 1.5)
    batch = random_batch(1, (32, 88), grid.shape)
    batch.hd_map.zero_()
    batch.agent_valid[:] = False
    batch.agent_valid[0, 0] = True
    batch.agent_boxes[0, 0] = torch.tensor(
        [12.0, 8.0, 2.0, 5.0, 0.0, 0.0, 0.0]
    )  # ahead, on the left
    batch.ego_future.zero_()  # keep the ego's green to its box
    img = figures.bev_image(batch, grid, 0, legend=False, size=4.0)
    assert img.dtype == np.uint8 and img.shape == (400, 400, 3)

    def where(img: np.ndarray, rgb) -> np.ndarray:
        """Mean (row, col) of the pixels of colour ``rgb``."""
        ys, xs = np.nonzero(np.abs(img.astype(int) - np.array(rgb)).sum(-1) < 30)
        assert len(ys), f"no pixel of colour {rgb}"
        return np.array([ys.mean(), xs.mean()])

    car, ego = where(img, CLASS_COLOURS[1]), where(img, EGO_COLOUR)
    assert car[0] < ego[0] - 20 and car[1] < ego[1] - 10  # forward is up, left is left
    plan = {
        "boxes": batch.agent_boxes,
        "cls": batch.agent_cls,
        "valid": batch.agent_valid,
        "scores": torch.ones(1, 6),
        "actor_boxes": batch.agent_boxes[:, :1],
        "actor_valid": torch.ones(1, 1, dtype=torch.bool),
        "predictions": batch.agent_future[:, :1],
        "ego_plan": torch.tensor([[[2.0 * k, -1.5 * k, 0.0] for k in range(1, 9)]]),
    }
    red = where(
        figures.bev_image(batch, grid, 0, plan, legend=False, size=4.0), figures.PLAN_COLOUR
    )
    assert red[0] < ego[0] - 10 and red[1] > ego[1] + 10  # the plan goes forward and to the right


def test_media_callback_writes_png_and_logs_images(tmp_path):
    from inmp.lit.media import BevMediaCallback, log_video

    class ImageLogger:
        def __init__(self):
            self.calls = []

        def log_image(self, key, images, step=None, **kw):
            self.calls.append((key, images[0].shape, step, kw["caption"]))

    wandb_like, csv_like = ImageLogger(), SimpleNamespace(save_dir=str(tmp_path))
    grid = {"x_min": -24.0, "x_max": 24.0, "y_min": -24.0, "y_max": 24.0, "res": 1.5}
    trainer = SimpleNamespace(
        sanity_checking=False,
        is_global_zero=True,
        global_step=7,
        loggers=[wandb_like, csv_like],
        default_root_dir=str(tmp_path),
        datamodule=SimpleNamespace(grid=grid),
    )
    cb = BevMediaCallback(every_n_val_steps=2, size=2.0)
    batch = random_batch(2, (32, 88), (32, 32))
    for i in range(3):
        cb.on_validation_batch_end(trainer, SimpleNamespace(), None, batch, i)
    assert [c[0] for c in wandb_like.calls] == ["val/bev", "val/bev"]  # batches 1 and 3
    assert wandb_like.calls[0][1][2] == 3 and wandb_like.calls[0][2] == 7
    assert sorted(p.name for p in (tmp_path / "media").iterdir()) == [
        "val_bev_step0000007_v00001.png",
        "val_bev_step0000007_v00003.png",
    ]
    frames = np.zeros((4, 32, 48, 3), np.uint8)
    frames[:, :, :24] = 255
    path = log_video(csv_like, frames, "eval/closed_loop")
    assert path == tmp_path / "media" / "eval_closed_loop.mp4" and path.stat().st_size > 0
    with pytest.raises(ValueError, match=r"\[T, H, W, 3\] uint8"):
        log_video(None, frames[..., 0], "x", out_dir=tmp_path)


def test_load_module_plans_without_the_teacher(tmp_path):
    """A distilled student's checkpoint loads without its teacher and its plan is drawn."""
    import copy

    import lightning
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf, open_dict

    from inmp.jobs.config import conf_dir
    from inmp.lit.modules import StudentModule
    from inmp.report import figures, notebook

    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = compose(
            config_name="train",
            overrides=["experiment=inmp_s_nd", "data=synthetic_tiny", "model=tiny"],
        )
    with open_dict(cfg):
        cfg.paths = {
            "root_dir": str(tmp_path),
            "output_dir": str(tmp_path),
            "cache_dir": str(tmp_path / "cache"),
        }
    cfg = OmegaConf.to_container(cfg, resolve=True)
    module = StudentModule(cfg)
    distilled = copy.deepcopy(cfg)
    distilled["loss"].update(do=True, dp=True, df=True)
    distilled["teacher"]["ckpt"] = str(tmp_path / "no_such_teacher.ckpt")
    ckpt = tmp_path / "run" / "checkpoints" / "last.ckpt"
    ckpt.parent.mkdir(parents=True)
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": {"cfg": distilled},
            "pytorch-lightning_version": lightning.__version__,
        },
        ckpt,
    )
    assert notebook.find_checkpoint(tmp_path) == ckpt
    loaded = notebook.load_module(ckpt)
    assert isinstance(loaded, StudentModule) and loaded.teacher is None and not loaded.training
    grid = BevGrid(**cfg["data"]["grid"])
    batch = random_batch(1, cfg["data"]["image_size"], grid.shape)
    torch.manual_seed(0)  # inference samples the candidates from the global RNG
    plan = loaded.plan(batch)
    torch.manual_seed(0)
    torch.testing.assert_close(plan["ego_plan"], module.eval().plan(batch)["ego_plan"])
    red = (
        np.abs(
            figures.bev_image(batch, grid, 0, plan, legend=False).astype(int)
            - np.array(figures.PLAN_COLOUR)
        ).sum(-1)
        < 30
    )
    assert red.sum() > 20  # tau_0* is drawn


def test_episode_videos_by_seed_and_experiment(tmp_path):
    """Fig. 5's input: videos keyed by seed and experiment; a Table 4 (b)-(d) job records
    experiment inmp_s but is not INMP-S; (e) is; an eval-only dir names its experiment in
    eval.json."""
    import json
    import time

    from inmp.report import notebook

    def job(
        name: str,
        exp: str,
        overrides: list[str],
        seeds: tuple[int, ...],
        record: str = "metrics.json",
    ):
        d = tmp_path / name
        d.mkdir()
        (d / record).write_text(json.dumps({"experiment": exp, "overrides": overrides}))
        for s in seeds:
            (d / f"episode_{s}.mp4").write_bytes(b"\0")
            time.sleep(0.01)
        return d

    job("ni", "ninmp_s", ["experiment=ninmp_s"], (30000, 30001))
    job("b", "inmp_s", ["+ablation=b"], (30000,))
    e = job("e", "inmp_s", ["+ablation=e"], (30000,))
    job("cil", "cil", [], (30002,), record="eval.json")
    (tmp_path / "stray").mkdir()
    (tmp_path / "stray" / "episode_30000.mp4").write_bytes(b"\0")  # no record: whose?
    (tmp_path / "ni" / "episode_x.mp4").write_bytes(b"\0")  # not a seed
    videos = notebook.episode_videos(tmp_path)
    assert {s: sorted(v) for s, v in videos.items()} == {
        30000: ["inmp_s", "ninmp_s"],
        30001: ["ninmp_s"],
        30002: ["cil"],
    }
    assert videos[30000]["inmp_s"] == e / "episode_30000.mp4"


def test_find_checkpoint_prefers_the_experiment_then_best_then_newest(tmp_path):
    import json
    import time

    from inmp.report import notebook

    def run(name: str, stage: str, exp: str, overrides: list[str], ckpts: tuple[str, ...]) -> Path:
        d = tmp_path / name
        (d / "checkpoints").mkdir(parents=True)
        (d / "metrics.json").write_text(
            json.dumps({"stage": stage, "experiment": exp, "overrides": overrides})
        )
        for c in ckpts:
            (d / "checkpoints" / c).write_bytes(b"\0")
            time.sleep(0.01)
        return d / "checkpoints"

    s = run("s", "student", "inmp_s", ["experiment=inmp_s"], ("best-100.ckpt", "last.ckpt"))
    t = run("t", "teacher", "inmp_t", [], ("last.ckpt",))
    d = run("d", "student", "inmp_s", ["+ablation=d"], ("best-150.ckpt", "crash.ckpt"))
    run("cil", "baseline", "cil", [], ("best-200.ckpt",))  # newest, but not drawable
    assert (
        notebook.find_checkpoint(tmp_path) == d / "best-150.ckpt"
    )  # best-* before a newer last, crash never
    assert (
        notebook.find_checkpoint(tmp_path, prefer="inmp_s") == s / "best-100.ckpt"
    )  # not the (d) job
    assert notebook.find_checkpoint(tmp_path, prefer="inmp_t") == t / "last.ckpt"
    assert (
        notebook.find_checkpoint(tmp_path, prefer="ego_mlp") == d / "best-150.ckpt"
    )  # none: any INMP
    assert (
        notebook.find_checkpoint(tmp_path, stages=("baseline",))
        == tmp_path / "cil" / "checkpoints" / "best-200.ckpt"
    )


def test_metric_bars_clip_rate_intervals_to_0_100():
    import pandas as pd
    from matplotlib.collections import LineCollection

    from inmp.report import figures

    t = pd.DataFrame(
        {
            "SR (%)": [10.0, 95.0, 0.0],
            "SR (%) ±95%": [150.0, 20.0, float("nan")],
            "SR (%) [paper, CARLA]": [80.0, 90.0, float("nan")],
        },
        index=["a", "b", "c"],
    )
    ax = figures.metric_bars(t, "SR (%)").axes[0]
    (bars,) = [c for c in ax.collections if isinstance(c, LineCollection)]
    ys = np.concatenate([np.asarray(seg).reshape(-1, 2)[:, 1] for seg in bars.get_segments()])
    ys = ys[np.isfinite(ys)]  # row c has no interval
    assert ys.min() == 0.0 and ys.max() == 100.0  # 10 ± 150 -> [0, 100]; 95 ± 20 -> [75, 100]
    assert sorted({round(y, 6) for y in ys}) == [0.0, 75.0, 100.0]
    # other metrics keep their symmetric interval
    t2 = pd.DataFrame({"L2 (m)": [2.0], "L2 (m) ±95%": [3.0]}, index=["a"])
    (bars,) = [
        c
        for c in figures.metric_bars(t2, "L2 (m)").axes[0].collections
        if isinstance(c, LineCollection)
    ]
    assert sorted(bars.get_segments()[0][:, 1]) == [-1.0, 5.0]


def test_metric_bars_draw_the_pooled_interval_of_a_rate():
    import pandas as pd
    from matplotlib.collections import LineCollection

    from inmp.report import figures

    t = pd.DataFrame(
        {"SR (%)": [90.0], "SR (%) 95% lo": [79.85], "SR (%) 95% hi": [95.34]}, index=["a"]
    )
    ax = figures.metric_bars(t, "SR (%)").axes[0]
    (bars,) = [c for c in ax.collections if isinstance(c, LineCollection)]
    assert sorted(np.asarray(bars.get_segments()[0])[:, 1]) == pytest.approx([79.85, 95.34])
    assert "over episodes" in ax.get_legend().get_texts()[0].get_text()
