"""Cache faults (issue 11): a complete cache on a read-only filesystem is usable, a full disk
names the directory and the space needed and leaves no ``*.tmp``, a regenerated corrupt entry
is logged by name, and the nuScenes root error names the key that works."""

from __future__ import annotations

import errno
import hashlib
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from inmp.data.store import EpisodeStore, StoreError
from tests.helpers.env import pythonpath
from tests.helpers.fake_episodes import fake_generator, gen_cfg, make_dm


def tree_hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _can_mount_read_only(tmp_path: Path) -> bool:
    if not shutil.which("unshare"):
        return False
    probe = subprocess.run(
        [
            "unshare",
            "-m",
            "sh",
            "-c",
            f"mount --bind {tmp_path} {tmp_path} && mount -o remount,ro,bind {tmp_path} {tmp_path}",
        ],
        capture_output=True,
    )
    return probe.returncode == 0


def test_complete_cache_on_a_read_only_filesystem_is_usable(tmp_path):
    cache = tmp_path / "cache"
    dm = make_dm(cache)
    dm.prepare_data()  # fills the cache (train, val and test episodes)
    before = tree_hashes(cache)
    if not _can_mount_read_only(tmp_path):
        pytest.skip("needs unshare -m and a bind mount to make a read-only filesystem")
    script = (
        "from tests.helpers.fake_episodes import make_dm\n"
        f"dm = make_dm({str(cache)!r})\n"
        "dm.prepare_data(); dm.setup('fit')\n"
        "b = next(iter(dm.train_dataloader()))\n"
        "print('batch', tuple(b.images.shape))\n"
    )
    proc = subprocess.run(
        [
            "unshare",
            "-m",
            "sh",
            "-c",
            f"mount --bind {cache} {cache} && mount -o remount,ro,bind "
            f'{cache} {cache} && touch {cache}/probe 2>/dev/null && exit 9; exec "$0" "$@"',
            sys.executable,
            "-c",
            script,
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONPATH": pythonpath(), "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]  # 9: the mount was not read-only
    assert "batch (4, 5, 6, 3, 16, 40)" in proc.stdout
    assert tree_hashes(cache) == before


def test_disk_full_names_the_dir_and_the_space_and_leaves_no_tmp(tmp_path, monkeypatch):
    store = EpisodeStore(tmp_path, gen_cfg(), generator=fake_generator)
    store.ensure([0])
    before = tree_hashes(tmp_path)
    real = np.lib.format.write_array

    def full_disk(fp, array, *args, **kwargs):
        fp.write(b"x" * 1000)  # some bytes land, then the device is full
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np.lib.format, "write_array", full_disk)
    with pytest.raises(StoreError) as err:
        store.ensure([1])
    monkeypatch.setattr(np.lib.format, "write_array", real)
    msg = str(err.value)
    assert f"no space left on the device of {store.dir}" in msg and "episode_1.npz" in msg
    assert "MB (uncompressed)" in msg and "MB are free" in msg and "INMP_CACHE_DIR" in msg
    assert not list(tmp_path.rglob("*.tmp")) and not store.path(1).exists()
    assert tree_hashes(tmp_path) == before  # the complete entry of episode 0 is untouched
    assert store.ensure([1]) == [1]  # space back: it is generated normally


def test_regenerated_corrupt_entry_is_logged_by_name(tmp_path, caplog):
    store = EpisodeStore(tmp_path, gen_cfg(), generator=fake_generator)
    store.ensure([0, 1])
    flipped = bytearray(store.path(1).read_bytes())
    flipped[len(flipped) // 2] ^= 0xFF
    store.path(1).write_bytes(bytes(flipped))
    good = store.path(0).read_bytes()
    with caplog.at_level(logging.WARNING, logger="inmp.data.store"):
        assert store.ensure([0, 1]) == [1]
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warned == [
        f"cache entry {store.path(1)} is incomplete or corrupt (missing sidecar, "
        "or size / sha1 differ from it): regenerating it"
    ]
    assert store.path(0).read_bytes() == good
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="inmp.data.store"):
        assert store.ensure([2]) == [2]  # a new entry is not a corrupt one
    assert not caplog.records


def test_nuscenes_root_error_names_the_key_that_works(tmp_path):
    from inmp.data.nuscenes import check_dataroot

    with pytest.raises(FileNotFoundError) as err:
        check_dataroot(tmp_path / "nope", "v1.0-mini")
    assert "data.nuscenes.dataroot" in str(err.value)
    assert "data.dataroot" not in str(err.value).replace("data.nuscenes.dataroot", "")
