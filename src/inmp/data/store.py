"""Episode store: simulated episodes + 2 Hz camera frames + HD-map rasters, cached on disk.

The store keeps *episodes*, not windows (a 2 Hz frame is shared by up to 5 windows). A
generation config (world configs, weather list, image size, map grid, codec, ...) is hashed
with ``FORMAT_VERSION`` into a cache key; each episode is ``root/<key>/episode_<seed>.npz`` plus a
JSON sidecar (size, sha1, counts) written *after* the npz, so a missing, truncated or corrupt
entry is detected and regenerated instead of being used. Writes are atomic (tmp + os.replace).

Generation runs in parallel spawn processes (safe with torch / OpenCV threads) with a tqdm bar.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import multiprocessing as mp
import os
import shutil
import zipfile
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from filelock import FileLock
from tqdm.auto import tqdm

from inmp.world.types import Episode, Lane, RoadGeometry

log = logging.getLogger(__name__)

FORMAT_VERSION = 5  # 2: merge route follows the ramp, stateless DIS flow; 3: late cut-in reactions;
#                    4: cooperative cars yield only to a committing merger;
#                    5: highway route lanes end route_stagger m apart
FRAME_HZ = 2.0  # camera frames and HD maps are stored at 2 Hz (the paper's 0.5 s steps)


class StoreError(RuntimeError):
    """A cache entry that cannot be used; the message says how to recover."""


def config_key(cfg: dict) -> str:
    """sha1 of the canonical JSON of ``cfg`` (sorted keys) and the store format version."""
    text = json.dumps({"cfg": cfg, "format": FORMAT_VERSION}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def _sha1_file(path: Path) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_entry(path: Path, arrays: dict[str, np.ndarray], meta: dict, level: int = 1) -> None:
    """Atomically write ``path`` (an .npz, deflate ``level``) then its sidecar ``path.json``.

    Episodes use level 1: their JPEG payload does not compress further. Flow uses 6 (numpy's
    default): measured 2.3x slower than 1 but 25 % fewer bytes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp_side = path.with_name(f".{path.name}.json.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            with zipfile.ZipFile(f, "w", zipfile.ZIP_DEFLATED, compresslevel=level) as z:
                for name, a in arrays.items():
                    with z.open(f"{name}.npy", "w", force_zip64=True) as member:
                        np.lib.format.write_array(member, np.asanyarray(a), allow_pickle=False)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        side = {
            "size": path.stat().st_size,
            "sha1": _sha1_file(path),
            "format": FORMAT_VERSION,
            **meta,
        }
        tmp_side.write_text(json.dumps(side, default=_json_default))
        os.replace(tmp_side, sidecar(path))
    except OSError as exc:
        # no half entry: neither a *.tmp nor an npz without its sidecar stays behind
        for p in (tmp, tmp_side) + (() if sidecar(path).exists() else (path,)):
            p.unlink(missing_ok=True)
        if exc.errno == errno.ENOSPC:
            raise StoreError(_disk_full_message(path, arrays)) from exc
        raise


def _disk_full_message(path: Path, arrays: dict[str, np.ndarray]) -> str:
    need = sum(np.asanyarray(a).nbytes for a in arrays.values())  # upper bound: before deflate
    free = shutil.disk_usage(path.parent).free
    return (
        f"no space left on the device of {path.parent} while writing {path.name}: it needs up "
        f"to {need / 1e6:.1f} MB (uncompressed), {free / 1e6:.1f} MB are free. Free some space "
        "or put the cache on another disk (INMP_CACHE_DIR or data.cache_dir)"
    )


def warn_regenerating(paths: Iterable[Path]) -> None:
    """Log every entry that exists on disk but failed its check and is about to be rewritten."""
    for p in paths:
        if p.exists() or sidecar(p).exists():
            log.warning(
                "cache entry %s is incomplete or corrupt (missing sidecar, or size / sha1 "
                "differ from it): regenerating it",
                p,
            )


def sidecar(path: Path) -> Path:
    """The json sidecar (metadata + sha1) beside a store entry."""
    return path.with_name(path.name + ".json")


def read_sidecar(path: Path, full: bool) -> dict | None:
    """The sidecar of a complete, intact entry, else None (missing / size or sha1 mismatch).

    ``full`` also re-hashes the file against the sha1 taken right after it was written
    (ensure-time check); without it only the size is compared (load-time check, cheap).
    """
    side_p = sidecar(path)
    if not path.exists() or not side_p.exists():
        return None
    try:
        side = json.loads(side_p.read_text())
    except (json.JSONDecodeError, OSError):
        return None
    if side.get("format") != FORMAT_VERSION or side.get("size") != path.stat().st_size:
        return None
    if full and _sha1_file(path) != side.get("sha1"):
        return None
    return side


def run_parallel(fn: Callable, jobs: list[tuple], workers: int, desc: str) -> None:
    """Run ``fn(*job)`` for every job: in-process if workers <= 1, else in spawn processes."""
    if not jobs:
        return
    bar = tqdm(total=len(jobs), desc=desc, unit="ep", dynamic_ncols=True)
    try:
        if workers <= 1:
            for job in jobs:
                fn(*job)
                bar.update(1)
            return
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
            for fut in as_completed([pool.submit(fn, *job) for job in jobs]):
                fut.result()
                bar.update(1)
    finally:
        bar.close()


@dataclass
class StoredEpisode:
    """An Episode (10 Hz agents) plus its 2 Hz sensor data, as kept in the store.

    K 2 Hz frames, C cameras. frame_steps: [K] int64 10 Hz step index of each frame.
    jpeg: [bytes] uint8 buffer of all encoded images, jpeg_offsets: [K, C + 1] int64 byte offsets.
    map_bits: [K, ceil(M*X*Y/8)] uint8 packed {0,1} HD-map rasters, map_shape (M, X, Y).
    intrinsics: [C, 3, 3], cam_to_ego: [C, 4, 4] float64 (the rig, for the stored image size).
    """

    episode: Episode
    frame_steps: np.ndarray
    jpeg: np.ndarray
    jpeg_offsets: np.ndarray
    map_bits: np.ndarray
    map_shape: tuple[int, int, int]
    intrinsics: np.ndarray
    cam_to_ego: np.ndarray
    weather: str
    seed: int

    @property
    def num_frames(self) -> int:
        return int(self.frame_steps.shape[0])

    def frames(self, k: int, out: np.ndarray | None = None) -> np.ndarray:
        """[C, H, W, 3] uint8 RGB images of 2 Hz frame k (decoded into ``out`` if given)."""
        off = self.jpeg_offsets[k]
        for c in range(len(off) - 1):
            bgr = cv2.imdecode(self.jpeg[off[c] : off[c + 1]], cv2.IMREAD_COLOR)
            if out is None:
                out = np.empty((len(off) - 1,) + bgr.shape, np.uint8)
            cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=out[c])
        return out

    def hd_map(self, k: int) -> np.ndarray:
        """[M, X, Y] float32 in {0, 1}, in the ego frame of 2 Hz frame k."""
        n = int(np.prod(self.map_shape))
        return np.unpackbits(self.map_bits[k], count=n).reshape(self.map_shape).astype(np.float32)


