"""The circle detector's array helpers give, bit for bit, what the plain numpy / OpenCV forms give."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stereo_fisheye.detect.circles.blobs import (
    _column_sums,
    _contour_moments,
    _median_rows,
    _nan_to_num,
    _shelves,
    unit_image,
)


def _random_mask(rng, h, w, n_blobs, speckle):
    m = np.zeros((h, w), np.uint8)
    for _ in range(n_blobs):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(0, 25)), int(rng.integers(0, 12)))
        cv2.ellipse(m, c, axes, float(rng.uniform(0, 180)), 0, 360, 255, int(rng.choice([-1, -1, 1, 2])))
    m[rng.random(m.shape) < speckle] = 255
    return m


def test_filled_contour_moments_are_those_of_each_contour_drawn_alone():
    """Moments of the filled outer contours, all drawn on one packed canvas, equal cv2.moments of
    each contour filled on its own (rings, holes with blobs inside, specks, blobs taller than the
    float32-exact range, blobs touching the border dropped)."""
    rng = np.random.default_rng(11)
    masks = [_random_mask(rng, 120 + 17 * k, 160 + 23 * k, 10 + 8 * k, 0.003 * (k % 4)) for k in range(12)]
    big = np.zeros((900, 700), np.uint8)
    cv2.ellipse(big, (350, 450), (200, 420), 20.0, 0, 360, 255, -1)  # 800+ rows tall
    cv2.circle(big, (350, 450), 60, 0, -1)
    cv2.circle(big, (350, 450), 15, 255, -1)  # a blob inside the hole
    masks.append(big)
    checked = 0
    for m in masks:
        h, w = m.shape
        cen, cov, area, rects = _contour_moments(m, max_area=1e7)
        contours, hier = cv2.findContours(m, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        want = {}
        for i in np.flatnonzero(hier[0][:, 3] < 0) if hier is not None else []:
            x, y, bw, bh = cv2.boundingRect(contours[i])
            if x > 0 and y > 0 and x + bw < w and y + bh < h and bw * bh >= 6:
                alone = np.zeros((bh, bw), np.uint8)
                cv2.drawContours(alone, [contours[i] - np.array([x, y], np.int32)], -1, 1, -1)
                want[(x, y, bw, bh)] = cv2.moments(alone, binaryImage=True)
        assert len(want) == len(area)
        for r, c, a in zip(rects.tolist(), cen, area):
            mo = want[tuple(r)]
            assert a == mo["m00"]
            if a > 0:
                np.testing.assert_allclose(c, [r[0] + mo["m10"] / a, r[1] + mo["m01"] / a], rtol=0, atol=1e-9)
            checked += 1
    assert checked > 200


def test_shelves_keep_rectangles_apart_and_inside_the_width():
    rng = np.random.default_rng(3)
    for k in range(30):
        n = int(rng.integers(1, 300))
        ww, hh = rng.integers(1, 400, n), rng.integers(1, 300, n)
        width = max(1024, int(ww.max()) + 1)
        pos, shelves, height = _shelves(ww, hh, width)
        assert sorted(np.concatenate([s[2] for s in shelves]).tolist()) == list(range(n))
        assert np.all(pos[:, 0] >= 0) and np.all(pos[:, 0] + ww <= width) and np.all(pos[:, 1] + hh <= height)
        occupied = np.zeros((height, width + 1), np.int32)
        for (x, y), a, b in zip(pos.tolist(), ww.tolist(), hh.tolist()):
            occupied[y:y + b, x:x + a + 1] += 1  # with the one-pixel gap to its right
        assert occupied.max() == 1


def test_column_sums_add_as_numpys_sum_of_each_row():
    rng = np.random.default_rng(5)
    for n in list(range(1, 140)) + [257]:
        p = rng.random((n, 333)) * rng.choice([1.0, 1e-7, 1e7, -1.0], (n, 333))
        assert np.array_equal(_column_sums(p), np.sum(p.T.copy(), axis=-1)), n


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_median_rows_and_nan_to_num_are_numpys(dtype):
    rng = np.random.default_rng(6)
    for k in range(1, 80):
        x = (rng.normal(0, 1, (30, k)) * rng.choice([1.0, 1e-6, 1e6], (30, 1))).astype(dtype)
        x[::7, ::3] = 0.5  # ties
        x[::11, ::5] = np.nan
        x[1::13, ::4] = np.inf
        x[2::13, ::4] = -np.inf
        x[3, 0] = -0.0
        got, want = _median_rows(x), np.median(x, axis=1)
        assert got.dtype == want.dtype and np.array_equal(got, want, equal_nan=True)
        assert np.array_equal(_median_rows(x[4]), np.median(x[4]), equal_nan=True)
        for v in (0.0, 0.5, 1e9):
            a, b = _nan_to_num(x, v), np.nan_to_num(x, nan=v)
            assert a.dtype == b.dtype and np.array_equal(a, b) and np.array_equal(np.signbit(a), np.signbit(b))


def test_unit_image_bounds_and_shifted_maps_give_the_same_samples():
    """A box that holds the points (however much larger) and maps shifted in place sample what
    the points' own window samples; a box that is not finite means the whole image."""
    rng = np.random.default_rng(8)
    img = (rng.random((150, 210)) * 255).astype(np.uint8)
    for k in range(40):
        q = np.stack([rng.uniform(-5, 214, (12, 9)), rng.uniform(-5, 154, (12, 9))]).astype(np.float32)
        _, plain, _ = unit_image(img)
        want = plain.remap(q[0], q[1])
        lo, hi = q.reshape(2, -1).min(1), q.reshape(2, -1).max(1)
        pad = rng.uniform(0, 30, 4)
        bounds = [(lo[0] - pad[0], lo[1] - pad[1], hi[0] + pad[2], hi[1] + pad[3]), (np.nan, 0.0, 1.0, 1.0)][k % 5 == 0]
        _, u, _ = unit_image(img)
        px, py = q[0].copy(), q[1].copy()
        assert np.array_equal(u.remap(px, py, bounds, shift_maps=True), want)
        assert np.array_equal(u.remap(q[0], q[1], bounds), want)  # the kept window serves it


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_image_levels_are_the_percentiles_of_the_subsample(dtype):
    """The levels are np.percentile (0.5, 99.5) of the float32 subsample, bit for bit, for 8-bit,
    16-bit and float images."""
    from stereo_fisheye.detect.circles.blobs import _levels

    rng = np.random.default_rng(9)
    for k in range(12):
        h, w = (int(v) for v in rng.integers(16, 700, 2))
        top = {np.uint8: 255, np.uint16: 65535, np.float32: 3.0}[dtype]
        img = (rng.beta(0.5, 0.5, (h, w)) * top).astype(dtype)
        _, lo, hi, _ = _levels(img)
        step = max(1, int(np.sqrt(h * w / 40_000)))
        want = np.percentile(img[::step, ::step].astype(np.float32), [0.5, 99.5])
        assert lo == want[0] and hi == want[1]
