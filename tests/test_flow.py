"""Backward optical flow (paper eq. 2) with OpenCV DIS: sign, magnitude and per-episode layout."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from inmp.data.flow import backward_flow, episode_flow, make_dis


def _texture(h: int = 96, w: int = 160, seed: int = 0) -> np.ndarray:
    noise = np.random.default_rng(seed).uniform(0, 255, (h // 4, w // 4, 3)).astype(np.float32)
    return cv2.GaussianBlur(
        cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC), (0, 0), 1.0
    ).astype(np.uint8)


def _shift(img: np.ndarray, du: int, dv: int) -> np.ndarray:
    """Content moved by (+du, +dv) px: out(u, v) = img(u - du, v - dv)."""
    return np.roll(img, (dv, du), axis=(0, 1))


@pytest.mark.parametrize("preset", ["ultrafast", "fast"])
def test_known_shift_gives_eq2_sign(preset):
    prev = _texture()
    curr = _shift(prev, 3, -2)  # I_t(u, v) = I_{t-1}(u - 3, v + 2)
    o = backward_flow(curr, prev, preset)
    assert o.shape == (2, 96, 160) and o.dtype == np.float32
    inner = o[:, 12:-12, 12:-12]  # away from the wrapped border
    # eq. 2: I_t(u, v) = I_{t-1}(u + O1, v + O2)  =>  O = (-3, +2)
    assert np.median(inner[0]) == pytest.approx(-3.0, abs=0.5)
    assert np.median(inner[1]) == pytest.approx(2.0, abs=0.5)
    # and the warp of eq. 2 reconstructs I_t from I_{t-1}
    vv, uu = np.mgrid[0:96, 0:160].astype(np.float32)
    warped = cv2.remap(prev, uu + o[0], vv + o[1], cv2.INTER_LINEAR)
    err = np.abs(warped.astype(float) - curr)[12:-12, 12:-12].mean()
    assert err < 0.25 * np.abs(prev.astype(float) - curr)[12:-12, 12:-12].mean()


def test_episode_flow_layout():
    base = np.stack([_texture(seed=c) for c in range(2)])  # 2 cameras
    frames = [np.stack([_shift(c, k, 0) for c in base]) for k in range(3)]  # +1 px per frame
    flow = episode_flow(frames, "ultrafast")
    assert flow.shape == (3, 2, 2, 96, 160) and flow.dtype == np.float16
    assert (flow[0] == 0).all()  # no frame before the first
    for k in (1, 2):
        for cam in range(2):
            assert np.median(flow[k, cam, 0, 12:-12, 12:-12]) == pytest.approx(-1.0, abs=0.5)
            assert np.abs(np.median(flow[k, cam, 1, 12:-12, 12:-12])) < 0.5


def test_unknown_preset():
    with pytest.raises(ValueError, match="data.flow_preset must be one of"):
        make_dis("slowest")


def test_flow_of_a_pair_does_not_depend_on_earlier_calls():
    rng = np.random.default_rng(3)
    a, b, c = (rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(3))
    b = np.roll(a, 2, axis=1)
    fresh = backward_flow(b, a)
    backward_flow(c, b)  # an unrelated pair in between
    assert np.array_equal(backward_flow(b, a), fresh)