def encode_frames(
    frames: Iterable[np.ndarray], codec: str = "jpg", quality: int = 90
) -> tuple[np.ndarray, np.ndarray]:
    """Encode K frames of [C, H, W, 3] uint8 RGB -> (buffer [bytes] uint8, offsets [K, C+1])."""
    if codec not in ("jpg", "png"):
        raise ValueError(f"image codec must be 'jpg' or 'png', got {codec!r}")
    params = (
        [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
        if codec == "jpg"
        else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    )
    chunks, offsets, pos = [], [], 0
    for cams in frames:
        row = [pos]
        for img in cams:
            ok, buf = cv2.imencode("." + codec, np.ascontiguousarray(img[..., ::-1]), params)
            if not ok:
                raise StoreError(f"cv2.imencode failed for a {img.shape} image")
            chunks.append(buf.ravel())
            pos += buf.size
            row.append(pos)
        offsets.append(row)
    buf = np.concatenate(chunks) if chunks else np.zeros(0, np.uint8)
    return buf, np.asarray(offsets, np.int64)


def pack_maps(maps: Iterable[np.ndarray]) -> tuple[np.ndarray, tuple[int, int, int]]:
    """K rasters [M, X, Y] in {0,1} -> (bits [K, nbytes] uint8, (M, X, Y))."""
    maps = list(maps)
    shape = tuple(int(s) for s in maps[0].shape)
    return np.stack([np.packbits(m.reshape(-1) > 0.5) for m in maps]), shape


def _road_arrays(road: RoadGeometry) -> dict[str, np.ndarray]:
    lanes = road.lanes
    polys = {"merge": road.merge_areas, "sidewalk": road.sidewalks}
    out = {
        "lane_pts": np.concatenate([np.asarray(l.centreline, np.float64) for l in lanes]),
        "lane_len": np.array([len(l.centreline) for l in lanes], np.int64),
        "lane_width": np.array([l.width for l in lanes], np.float64),
        "lane_lines": np.array([[l.left_line, l.right_line] for l in lanes], np.int64),
        "lane_names": np.array(json.dumps([[l.kind, l.name] for l in lanes])),
    }
    for name, ps in polys.items():
        out[f"{name}_pts"] = np.concatenate(ps).astype(np.float64) if ps else np.zeros((0, 2))
        out[f"{name}_len"] = np.array([len(p) for p in ps], np.int64)
    return out


def _split(pts: np.ndarray, lens: np.ndarray) -> list[np.ndarray]:
    return np.split(pts, np.cumsum(lens)[:-1]) if len(lens) else []


def _road_from(z) -> RoadGeometry:
    names = json.loads(str(z["lane_names"]))
    lanes = [
        Lane(c, float(w), int(ll[0]), int(ll[1]), kind, name)
        for c, w, ll, (kind, name) in zip(
            _split(z["lane_pts"], z["lane_len"]), z["lane_width"], z["lane_lines"], names
        )
    ]
    return RoadGeometry(
        lanes, _split(z["merge_pts"], z["merge_len"]), _split(z["sidewalk_pts"], z["sidewalk_len"])
    )


def to_arrays(se: StoredEpisode) -> dict[str, np.ndarray]:
    """A stored episode as the named arrays of its npz entry (inverse: ``from_arrays``)."""
    ep = se.episode
    return {
        "dt": np.array(ep.dt),
        "states": ep.states,
        "valid": ep.valid,
        "cls": ep.cls,
        "size": ep.size,
        "color": ep.color,
        "route": ep.route,
        "command": ep.command,
        "info": np.array(json.dumps(ep.info, default=_json_default)),
        **_road_arrays(ep.road),
        "frame_steps": se.frame_steps,
        "jpeg": se.jpeg,
        "jpeg_offsets": se.jpeg_offsets,
        "map_bits": se.map_bits,
        "map_shape": np.array(se.map_shape, np.int64),
        "intrinsics": se.intrinsics,
        "cam_to_ego": se.cam_to_ego,
        "weather": np.array(se.weather),
        "seed": np.array(se.seed),
    }


def from_arrays(z) -> StoredEpisode:
    """The stored episode of an npz entry's arrays (inverse of ``to_arrays``)."""
    ep = Episode(
        float(z["dt"]),
        z["states"],
        z["valid"],
        z["cls"],
        z["size"],
        z["color"],
        z["route"],
        z["command"],
        _road_from(z),
        json.loads(str(z["info"])),
    )
    return StoredEpisode(
        ep,
        z["frame_steps"],
        z["jpeg"],
        z["jpeg_offsets"],
        z["map_bits"],
        tuple(int(s) for s in z["map_shape"]),
        z["intrinsics"],
        z["cam_to_ego"],
        str(z["weather"]),
        int(z["seed"]),
    )


def _write_episode(path: Path, gen_cfg: dict, seed: int, generator: Callable) -> None:
    """Pool job: generate one episode and write it with its sidecar."""
    cv2.setNumThreads(1)
    se = generator(gen_cfg, seed)
    meta = {
        "seed": seed,
        "num_steps": se.episode.num_steps,
        "num_frames": se.num_frames,
        "frame_steps": se.frame_steps.tolist(),
        "dt": se.episode.dt,
        "weather": se.weather,
        "info": se.episode.info,
    }
    write_entry(path, to_arrays(se), meta)


class EpisodeStore:
    """Episodes for one generation config under ``root/<config_key(gen_cfg)>/``.

    generator(gen_cfg, seed) -> StoredEpisode, e.g. ``inmp.data.synthetic.generate_episode`` (the
    embedded world); given by the caller, so that the store does not import its users. It must
    be a picklable top-level function (spawn workers).
    """

    def __init__(self, root: str | Path, gen_cfg: dict, generator: Callable):
        self.gen_cfg = gen_cfg
        self.key = config_key(gen_cfg)
        self.dir = Path(root).expanduser() / self.key
        self.generator = generator

    def path(self, seed: int) -> Path:
        return self.dir / f"episode_{int(seed)}.npz"

    def missing(self, seeds: Iterable[int]) -> list[int]:
        """Seeds whose entry is absent, partial or corrupt (full sha1 check)."""
        return [s for s in seeds if read_sidecar(self.path(s), full=True) is None]

    def ensure(self, seeds: Iterable[int], workers: int = 1) -> list[int]:
        """Generate every missing / corrupt episode of ``seeds``; returns the seeds generated."""
        seeds = [int(s) for s in seeds]
        if self.dir.is_dir() and not self.missing(seeds):
            return []  # complete: no lock, no write (the cache may be on a read-only filesystem)
        self.dir.mkdir(parents=True, exist_ok=True)
        if not (self.dir / "config.json").exists():
            (self.dir / "config.json").write_text(
                json.dumps(self.gen_cfg, indent=1, sort_keys=True)
            )
        with FileLock(str(self.dir / ".lock")):
            todo = self.missing(seeds)
            warn_regenerating(self.path(s) for s in todo)
            jobs = [(self.path(s), self.gen_cfg, s, self.generator) for s in todo]
            run_parallel(_write_episode, jobs, workers, desc=f"episodes {self.key[:8]}")
        return todo

    def info(self, seed: int) -> dict:
        """The sidecar of a stored episode (num_steps, num_frames, frame_steps, dt, ...)."""
        side = read_sidecar(self.path(seed), full=False)
        if side is None:
            raise StoreError(
                f"episode {seed} is missing or incomplete in {self.dir}; call "
                f"EpisodeStore.ensure([{seed}]) (InmpDataModule.prepare_data does) "
                "to (re)generate it"
            )
        return side

    def load(self, seed: int) -> StoredEpisode:
        self.info(seed)
        try:
            with np.load(self.path(seed), allow_pickle=False) as z:
                return from_arrays(z)
        except (zipfile.BadZipFile, KeyError, ValueError, OSError, EOFError) as e:
            raise StoreError(
                f"episode {seed} in {self.dir} is corrupt ({e}); delete it or call ensure() again"
            ) from e

    def disk_bytes(self, seeds: Iterable[int]) -> int:
        return sum(self.path(s).stat().st_size for s in seeds)
