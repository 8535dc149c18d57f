"""One LightningDataModule for the teacher and the student, over any data source.

``source`` picks the dataset through ``DATASET_BUILDERS``: "synthetic" (the embedded world,
generated into an EpisodeStore by ``prepare_data``) or "nuscenes" (imported lazily, so the
devkit is only needed there). ``batch_size`` is the GLOBAL batch size; each rank loads
``batch_size / world_size``. ``flow=true`` (teacher) adds the backward optical flow and computes
its cache in ``prepare_data``; the student (``flow=false``) never pays for it.

Shuffling is deterministic for ``seed``: the training loader is an
``inmp.data.resume.ResumableDataLoader`` over a ``ResumableSampler`` (a DistributedSampler with
seed=seed, also on one device; Lightning keeps a sampler that is already distributed and calls
its ``set_epoch``), so a run resumed mid-epoch sees exactly the batches it has not trained on.
"""

from __future__ import annotations

from collections.abc import Callable

import lightning as L
from torch.utils.data import ConcatDataset, DataLoader, Dataset, DistributedSampler

from inmp.core.grid import BevGrid
from inmp.core.sample import collate
from inmp.data.resume import ResumableDataLoader, ResumableSampler

SPLITS = ("train", "val", "test")


def _plain(x):
    """OmegaConf containers (Hydra passes them for nested config) -> dict / list."""
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(x, (DictConfig, ListConfig)):
            return OmegaConf.to_container(x, resolve=True)
    except ImportError:
        pass
    return x


def split_seeds(splits: dict, split: str) -> list[int]:
    """Seeds of a split given as {split: [first_seed, count]}."""
    if split not in splits:
        raise ValueError(f"data.synthetic.splits has no '{split}' entry (have {sorted(splits)})")
    first, count = splits[split]
    return list(range(int(first), int(first) + int(count)))


def generation_config(
    image_size: list, grid: dict, synthetic: dict, driver: str = "expert"
) -> dict:
    """The part of the data config that determines the stored episodes (the cache key); a
    data driver's episodes (``driver`` other than the expert) are a store of their own."""
    keys = ("worlds", "world_weights", "weathers", "codec", "jpeg_quality")
    gen = {
        "image_size": [int(s) for s in image_size],
        "grid": dict(grid),
        **{k: synthetic.get(k) for k in keys},
    }
    return gen if driver == "expert" else {**gen, "driver": driver}


def extra_train(synthetic: dict) -> tuple[str, list[int]] | None:
    """(driver, seeds) of ``synthetic.extra_train`` ({driver, seeds: [first, count]}), or None.
    Its seeds must not be val / test seeds: the same seed is the same traffic."""
    extra = synthetic.get("extra_train")
    if not extra:
        return None
    if not isinstance(extra, dict) or set(extra) != {"driver", "seeds"}:
        raise ValueError(
            f"data.synthetic.extra_train={extra!r}: give {{driver: close, seeds: [first, "
            "count]}} or null"
        )
    from inmp.data.synthetic import driver_class

    driver_class(extra["driver"])
    seeds = split_seeds({"extra": extra["seeds"]}, "extra")
    splits = synthetic.get("splits", {})
    for sp in ("val", "test"):
        if sp in splits and set(seeds) & set(split_seeds(splits, sp)):
            raise ValueError(
                f"data.synthetic.extra_train.seeds={list(extra['seeds'])} overlap the {sp} "
                f"split {list(splits[sp])}: pick seeds outside every val / test range"
            )
    return str(extra["driver"]), seeds


