"""Pictures of samples, plans and episodes: matplotlib Figures and RGB arrays (for wandb).

BEV axes as the paper's figures: forward (x) up, left (+y) on the left, metres, the ego at the
origin of the t0 frame. Colours are the world preview's (``inmp.world.preview``): vehicles
orange, pedestrians magenta, ego green, route cyan. Ground truth is drawn solid, the network's
outputs dashed (detections), dotted (actor predictions) and bold red (the plan tau_0*).

Figures are built with ``matplotlib.figure.Figure`` (no pyplot), so callbacks on headless
training nodes never touch a GUI backend or pyplot's figure registry; a notebook shows one with
``IPython.display.display(fig)``.

What the qualitative notebook draws them from (checkpoints, modules, batches, episode videos of
a results dir) is in ``inmp.report.notebook``.
"""

from __future__ import annotations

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
from inmp.core.sample import CAMERA_NAMES, Batch, Sample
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
    for lane in _np(batch.route[b]).reshape(-1, batch.route.shape[-2], 2):  # [R, P, 2]
        _path(ax, lane, color=_c(ROUTE_COLOUR), lw=1.0, alpha=0.8)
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
    """The 6 camera images of frame ``t`` of a sample in one figure (the nuScenes layout)."""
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
    seeds), and the paper's number as a black cross (columns of ``inmp.report.tables``)."""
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
