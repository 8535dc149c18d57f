"""Pictures of samples, plans and episodes: matplotlib Figures and RGB arrays (for wandb).

BEV axes as the paper's figures: forward (x) up, left (+y) on the left, metres, the ego at the
origin of the t0 frame. Colours are the world preview's (``inmp.world.preview``): vehicles
orange, pedestrians magenta, ego green, route cyan. Ground truth is drawn solid, the network's
outputs dashed (detections), dotted (actor predictions) and bold red (the plan tau_0*).

Figures are built with ``matplotlib.figure.Figure`` (no pyplot), so callbacks on headless
training nodes never touch a GUI backend or pyplot's figure registry; a notebook shows one with
``IPython.display.display(fig)``.

Also here: what the qualitative notebook needs to get pictures out of a results dir (the newest
checkpoint, the module it holds, a validation batch of the checkpoint's data config).
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon

import inmp
from inmp.core.boxes import box_corners
from inmp.core.grid import BevGrid
from inmp.core.rig import CameraRig
from inmp.core.sample import CAMERA_NAMES, Batch, Sample, collate
from inmp.world.hdmap import MAP_CHANNELS, render_hdmap
from inmp.world.preview import (
    CLASS_COLOURS,
    EGO_COLOUR,
    MAP_COLOURS,
    ROUTE_COLOUR,
    camera_mosaic,
    map_image,
)
from inmp.world.types import Episode

PLAN_COLOUR = (230, 30, 30)
BACKGROUND = 30


def _c(rgb: tuple[int, int, int]) -> tuple[float, float, float]:
    return tuple(v / 255 for v in rgb)


def figure_to_rgb(fig: Figure) -> np.ndarray:
    """Render a Figure to an RGB image [H, W, 3] uint8."""
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    return np.ascontiguousarray(np.asarray(canvas.buffer_rgba())[..., :3])


def map_rgb(hd_map: np.ndarray) -> np.ndarray:
    """HD-map raster [M, X, Y] (channels ``MAP_CHANNELS``) -> RGB [X, Y, 3] uint8, as the
    preview."""
    img = np.full(hd_map.shape[1:] + (3,), BACKGROUND, np.uint8)
    for name in ("drivable", "merge_area", "sidewalk", "lane_lines"):
        k = MAP_CHANNELS.index(name)
        if k < hd_map.shape[0]:
            img[hd_map[k] > 0.5] = MAP_COLOURS[name]
    return img


def _box_polygons(boxes: np.ndarray) -> np.ndarray:
    """Boxes [N, 7] (x, y, w, l, yaw, ...) -> corners [N, 4, 2] in plot coordinates (y, x)."""
    corners = box_corners(boxes)
    return corners[..., ::-1]


def _draw_boxes(ax, boxes: np.ndarray, cls: np.ndarray, fill: bool, **kw) -> None:
    for poly, c in zip(_box_polygons(boxes), cls):
        colour = _c(CLASS_COLOURS.get(int(c), (255, 255, 255)))
        ax.add_patch(
            Polygon(
                poly,
                closed=True,
                fill=fill,
                facecolor=colour if fill else "none",
                edgecolor="white" if fill else colour,
                **kw,
            )
        )


def _path(ax, xy: np.ndarray, **kw) -> None:
    """A trajectory [F, 2+] (x, y, ...) from the t0 position."""
    ax.plot(xy[:, 1], xy[:, 0], **kw)


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def draw_bev(ax, batch: Batch, b: int, grid: BevGrid, plan: dict | None = None) -> None:
    """Draw sample ``b`` of ``batch`` (map, GT boxes and futures, ego, route) and, if given, the
    outputs of ``InmpModule.plan`` (detections, actor predictions, tau_0*) on a matplotlib Axes."""
    hd = _np(batch.hd_map[b])
    if hd.shape[1:] != grid.shape:
        raise ValueError(
            f"draw_bev: hd_map is {hd.shape[1:]} but the grid is {grid.shape}; pass the "
            "BevGrid of the data config (data.grid)"
        )
    ax.imshow(
        map_rgb(hd),
        origin="lower",
        extent=(grid.y_min, grid.y_max, grid.x_min, grid.x_max),
        interpolation="nearest",
    )
    valid, boxes, cls = (
        _np(batch.agent_valid[b]),
        _np(batch.agent_boxes[b]),
        _np(batch.agent_cls[b]),
    )
    _draw_boxes(ax, boxes[valid], cls[valid], fill=True, lw=0.5)
    fut, fut_valid = _np(batch.agent_future[b]), _np(batch.agent_future_valid[b])
    for n in np.flatnonzero(valid):
        pts = np.concatenate([boxes[n, None, :2], fut[n, fut_valid[n], :2]])
        _path(ax, pts, color="white", lw=0.8, alpha=0.7)
    w, l = _np(batch.ego_size[b])
    ego = np.array([[0.0, 0.0, w, l, 0.0, 0.0, 0.0]])
    ax.add_patch(
        Polygon(
            _box_polygons(ego)[0], closed=True, facecolor=_c(EGO_COLOUR), edgecolor="white", lw=0.5
        )
    )
    _path(ax, _np(batch.route[b]), color=_c(ROUTE_COLOUR), lw=1.0, alpha=0.8)
    _path(
        ax,
        np.concatenate([np.zeros((1, 3)), _np(batch.ego_future[b])]),
        color=_c(EGO_COLOUR),
        lw=1.5,
        ls="--",
    )
    if plan is not None and "valid" in plan:  # baselines plan without detecting
        dv = _np(plan["valid"][b]).astype(bool)
        _draw_boxes(
            ax, _np(plan["boxes"][b])[dv], _np(plan["cls"][b])[dv], fill=False, lw=1.2, ls="--"
        )
        av = _np(plan["actor_valid"][b]).astype(bool)
        start, pred = _np(plan["actor_boxes"][b]), _np(plan["predictions"][b])
        for n in np.flatnonzero(av):
            _path(
                ax,
                np.concatenate([start[n, None, :2], pred[n, :, :2]]),
                color="yellow",
                lw=1.0,
                ls=":",
            )
    if plan is not None:
        _path(
            ax,
            np.concatenate([np.zeros((1, 3)), _np(plan["ego_plan"][b])]),
            color=_c(PLAN_COLOUR),
            lw=2.2,
        )
    ax.set_xlim(grid.y_max, grid.y_min)  # +y (left) on the left
    ax.set_ylim(grid.x_min, grid.x_max)
    ax.set_aspect("equal")
    ax.set_xlabel("y (m, left +)")
    ax.set_ylabel("x (m, forward +)")


def _legend(ax, plan: bool) -> None:
    items = [
        ("GT vehicle", dict(color=_c(CLASS_COLOURS[inmp.VEHICLE]), lw=6)),
        ("GT pedestrian", dict(color=_c(CLASS_COLOURS[inmp.PEDESTRIAN]), lw=6)),
        ("GT future", dict(color="white", lw=1)),
        ("ego GT future", dict(color=_c(EGO_COLOUR), ls="--")),
        ("route", dict(color=_c(ROUTE_COLOUR))),
    ]
    if plan:
        items += [
            ("detection", dict(color=_c(CLASS_COLOURS[inmp.VEHICLE]), ls="--")),
            ("prediction", dict(color="yellow", ls=":")),
            ("plan tau_0*", dict(color=_c(PLAN_COLOUR), lw=2.2)),
        ]
    ax.legend(
        [Line2D([], [], **kw) for _, kw in items],
        [n for n, _ in items],
        loc="upper left",
        fontsize=6,
        framealpha=0.6,
        facecolor="0.2",
        labelcolor="white",
    )


def bev_figure(
    batch: Batch,
    grid: BevGrid,
    b: int = 0,
    plan: dict | None = None,
    title: str | None = None,
    size: float = 5.0,
    legend: bool = True,
) -> Figure:
    """One BEV picture of sample ``b`` (optionally with ``plan``) as a Figure."""
    fig = Figure(figsize=(size, size), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    draw_bev(ax, batch, b, grid, plan)
    if legend:
        _legend(ax, plan is not None)
    meta = batch.meta[b] if isinstance(batch.meta, list) and len(batch.meta) > b else {}
    ax.set_title(
        title or f"{meta.get('source', '')} ep {meta.get('episode', '')} t0={meta.get('t0', '')}",
        fontsize=8,
    )
    return fig


def bev_image(
    batch: Batch, grid: BevGrid, b: int = 0, plan: dict | None = None, **kw
) -> np.ndarray:
    """``bev_figure`` as an RGB array [H, W, 3] uint8 (e.g. for ``WandbLogger.log_image``)."""
    return figure_to_rgb(bev_figure(batch, grid, b, plan, **kw))


def sample_of(batch: Batch, b: int) -> Sample:
    """Sample ``b`` of a batch (every tensor field indexed, meta picked)."""
    kw = {k: (v[b] if isinstance(v, torch.Tensor) else v) for k, v in vars(batch).items()}
    kw["meta"] = batch.meta[b] if isinstance(batch.meta, list) else batch.meta
    return Sample(**kw)


def camera_image(sample: Sample, t: int = -1) -> np.ndarray:
    """The 6 cameras of past frame ``t`` in the nuScenes layout (front row FL F FR, back row
    BL B BR), titled, as RGB [2 (H + 16), 3 W, 3] uint8."""
    imgs = _np(sample.images[t]).transpose(0, 2, 3, 1)
    return camera_mosaic(np.ascontiguousarray(imgs), CAMERA_NAMES)


def camera_figure(sample: Sample, t: int = -1, width: float = 9.0) -> Figure:
    img = camera_image(sample, t)
    fig = Figure(
        figsize=(width, width * img.shape[0] / img.shape[1]), dpi=100, layout="constrained"
    )
    ax = fig.add_subplot()
    ax.imshow(img, interpolation="nearest")
    ax.set_axis_off()
    return fig


# Ego-centred display window for world episodes: 80 m x 60 m at 0.25 m, mostly ahead of the ego.
EPISODE_GRID = BevGrid(x_min=-20.0, x_max=60.0, y_min=-30.0, y_max=30.0, res=0.25)


def episode_frames(episode: Episode, steps, grid: BevGrid = EPISODE_GRID) -> np.ndarray:
    """Ego-centred BEV frames [T, X, Y, 3] uint8 (forward up, left left) of a world Episode at
    ``steps`` (its 10 Hz indices): map, agents, ego, route — for a strip or ``log_video``. Any
    grid works: the episode is in the world frame, independent of the data's BEV grid."""
    rig = CameraRig.nuscenes_like()
    frames = []
    for s in steps:
        keep = np.flatnonzero(episode.valid[s])
        ego = episode.states[s, 0].astype(np.float64)
        agents = {
            "states": episode.states[s, keep],
            "cls": episode.cls[keep],
            "size": episode.size[keep],
        }
        hd = render_hdmap(episode.road, ego, grid)
        frames.append(map_image(hd, grid, agents, ego, episode.route, rig, frustum_m=4.0))
    return np.stack(frames)


