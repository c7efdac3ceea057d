"""The front end's shortcuts give exactly what the plain computations they replace give.

Detection labels boxes of the mask rather than the whole mask, and finds the background's
median and MAD by counting rather than from a full histogram; the outline fit and the
decoder take medians and weighted means without numpy's generic wrappers.  Each must be
bit-identical to the reference, ties and order included.
"""
import cv2
import numpy as np
import pytest

from receiver.signal.decoder import _wmean
from receiver.image.detect import MIN_CONTRAST_DN, _components, background_threshold
from receiver.image.ellipse import _median


def _random_mask(rng, h, w):
    """Specks, or blobs of specks dilated, at one of several densities (uint8 0/1)."""
    mask = (rng.random((h, w)) < rng.choice([0.0005, 0.005, 0.05, 0.3])).astype(np.uint8)
    if rng.random() < 0.6:
        kernel = np.ones((int(rng.integers(1, 9)), int(rng.integers(1, 9))), np.uint8)
        mask = cv2.dilate(mask, kernel)
    return mask


@pytest.mark.parametrize("threads", [1, 2])
def test_components_match_whole_mask_labelling(threads):
    # Order, statistics and per-component masks as cv2 labels the whole mask (what
    # detect_blobs did before labelling boxes); with 2 threads OpenCV labels in stripes.
    rng = np.random.default_rng(7)
    old = cv2.getNumThreads()
    cv2.setNumThreads(threads)
    try:
        shapes = [tuple(int(v) for v in rng.integers(1, 260, 2)) for _ in range(150)] + [(756, 1008)] * 6
        for h, w in shapes:
            mask = _random_mask(rng, h, w)
            n, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(mask, 8, cv2.CV_32S,
                                                                               cv2.CCL_BBDT)
            for min_area in (0, 8):
                ref = [i for i in range(1, n) if stats[i, 4] >= min_area]
                got = _components(mask, min_area)
                assert [tuple(int(v) for v in stats[i]) for i in ref] == [c[:5] for c in got]
                for i, (x, y, cw, ch, _, sub) in zip(ref, got):
                    assert np.array_equal(sub, (labels[y:y + ch, x:x + cw] == i).astype(np.uint8))
    finally:
        cv2.setNumThreads(old)


def _threshold_from_histogram(small, min_contrast_dn=MIN_CONTRAST_DN, noise_factor=8.0):
    """The full-histogram median and MAD (the computation background_threshold replaces)."""
    hist = cv2.calcHist([small], [0], None, [256], [0, 256]).ravel().astype(np.int64)
    cum = hist.cumsum()
    n = cum[-1]
    bg = float(np.searchsorted(cum, 0.5 * n))
    dev = np.abs(np.arange(256) - bg)
    order = np.argsort(dev, kind="stable")
    mad = float(dev[order][np.searchsorted(hist[order].cumsum(), 0.5 * n)])
    return bg, bg + max(min_contrast_dn, noise_factor * 1.4826 * mad)


def test_background_threshold_is_the_full_histograms():
    rng = np.random.default_rng(11)
    for trial in range(600):
        h, w = (int(v) for v in rng.integers(1, 180, 2))
        kind = trial % 5
        if kind == 0:
            small = rng.integers(0, 256, (h, w))
        elif kind == 1:                                      # a background with noise
            small = np.clip(rng.normal(rng.uniform(0, 255), rng.uniform(0, 20), (h, w)), 0, 255)
        elif kind == 2:                                      # flat
            small = np.full((h, w), rng.integers(0, 256))
        elif kind == 3:                                      # two levels (half-way ties)
            small = rng.choice([0, 255], (h, w))
        else:                                                # few levels, sample rows unlike the rest
            small = rng.integers(0, 3, (h, w)) * rng.integers(1, 120)
            small[::8] = rng.integers(0, 256)
        small = small.astype(np.uint8)
        assert background_threshold(small) == _threshold_from_histogram(small)


def test_median_is_numpys():
    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 4, 7, 100, 229, 230):
        for dtype in (np.float64, np.float32):
            x = rng.normal(size=n).astype(dtype)
            x[rng.integers(0, n, n // 3)] = x[0]            # ties
            m = _median(x)
            assert m == np.median(x) and m.dtype == np.median(x).dtype
            if n > 1:
                x[n // 2] = np.nan
                assert np.isnan(_median(x)) and np.isnan(np.median(x))


def test_weighted_mean_is_numpys_average():
    rng = np.random.default_rng(9)
    for n in (1, 5, 60, 241):
        a, w = rng.normal(size=n), rng.uniform(0, 3, n)
        assert _wmean(a, w, w.sum()) == np.average(a, weights=w)
