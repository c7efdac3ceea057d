"""The compiled edge crossings (receiver/image/crossings.c) and how they are built
(receiver.image.native)."""
import math

import numpy as np
import pytest

from receiver.image import native
from receiver.image.crossings import edge_crossings


def _disc_lines(edge_px: float, n_lines: int = 40, width: int = 80, level: float = 120.0, bg: float = 10.0):
    """Lines whose light starts at across-position ``edge_px`` (a left edge: lamp to the right),
    blurred like a lens (erf, sigma 0.9 px)."""
    x = np.arange(width, dtype=float)
    step = 0.5 * (1 + np.vectorize(math.erf)((x - edge_px) / (0.9 * math.sqrt(2))))
    return np.tile(bg + (level - bg) * step, (n_lines, 1)).astype(np.float32)


def test_a_blurred_edge_is_found_where_it_is_half_way_up():
    a = _disc_lines(30.37)
    n = len(a)
    r = np.arange(n)
    x, plateau, background, contrast = edge_crossings(a, r, np.full(n, 29.0), np.ones(n), np.ones(n),
                                                      np.zeros(n), np.full(n, np.nan), 3.0, 3)
    # the levels beside the guess: 3..9 px inside, 4..10 px outside
    assert np.allclose(plateau, a[0, 32:39].mean()) and np.allclose(background, a[0, 19:26].mean())
    assert np.allclose(contrast, plateau - background)
    # linear interpolation between the two pixel centres that bracket the half-level
    assert np.all(np.abs(x - 30.37) < 0.05)
    # from the other side (the lamp to the left: inward -1) the same edge of the mirrored lines
    xm, *_ = edge_crossings(np.ascontiguousarray(a[:, ::-1]), r, np.full(n, 79 - 29.0), -np.ones(n), np.ones(n),
                            np.zeros(n), np.full(n, np.nan), 3.0, 3)
    assert np.allclose(79 - xm, x, atol=1e-9)


def test_no_edge_near_the_guess_is_nan_and_a_line_outside_the_region_is_refused():
    a = _disc_lines(30.37)
    r = np.arange(4)
    far = edge_crossings(a, r, np.full(4, 60.0), np.ones(4), np.ones(4), np.zeros(4), np.full(4, np.nan), 3.0, 3)[0]
    assert np.all(np.isnan(far))                   # all lit around x = 60: no crossing within 3 px
    with pytest.raises(IndexError, match="outside the region"):
        edge_crossings(a, np.array([0, 40]), np.full(2, 29.0), np.ones(2), np.ones(2), np.zeros(2),
                       np.full(2, np.nan), 3.0, 3)


def test_the_kernel_is_built_once_per_source_and_a_missing_compiler_says_so(tmp_path, monkeypatch):
    monkeypatch.setenv("VLP_CACHE_DIR", str(tmp_path / "cache"))
    native.load("crossings")
    built = list((tmp_path / "cache").iterdir())
    assert len(built) == 1 and built[0].name.startswith("crossings-") and built[0].suffix == ".so"
    stamp = built[0].stat().st_mtime_ns
    native.load("crossings")                       # cached: not built again
    assert built[0].stat().st_mtime_ns == stamp and len(list((tmp_path / "cache").iterdir())) == 1
    monkeypatch.setenv("VLP_CACHE_DIR", str(tmp_path / "empty"))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    with pytest.raises(native.NativeBuildError, match="needs a C compiler"):
        native.load("crossings")
    assert not any((tmp_path / "empty").iterdir())   # nothing half-built left behind
    monkeypatch.delenv("CC")
    (tmp_path / "a-file").write_text("")
    monkeypatch.setenv("VLP_CACHE_DIR", str(tmp_path / "a-file" / "vlp"))      # not a directory
    with pytest.raises(native.NativeBuildError, match="set VLP_CACHE_DIR to a writable directory"):
        native.load("crossings")