def strip_figure(
    frames: np.ndarray, titles: list[str] | None = None, height: float = 3.0
) -> Figure:
    """Frames [T, H, W, 3] side by side, one panel each."""
    T = len(frames)
    fig = Figure(
        figsize=(height * T * frames.shape[2] / frames.shape[1], height + 0.3),
        dpi=100,
        layout="constrained",
    )
    for k, ax in enumerate(fig.subplots(1, T, squeeze=False)[0]):
        ax.imshow(frames[k], interpolation="nearest")
        ax.set_axis_off()
        if titles:
            ax.set_title(titles[k], fontsize=8)
    return fig


def find_episode_video(root: str | Path) -> Path | None:
    """The newest closed-loop episode video (``inmp.evaluate``'s ``episode_<seed>.mp4``) under
    root."""
    videos = list(Path(root).rglob("episode_*.mp4"))
    return max(videos, key=lambda p: p.stat().st_mtime) if videos else None


def episode_videos(root: str | Path) -> dict[int, dict[str, Path]]:
    """{episode seed: {experiment: the newest video of it}} of the ``episode_<seed>.mp4`` files
    under root; the experiment is read from the record beside the video (metrics.json, else an
    evaluate json). For comparing drivers on the same episode (the paper's Fig. 5)."""
    out: dict[int, dict[str, Path]] = {}
    for video in sorted(Path(root).rglob("episode_*.mp4"), key=lambda p: p.stat().st_mtime):
        try:
            seed = int(video.stem.split("_", 1)[1])
        except ValueError:
            continue
        exp = _experiment_beside(video.parent)
        if exp is not None and not _is_variant_only(video.parent):
            out.setdefault(seed, {})[exp] = video
    return out