class InmpDataModule(L.LightningDataModule):
    """Args (all plain, Hydra-instantiable from conf/data/*.yaml):

    source: "synthetic" | "nuscenes". cache_dir: root of the episode store.
    image_size: [H, W]. grid: BevGrid kwargs. window: WindowConfig kwargs.
    flow: load backward flow (teacher). flow_preset: DIS preset (ultrafast | fast | medium).
    images: false serves blank cameras, not decoded (only for planners that read none:
    ``experiment=ego_mlp``; ``inmp.jobs.config.check_config`` refuses it for any other).
    batch_size: GLOBAL batch size. num_workers, pin_memory, persistent_workers: DataLoader.
    seed: shuffling seed. synthetic: {worlds, world_weights, weathers, codec, jpeg_quality,
    splits: {train: [first_seed, count], val: ..., test: ...}, extra_train: {driver, seeds}
    (train episodes of a data driver, no SDV L_P target) or null, gen_workers, cache_size}.
    nuscenes: kwargs for ``inmp.data.nuscenes.NuScenesDataset(split, image_size, grid, window, flow,
    flow_preset, **nuscenes)`` (dataroot, version, ...; keys here override the shared ones).
    """

    def __init__(
        self,
        source: str = "synthetic",
        cache_dir: str = "~/.cache/inmp",
        image_size: list = (128, 352),
        grid: dict | None = None,
        window: dict | None = None,
        flow: bool = False,
        flow_preset: str = "ultrafast",
        images: bool = True,
        batch_size: int = 8,
        num_workers: int = 0,
        pin_memory: bool = False,
        persistent_workers: bool = True,
        seed: int = 0,
        synthetic: dict | None = None,
        nuscenes: dict | None = None,
        episode_generator: Callable | None = None,
    ):
        super().__init__()
        if source not in DATASET_BUILDERS:
            raise ValueError(
                f"data.source must be one of {sorted(DATASET_BUILDERS)}, got {source!r}"
            )
        self.source = source
        self.cache_dir = cache_dir
        self.image_size = [int(s) for s in _plain(image_size)]
        self.grid = _plain(grid) or {}
        BevGrid(**self.grid)  # fail at construction on a bad grid
        self.window = _plain(window) or {}
        self.flow, self.flow_preset = bool(flow), flow_preset
        self.images = bool(images)
        self.global_batch_size = int(batch_size)
        self.num_workers, self.pin_memory = int(num_workers), bool(pin_memory)
        self.persistent_workers = bool(persistent_workers) and self.num_workers > 0
        self.seed = int(seed)
        self.synthetic = _plain(synthetic) or {}
        self.nuscenes = _plain(nuscenes) or {}
        self.episode_generator = episode_generator  # tests inject a fake episode generator
        # (driver, seeds) of the extra train episodes or None; a bad one fails here, before any work
        self.extra_train = extra_train(self.synthetic) if source == "synthetic" else None
        self.datasets: dict[str, Dataset] = {}

    # -- sizes -----------------------------------------------------------------------------
    def world_size(self) -> int:
        trainer = getattr(self, "trainer", None)
        return int(getattr(trainer, "world_size", 1) or 1) if trainer is not None else 1

    @property
    def per_device_batch_size(self) -> int:
        ws = self.world_size()
        if self.global_batch_size < 1 or self.global_batch_size % ws:
            raise ValueError(
                f"data.batch_size={self.global_batch_size} is the GLOBAL batch size and must be a "
                f"positive multiple of the world size {ws} (devices x nodes); use e.g. "
                f"data.batch_size={max(ws, self.global_batch_size // ws * ws)}"
            )
        return self.global_batch_size // ws

    # -- Lightning hooks -------------------------------------------------------------------
    def episode_store(self, driver: str = "expert"):
        from inmp.data.store import EpisodeStore
        from inmp.data.synthetic import generate_episode

        gen = generation_config(self.image_size, self.grid, self.synthetic, driver)
        return EpisodeStore(
            self.cache_dir, gen, generator=self.episode_generator or generate_episode
        )

    def prepare_data(self) -> None:
        """Generate the episode store (and the flow cache iff flow); Lightning runs it on local
        rank 0."""
        if self.source != "synthetic":
            return
        store = self.episode_store()
        seeds = [
            s
            for sp in SPLITS
            if sp in self.synthetic.get("splits", {})
            for s in split_seeds(self.synthetic["splits"], sp)
        ]
        workers = int(self.synthetic.get("gen_workers", 1))
        stores = [(store, seeds)]
        if self.extra_train is not None:
            driver, extra_seeds = self.extra_train
            stores.append((self.episode_store(driver), extra_seeds))
        for st, sd in stores:
            st.ensure(sd, workers)
        if self.flow:
            from inmp.data.flow import FlowStore

            # in-process: DIS takes ~5 ms per 6-camera frame at 128x352, less than a pool start-up
            for st, sd in stores:
                FlowStore(st, self.flow_preset).ensure(sd, workers=1)

    def setup(self, stage: str | None = None) -> None:
        self.per_device_batch_size  # noqa: B018 - raise early on a bad global batch size
        wanted = {
            "fit": ("train", "val"),
            "validate": ("val",),
            "test": ("test",),
            "predict": ("test",),
        }
        for split in wanted.get(stage, SPLITS):
            if split not in self.datasets:
                self.datasets[split] = DATASET_BUILDERS[self.source](self, split)

    def _loader(self, split: str, train: bool) -> DataLoader:
        if split not in self.datasets:
            self.setup({"train": "fit", "val": "validate"}.get(split, "test"))
        ds = self.datasets[split]
        ws = self.world_size()
        rank = self.trainer.global_rank if ws > 1 else 0
        kw: dict = dict(
            batch_size=self.per_device_batch_size,
            collate_fn=collate,
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            persistent_workers=self.persistent_workers,
            drop_last=train,
        )
        if train:  # resumable mid-epoch (inmp.data.resume), on one device and under DDP
            sampler = ResumableSampler(
                ds, num_replicas=ws, rank=rank, shuffle=True, seed=self.seed, drop_last=True
            )
            return ResumableDataLoader(ds, sampler=sampler, progress=self._train_progress, **kw)
        if ws > 1:
            kw["sampler"] = DistributedSampler(
                ds, num_replicas=ws, rank=rank, shuffle=False, seed=self.seed, drop_last=False
            )
        return DataLoader(ds, **kw)

    def _train_progress(self) -> tuple[int, int]:
        """(epoch, batches completed in it) of the trainer's fit loop (0, 0 without one)."""
        loop = getattr(getattr(self, "trainer", None), "fit_loop", None)
        if loop is None:
            return 0, 0
        return (
            loop.epoch_progress.current.processed,
            loop.epoch_loop.batch_progress.current.completed,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", train=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", train=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", train=False)


def _build_synthetic(dm: InmpDataModule, split: str) -> Dataset:
    from inmp.data.synthetic import SyntheticDataset

    def dataset(driver: str, seeds: list[int]) -> SyntheticDataset:
        return SyntheticDataset(
            dm.episode_store(driver),
            seeds,
            dm.window,
            flow=dm.flow,
            flow_preset=dm.flow_preset,
            cache_size=int(dm.synthetic.get("cache_size", 8)),
            ego_label=driver == "expert",
            images=dm.images,
        )

    ds = dataset("expert", split_seeds(dm.synthetic.get("splits", {}), split))
    extra = dm.extra_train if split == "train" else None
    return ds if extra is None else ConcatDataset([ds, dataset(*extra)])


def _build_nuscenes(dm: InmpDataModule, split: str) -> Dataset:
    from inmp.data.nuscenes import NuScenesDataset

    common = {
        "image_size": dm.image_size,
        "grid": dm.grid,
        "window": dm.window,
        "flow": dm.flow,
        "flow_preset": dm.flow_preset,
        "images": dm.images,
    }
    return NuScenesDataset(split=split, **{**common, **dm.nuscenes})


DATASET_BUILDERS: dict[str, Callable[[InmpDataModule, str], Dataset]] = {
    "synthetic": _build_synthetic,
    "nuscenes": _build_nuscenes,
}