def _run_record(run_dir: Path) -> dict:
    """A run dir's training record (metrics.json); {} when it has none or it is unreadable."""
    try:
        rec = json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        return {}
    return rec if isinstance(rec, dict) else {}


def _is_variant_only(run_dir: Path) -> bool:
    """A Table 4 (b)-(d) job: it records experiment inmp_s but is not the paper's INMP-S."""
    from inmp.results import variant_of
    from inmp.results_tables import VARIANT_EXPERIMENT

    v = variant_of(_run_record(run_dir).get("overrides"))
    return v is not None and v not in VARIANT_EXPERIMENT


def _experiment_beside(run_dir: Path) -> str | None:
    """The experiment of a run dir's training record, else of an evaluate json beside it."""
    exp = _run_record(run_dir).get("experiment")
    if exp:
        return str(exp)
    for record in sorted(run_dir.glob("eval*.json")):
        try:
            exp = json.loads(record.read_text()).get("experiment")
        except (OSError, ValueError, AttributeError):
            continue
        if exp:
            return str(exp)
    return None


def video_frames(path: str | Path, n: int = 5) -> np.ndarray:
    """``n`` evenly spaced frames [n, H, W, 3] uint8 RGB of a video file."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    frames = []
    ok, f = cap.read()
    while ok:
        frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
        ok, f = cap.read()
    cap.release()
    if not frames:
        raise ValueError(f"video_frames: no frame could be read from {path}")
    return np.stack([frames[int(i)] for i in np.linspace(0, len(frames) - 1, n).round()])


def metric_bars(table, label: str, title: str | None = None) -> Figure:
    """Bars of our value of ``label`` per table row with its 95 % interval as error bars (the
    Wilson / bootstrap interval over episodes of a closed-loop rate, else the t-interval over
    seeds), and the paper's number as a black cross (columns of ``inmp.results_tables``)."""
    paper = next((c for c in table.columns if c.startswith(f"{label} [paper")), None)
    x = np.arange(len(table))
    fig = Figure(figsize=(1.1 * len(table) + 2, 3.2), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    mean = table[label].to_numpy(float)
    if (
        f"{label} 95% lo" in table
    ):  # a rate pooled over episodes: its own (Wilson / bootstrap) interval
        lo, hi = table[f"{label} 95% lo"].to_numpy(float), table[f"{label} 95% hi"].to_numpy(float)
        what = "ours: pooled over episodes, 95 % CI over episodes"
    else:
        half = table[f"{label} ±95%"].to_numpy(float)
        lo, hi = mean - half, mean + half
        what = "ours: mean ± 95 % CI over seeds"
        if label.endswith("(%)"):  # a t-interval of few seeds can leave [0, 100]; a rate cannot
            lo, hi = np.clip(lo, 0.0, 100.0), np.clip(hi, 0.0, 100.0)
            what = "ours: mean, 95 % CI over seeds (clipped to [0, 100])"
    ax.bar(
        x,
        mean,
        yerr=np.stack([mean - lo, hi - mean]),
        capsize=4,
        color="tab:blue",
        alpha=0.8,
        label=what,
    )
    if paper is not None:
        ax.scatter(
            x,
            table[paper].to_numpy(float),
            marker="x",
            color="black",
            zorder=3,
            label=paper.split("[", 1)[1].rstrip("]"),
        )
    ax.set_xticks(x, [str(i) for i in table.index], rotation=20, fontsize=8)
    ax.set_ylabel(label)
    ax.set_title(title or label, fontsize=9)
    ax.legend(fontsize=7)
    return fig


# --- inputs for the qualitative notebook -------------------------------------------------------
def find_checkpoint(
    root: str | Path, stages: tuple[str, ...] = ("student", "teacher"), prefer: str | None = None
) -> Path | None:
    """A checkpoint under ``root`` of a run whose stage is in ``stages`` (a sweep that also
    trained baselines still shows an INMP); runs of experiment ``prefer`` first (not a Table 4
    (b)-(d) job, which records inmp_s too); then the newest best-*, else the newest other;
    never crash.ckpt."""
    from inmp.jobs.checkpoint import run_dir_of

    def preferred(ckpt: Path) -> bool:
        run = run_dir_of(ckpt)
        return (
            prefer is not None and _experiment_beside(run) == prefer and not _is_variant_only(run)
        )

    ckpts = [p for p in Path(root).rglob("*.ckpt") if p.name != "crash.ckpt"]
    ckpts.sort(
        key=lambda p: (preferred(p), p.name.startswith("best"), p.stat().st_mtime), reverse=True
    )
    return next((p for p in ckpts if checkpoint_stage(p) in stages), None)


def checkpoint_stage(ckpt: Path) -> str | None:
    """The ``stage`` of a checkpoint: from its run dir's record when there is one (cheap), else
    from the checkpoint's hyper-parameters."""
    from inmp.jobs.checkpoint import CheckpointError, read_checkpoint, run_dir_of

    stage = _run_record(run_dir_of(ckpt)).get("stage")
    if stage:
        return stage
    try:
        return read_checkpoint(ckpt)["hyper_parameters"]["cfg"]["stage"]
    except CheckpointError:  # unreadable or foreign: not one we can draw
        return None


def load_module(ckpt: str | Path):
    """TeacherModule / StudentModule of a checkpoint, in eval mode on CPU. A distilled student is
    loaded without its teacher (planning does not need it)."""
    from inmp.jobs.checkpoint import read_checkpoint
    from inmp.lit.modules import StudentModule, TeacherModule

    cfg = read_checkpoint(ckpt)["hyper_parameters"]["cfg"]
    stage = cfg.get("stage")
    if stage not in ("teacher", "student"):
        raise ValueError(
            f"load_module: {ckpt} is a stage={stage!r} checkpoint; only teacher / "
            "student checkpoints have plan()"
        )
    if stage == "teacher":
        return TeacherModule.load_from_checkpoint(ckpt, map_location="cpu").eval()
    cfg = copy.deepcopy(cfg)
    cfg["loss"].update({t: False for t in ("do", "dp", "df")})
    return StudentModule.load_from_checkpoint(ckpt, map_location="cpu", cfg=cfg).eval()


def small_data_config(data_cfg: dict, batch_size: int = 2) -> dict:
    """A copy of a data config that reads one validation episode in-process (no workers), so a
    notebook only generates (or loads) that episode."""
    d = copy.deepcopy(data_cfg)
    d.update(batch_size=batch_size, num_workers=0, persistent_workers=False)
    splits = (d.get("synthetic") or {}).get("splits")
    if splits and "val" in splits:
        d["synthetic"]["splits"] = {"val": [splits["val"][0], 1]}
    return d


def validation_batch(data_cfg: dict, size: int = 2, scan: int = 16):
    """(datamodule, Batch of the ``size`` validation windows with the most agents among ``scan``
    evenly spaced ones) of a data config, built with ``hydra.utils.instantiate``."""
    from hydra.utils import instantiate

    dm = instantiate(small_data_config(data_cfg, size), _convert_="all")
    dm.prepare_data()
    dm.setup("validate")
    ds = dm.datasets["val"]
    picks = [ds[int(i)] for i in np.unique(np.linspace(0, len(ds) - 1, min(scan, len(ds))).round())]
    picks.sort(key=lambda s: -int(s.agent_valid.sum()))
    return dm, collate(picks[:size])


def data_config_from_runs(root: str | Path) -> dict | None:
    """The data config (resolved) of the newest completed training record under ``root``."""
    from inmp.jobs.record import RECORD_FILE
    from inmp.results import find_run_dirs

    best: tuple[float, dict] | None = None
    for d in find_run_dirs(root):
        path = d / RECORD_FILE
        try:
            rec = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        data = (rec.get("config") or {}).get("data")
        if (
            rec.get("status") == "completed"
            and data
            and (best is None or path.stat().st_mtime > best[0])
        ):
            best = (path.stat().st_mtime, data)
    return None if best is None else best[1]


def default_data_config(name: str = "synthetic_tiny") -> dict:
    """``conf/data/<name>.yaml`` resolved, episodes cached under $INMP_CACHE_DIR (or ~/.cache/inmp),
    without flow (no model to feed: ground truth only)."""
    import os

    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf, open_dict

    from inmp.jobs.config import conf_dir

    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = compose(config_name="train", overrides=[f"data={name}"])
    with open_dict(cfg):
        cfg.paths.cache_dir = os.environ.get(
            "INMP_CACHE_DIR", str(Path("~/.cache/inmp").expanduser())
        )
    return {**OmegaConf.to_container(cfg.data, resolve=True), "flow": False}
