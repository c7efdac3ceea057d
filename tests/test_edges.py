"""The compiled edge passes (receiver/image/edges.c: chords, lit lines, crossings), the conic fit
(conic_fit.c), the outline check's rings (rings.c) and how they are built (receiver.native)."""
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from receiver import native
from receiver.image import edges as edges_module
from receiver.image import ellipse
from receiver.geometry.conic import conic_to_ellipse, ellipse_to_conic
from receiver.image.edges import (Region, edge_crossings, edge_lines, edge_roughness, first_pass_chords, linear_levels,
                                  predicted_chords)
from receiver.image.ellipse import fit_ellipse_direct
from receiver.image.outline_check import _ring_levels


def _region(a: np.ndarray, readout_axis: str = "rows") -> Region:
    """The whole of a uint8 array (lines x across) as a region."""
    return Region(a if readout_axis == "rows" else np.ascontiguousarray(a.T), (0, 0, 10 ** 6, 10 ** 6), readout_axis)


def _disc_lines(edge_px: float, n_lines: int = 40, width: int = 80, level: float = 120.0, bg: float = 10.0):
    """Lines whose light starts at across-position ``edge_px`` (a left edge: lamp to the right),
    blurred like a lens (erf, sigma 0.9 px), in uint8."""
    x = np.arange(width, dtype=float)
    step = 0.5 * (1 + np.vectorize(math.erf)((x - edge_px) / (0.9 * math.sqrt(2))))
    return np.tile(np.round(bg + (level - bg) * step), (n_lines, 1)).astype(np.uint8)


def _disc(radius: float = 20.3, centre=(40.2, 35.6), shape=(72, 84), level: float = 100.0, bg: float = 2.0):
    """A flat disc (area-sampled edge) in readout coordinates a[line, across], uint8."""
    yy, xx = np.mgrid[:shape[0], :shape[1]]
    sub = np.zeros(shape)
    for dy in np.linspace(-0.4, 0.4, 5):                 # 5 x 5 samples per pixel
        for dx in np.linspace(-0.4, 0.4, 5):
            sub += np.hypot(xx + dx - centre[0], yy + dy - centre[1]) <= radius
    return np.round(bg + (level - bg) * sub / 25).astype(np.uint8)


def test_the_first_pass_chords_end_just_outside_the_disc_on_every_step_th_line():
    a, (cx, cy), r = _disc(), (40.2, 35.6), 20.3
    rows, left, right, rim, threshold = first_pass_chords(_region(a), (cy - 21, cy + 21), cx, 3.0, step=4)
    assert np.all(np.diff(rows) == 4) and rows[0] >= cy - 21
    half = np.sqrt(np.maximum(r * r - (rows - cy) ** 2, 0))
    inner = half > 8                                    # off the caps, where the chord is well defined
    # each guess is the first dark pixel's boundary: a pixel or two outside the edge
    assert np.all((cx - half - left)[inner] > -0.6) and np.all((cx - half - left)[inner] < 2.0)
    assert np.all((right - cx - half)[inner] > -0.6) and np.all((right - cx - half)[inner] < 2.0)
    assert np.allclose(rim[inner], 98.0, atol=1.0)       # the rim level over the background
    assert np.all(threshold >= 3.0)


def test_predicted_chords_are_the_outline_s_chords_with_their_levels():
    a = _disc()
    q = ellipse_to_conic(np.array([40.2, 35.6]), np.array([20.3, 20.3]), 0.0)
    rows, left, right, interior = predicted_chords(_region(a), q, 0.93)
    assert rows[0] >= 35.6 - 0.93 * 20.3 and rows[-1] <= 35.6 + 0.93 * 20.3
    half = np.sqrt(20.3 ** 2 - (rows - 35.6) ** 2)
    assert np.allclose(left, 40.2 - half) and np.allclose(right, 40.2 + half)
    long = right - left > 20
    assert np.allclose(interior[long], 98.0, atol=1.0)
    with pytest.raises(ValueError, match="not an ellipse"):
        predicted_chords(_region(a), np.diag([1.0, -1.0, -1.0]), 0.93)


def test_a_pass_keeps_at_most_max_lines_spread_over_the_lit_lines_and_ties_count_as_lit():
    a = _disc()
    q = ellipse_to_conic(np.array([40.2, 35.6]), np.array([20.3, 20.3]), 0.0)
    rows, left, right, interior = predicted_chords(_region(a), q, 0.93)
    n = len(rows)
    interior = np.full(n, 98.0)
    interior[::3] = 49.0                                # exactly half of the brightest: still lit
    interior[1] = 48.9                                  # below half: dark
    pts, plateau, background, lit, _ = edge_lines(_region(a), rows, left, right, interior, q, lit_fraction=0.5,
                                                  min_contrast_dn=3.0, max_lines=None, half_window=3)
    assert lit == n - 1 and rows[1] not in pts[:, 1]
    pts, *_, lit, _ = edge_lines(_region(a), rows, left, right, interior, q, lit_fraction=0.5, min_contrast_dn=3.0,
                                 max_lines=10, half_window=3)
    lines = np.unique(pts[:, 1])
    assert lit == n - 1 and len(lines) == 10 and lines[0] == rows[0] and lines[-1] == rows[-1]
    # both ends of each line, on the disc's edge
    assert np.all(np.abs(np.hypot(pts[:, 0] - 40.2, pts[:, 1] - 35.6) - 20.3) < 0.15)


def test_the_conic_fit_takes_a_noise_free_circle_through_the_general_eigensolver():
    # (exact points: the reduced problem's roots repeat and the cubic's eigenvectors are not unique)
    t = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    for (a, b), angle in (((100.0, 100.0), 0.0), ((50.0, 20.0), 0.3)):
        pts = np.column_stack([a * np.cos(t), b * np.sin(t)])
        pts = pts @ np.array([[np.cos(angle), np.sin(angle)], [-np.sin(angle), np.cos(angle)]]) + [500.0, 300.0]
        centre, axes, _ = conic_to_ellipse(fit_ellipse_direct(pts))
        assert np.allclose(centre, [500.0, 300.0], atol=1e-9) and np.allclose(axes, [a, b], atol=1e-9)
    # (the circle is the case the cubic cannot take: the kernel hands it over, status 1)
    circle = np.ascontiguousarray(np.column_stack([100 * np.cos(t) + 500, 100 * np.sin(t) + 300]))
    q, aux = np.empty(9), np.empty(21)
    assert ellipse._FIT(circle.ctypes.data, len(circle), q.ctypes.data, aux.ctypes.data) == 1


def test_ring_levels_leave_out_the_samples_beyond_the_frame():
    gray = np.full((60, 80), 10, dtype=np.uint8)
    gray[:, 40:] = 30
    m = np.eye(2) / 20.0 ** 2                            # a circle of radius 20 px
    lines = np.array([30, 31])
    inside = _ring_levels(gray, None, lines, lines - 30.0, 40.0, m, np.array([[0.5, 0.9]]), 0)
    assert np.allclose(inside, 20.0)                     # 4 samples at 10 DN (left), 4 at 30 (right)
    cut = _ring_levels(gray, None, lines, lines - 30.0, 75.0, m, np.array([[0.5, 0.9]]), 0)
    assert np.allclose(cut, 30.0)                        # only the left samples lie in the frame
    gone = _ring_levels(gray, None, lines, lines - 30.0, 150.0, m, np.array([[0.5, 0.9]]), 0)
    assert np.all(np.isnan(gone))
    # a view (here the frame stored transposed, read along columns) is read in place, alike
    stored = np.ascontiguousarray(gray.T).T
    assert not stored.flags.c_contiguous
    assert np.array_equal(_ring_levels(stored, None, lines, lines - 30.0, 75.0, m, np.array([[0.5, 0.9]]), 0), cut)


def test_a_blurred_edge_is_found_where_it_is_half_way_up():
    a = _disc_lines(30.37)
    n = len(a)
    r = np.arange(n)
    x, plateau, background, contrast = edge_crossings(_region(a), r, np.full(n, 29.0), np.ones(n), np.ones(n),
                                                      np.zeros(n), np.full(n, np.nan), 3.0, 3)
    # the levels beside the guess: 3..9 px inside, 4..10 px outside
    assert np.allclose(plateau, a[0, 32:39].mean()) and np.allclose(background, a[0, 19:26].mean())
    assert np.allclose(contrast, plateau - background)
    # linear interpolation between the two pixel centres that bracket the half-level
    assert np.all(np.abs(x - 30.37) < 0.05)
    # from the other side (the lamp to the left: inward -1) the same edge of the mirrored lines
    xm, *_ = edge_crossings(_region(np.ascontiguousarray(a[:, ::-1])), r, np.full(n, 79 - 29.0), -np.ones(n), np.ones(n),
                            np.zeros(n), np.full(n, np.nan), 3.0, 3)
    assert np.allclose(79 - xm, x, atol=1e-9)


def test_near_rim_takes_the_level_just_past_the_blur_where_light_rises_right_inside():
    """LED light peaking 9 px inside the rim (2.5x the diffuser's level) lifts the level 3..5 px
    in, and the half-level lands on its flank: 0.37 px inside.  With near_rim the level comes
    from 2..3 px in, just past the blur.  On a plain edge both are the same."""
    a = _disc_lines(30.37, level=60.0).astype(float)
    x = np.arange(a.shape[1], dtype=float)
    lit = np.clip(np.round(a + 150.0 * np.exp(-0.5 * ((x - 39.37) / 2.0) ** 2)), 0, 255).astype(np.uint8)
    n = len(lit)
    args = (np.arange(n), np.full(n, 29.0), np.ones(n), np.ones(n), np.zeros(n), np.full(n, np.nan), 3.0, 3)
    usual = edge_crossings(_region(lit), *args)[0]
    near = edge_crossings(_region(lit), *args, near_rim=True)[0]
    assert np.all(usual - 30.37 > 0.3) and np.all(np.abs(near - 30.37) < 0.15)
    plain = _disc_lines(30.37)
    assert np.array_equal(edge_crossings(_region(plain), *args)[0], edge_crossings(_region(plain), *args, near_rim=True)[0])


def test_body_cap_puts_the_edge_on_the_rim_s_step_not_up_an_annulus_ramp():
    """An LED annulus just inside the rim makes the rim's step (2 -> 10 DN) run on into a ramp
    (3 DN/px up to 30 DN): the half-level of the level 3..5 px further in lies well up the ramp,
    ~2 px inside the rim.  Capped at the edge's body level (body_cap x its contrast, the
    contrast here being the ramp's level 3..9 px in), the crossing is on the step."""
    x = np.arange(80, dtype=float)
    step = 0.5 * (1 + np.vectorize(math.erf)((x - 30.37) / (0.9 * math.sqrt(2))))
    ramp = np.clip(3.0 * (x - 30.37), 0.0, 20.0) * step
    a = np.tile(np.round(2.0 + 8.0 * step + ramp), (20, 1)).astype(np.uint8)
    n = len(a)
    args = (np.arange(n), np.full(n, 29.0), np.ones(n), np.ones(n), np.zeros(n), np.full(n, np.nan), 3.0, 3)
    usual = edge_crossings(_region(a), *args)
    contrast = usual[3][0]
    capped = edge_crossings(_region(a), *args, body_cap=8.0 / contrast)[0]
    assert np.all(usual[0] - 30.37 > 1.5) and np.all(np.abs(capped - 30.37) < 0.3), (usual[0][0], capped[0])
    plain = _disc_lines(30.37)                     # a cap above the edge's own level changes nothing
    assert np.array_equal(edge_crossings(_region(plain), *args)[0], edge_crossings(_region(plain), *args, body_cap=1.5)[0])


def _ring_disc(ring: str, radius: float = 40.3, centre=(60.2, 55.6), shape=(112, 124)):
    """A disc (level 60 over 2) whose light is 2.5x higher on an LED ring at 0.85 radii
    (Gaussian section, sigma 0.06 radii): an annulus, 8 spots, or none; blurred (sigma 0.9)."""
    yy, xx = np.mgrid[:shape[0], :shape[1]].astype(float)
    rho, phi = np.hypot(xx - centre[0], yy - centre[1]) / radius, np.arctan2(yy - centre[1], xx - centre[0])
    light = np.ones(shape)
    if ring == "annulus":
        light += 2.5 * np.exp(-0.5 * ((rho - 0.85) / 0.06) ** 2)
    elif ring == "spots":
        dphi = (phi + np.pi / 8) % (np.pi / 4) - np.pi / 8
        light += 2.5 * np.exp(-0.5 * ((rho * np.cos(dphi) - 0.85) ** 2 + (rho * np.sin(dphi)) ** 2) / 0.06 ** 2)
    img = cv2.GaussianBlur(2.0 + 58.0 * light * (rho <= 1.0), (0, 0), 0.9)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def test_body_ratio_is_under_1_all_around_only_for_an_annulus_just_inside_the_rim():
    """The body (0.35..0.6 of each half chord out from its middle) over the rim's level
    (3..9 px inside each end): about 1 on a flat disc; under 0.8 at every end when an annulus
    lifts the light just inside the rim; with 8 LED spots there only the ends on a spot are
    (the 90th percentile stays near 1), so only the annulus is fitted again (ellipse.py).  Too
    few lines: (0, 0)."""
    q = ellipse_to_conic(np.array([60.2, 55.6]), np.array([40.3, 40.3]), 0.0)
    ratios = {}
    for ring in ("none", "annulus", "spots"):
        a = _ring_disc(ring)
        rows, left, right, _ = predicted_chords(_region(a), q, 0.93)
        ratios[ring] = edges_module.body_ratio(_region(a), rows, left, right, 3.0)
    assert abs(ratios["none"][0] - 1) < 0.05 and abs(ratios["none"][1] - 1) < 0.05, ratios
    assert ratios["annulus"][1] < 1 / ellipse.BODY_RIM_RATIO, ratios
    assert ratios["spots"][1] > 1 / ellipse.BODY_RIM_RATIO, ratios
    rows, left, right, _ = predicted_chords(_region(_ring_disc("none")), q, 0.93)
    assert edges_module.body_ratio(_region(_ring_disc("none")), rows[:3], left[:3], right[:3], 3.0) == (0.0, 0.0)


def test_roughness_is_the_noise_for_noisy_edges_and_far_more_for_points_moved_off():
    """A blurred disc with pixel noise sd 3 DN: its edge points' offsets, as levels, are about
    the noise (ratio ~1); a third of them moved 2 px inward (LED light pulling them) make the
    residual several times the noise.  Distances given (an undistorted fit's) replace the
    Sampson distances to the region's outline."""
    rng = np.random.default_rng(3)
    a = cv2.GaussianBlur(_disc(radius=30.3, centre=(50.2, 45.6), shape=(92, 104)).astype(float), (0, 0), 0.9)
    a = np.clip(np.round(a + rng.normal(0.0, 3.0, a.shape)), 0, 255).astype(np.uint8)
    q = ellipse_to_conic(np.array([50.2, 45.6]), np.array([30.3, 30.3]), 0.0)
    rows, left, right, interior = predicted_chords(_region(a), q, 0.93)
    pts, *_ = edge_lines(_region(a), rows, left, right, interior, q, lit_fraction=0.5, min_contrast_dn=3.0,
                         max_lines=None, half_window=3)
    residual, noise = edge_roughness(_region(a), pts, fit_ellipse_direct(pts))
    assert noise == pytest.approx(3.0, rel=0.2) and 0.5 < residual / noise < 2.0
    moved = pts.copy()
    moved[::3, 0] += np.where(moved[::3, 0] < 50.2, 2.0, -2.0)
    residual_moved, noise_moved = edge_roughness(_region(a), moved, fit_ellipse_direct(moved))
    assert residual_moved / noise_moved > 4.0 and noise_moved == pytest.approx(noise, rel=0.1)
    assert edge_roughness(_region(a), pts, q, np.zeros(len(pts)))[0] == 0.0
    with pytest.raises(ValueError, match="not an ellipse"):
        edge_roughness(_region(a), pts, np.diag([1.0, -1.0, -1.0]))
    with pytest.raises(IndexError, match="outside the region"):
        edge_roughness(_region(a), pts + [0.0, 200.0], q)


def test_no_edge_near_the_guess_is_nan_and_a_line_outside_the_region_is_refused():
    a = _disc_lines(30.37)
    r = np.arange(4)
    far = edge_crossings(_region(a), r, np.full(4, 60.0), np.ones(4), np.ones(4), np.zeros(4), np.full(4, np.nan), 3.0, 3)[0]
    assert np.all(np.isnan(far))                   # all lit around x = 60: no crossing within 3 px
    with pytest.raises(IndexError, match="outside the region"):
        edge_crossings(_region(a), np.array([0, 40]), np.full(2, 29.0), np.ones(2), np.ones(2), np.zeros(2),
                       np.full(2, np.nan), 3.0, 3)


def test_the_kernel_is_built_once_per_source_and_a_missing_compiler_says_so(tmp_path, monkeypatch):
    monkeypatch.setenv("VLP_CACHE_DIR", str(tmp_path / "cache"))
    native.load("edges", edges_module.__file__)
    built = list((tmp_path / "cache").iterdir())
    assert len(built) == 1 and built[0].name.startswith("edges-") and built[0].suffix == ".so"
    stamp = built[0].stat().st_mtime_ns
    native.load("edges", edges_module.__file__)            # cached: not built again
    assert built[0].stat().st_mtime_ns == stamp and len(list((tmp_path / "cache").iterdir())) == 1
    monkeypatch.setenv("VLP_CACHE_DIR", str(tmp_path / "empty"))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    with pytest.raises(native.NativeBuildError, match="needs a C compiler"):
        native.load("edges", edges_module.__file__)
    assert not any((tmp_path / "empty").iterdir())   # nothing half-built left behind
    monkeypatch.delenv("CC")
    (tmp_path / "a-file").write_text("")
    monkeypatch.setenv("VLP_CACHE_DIR", str(tmp_path / "a-file" / "vlp"))      # not a directory
    with pytest.raises(native.NativeBuildError, match="set VLP_CACHE_DIR to a writable directory"):
        native.load("edges", edges_module.__file__)


def test_a_kernel_is_built_again_when_a_header_it_includes_changes(tmp_path, monkeypatch):
    import shutil
    monkeypatch.setenv("VLP_CACHE_DIR", str(tmp_path / "cache"))
    src = tmp_path / "src"
    src.mkdir()
    for name in ("rings.c", "select.h"):
        shutil.copy(Path(edges_module.__file__).with_name(name), src / name)
    native.load("rings", str(src / "outline_check.py"))
    with open(src / "select.h", "a") as f:
        f.write("/* edited */\n")
    native.load("rings", str(src / "outline_check.py"))
    assert len(list((tmp_path / "cache").glob("rings-*.so"))) == 2
    # and a header in another package (the outline fit's Sampson distance is geometry's)
    image, geometry = tmp_path / "receiver" / "image", tmp_path / "receiver" / "geometry"
    image.mkdir(parents=True)
    geometry.mkdir()
    for name in ("conic_fit.c", "select.h"):
        shutil.copy(Path(edges_module.__file__).with_name(name), image / name)
    shutil.copy(Path(edges_module.__file__).parent.parent / "geometry" / "sampson.h", geometry / "sampson.h")
    native.load("conic_fit", str(image / "ellipse.py"))
    with open(geometry / "sampson.h", "a") as f:
        f.write("/* edited */\n")
    native.load("conic_fit", str(image / "ellipse.py"))
    assert len(list((tmp_path / "cache").glob("conic_fit-*.so"))) == 2


def test_an_array_address_is_its_first_element_whatever_the_array():
    frame = np.arange(60, dtype=np.uint8).reshape(6, 10)
    locked = np.arange(5.0)
    locked.setflags(write=False)
    for a in (np.empty(7), frame, frame[2:5, 3:8], frame.T, frame[1:], locked, np.empty(0), np.empty((3, 0))):
        assert native.address(a) == a.ctypes.data
    # and a kernel reads what is there: Sampson's (r^2 - 1) / 2r of points off the unit circle
    from receiver.image.ellipse import sampson_distance
    assert np.allclose(sampson_distance(np.diag([1.0, 1.0, -1.0]), np.array([[2.0, 0.0], [0.0, 0.5]])), [0.75, -0.75])


def test_a_region_reads_the_frame_in_place_along_either_axis_through_its_levels():
    gray = np.random.default_rng(3).integers(0, 256, size=(50, 70)).astype(np.uint8)
    levels = linear_levels(2.2)
    box = (10, 5, 60, 45)                                 # u0, v0, u1, v1
    rows, columns = Region(gray, box, "rows", levels), Region(gray, box, "columns", levels)
    assert np.array_equal(rows.array(), levels[gray[5:45, 10:60]]) and (rows.l0, rows.c0) == (5, 10)
    assert np.array_equal(columns.array(), levels[gray[5:45, 10:60].T]) and (columns.l0, columns.c0) == (10, 5)
    # a disc stored transposed and read along columns gives the chords read along rows
    a = _disc()
    stored = np.ascontiguousarray(a.T)                   # readout lines are now the columns
    by_rows = first_pass_chords(_region(a), (15.0, 56.0), 40.2, 3.0)
    by_columns = first_pass_chords(Region(stored, (0, 0, 10 ** 6, 10 ** 6), "columns"), (15.0, 56.0), 40.2, 3.0)
    for x, y in zip(by_rows, by_columns):
        assert np.array_equal(x, y, equal_nan=True)
    with pytest.raises(TypeError, match="uint8"):
        Region(gray.astype(float), box, "rows")


def test_the_inliers_of_a_fit_are_those_within_four_robust_sigmas_or_the_floor():
    rng = np.random.default_rng(11)
    t = rng.uniform(0, 2 * np.pi, 301)
    pts = np.column_stack([200 + 80 * np.cos(t), 150 + 50 * np.sin(t)]) + rng.normal(0, 0.2, (301, 2))
    pts[[7, 90, 250]] += [[6.0, 0.0], [0.0, -4.0], [3.0, 3.0]]           # three points off the rim
    q = fit_ellipse_direct(pts)
    r = ellipse.sampson_distance(q, pts)
    sigma = 1.4826 * np.median(np.abs(r - np.median(r)))
    for floor in (0.1, 1.0, 10.0):
        keep = ellipse.inliers(q, pts, floor)
        assert keep.dtype == bool and np.array_equal(keep, np.abs(r) <= max(floor, 4 * sigma))
    assert not ellipse.inliers(q, pts, 1.0)[[7, 90, 250]].any()
    assert ellipse.inliers(q, pts[:2], 1.0).all()                       # an even count: the median of two
    assert ellipse.inliers(q, np.empty((0, 2)), 1.0).shape == (0,)


def test_an_ellipse_s_parameters_as_floats_are_conic_to_ellipse_s():
    from receiver.geometry.conic import ellipse_parameters
    q = ellipse_to_conic(np.array([310.5, -42.0]), np.array([120.0, 35.5]), 2.5)
    (u, v), (major, minor), angle = conic_to_ellipse(q)
    assert ellipse_parameters(q) == (u, v, major, minor, angle)
    assert all(type(x) is float for x in ellipse_parameters(q))
    assert ellipse._line_extent(q) == pytest.approx((v - math.hypot(major * math.sin(angle), minor * math.cos(angle)),
                                                     v + math.hypot(major * math.sin(angle), minor * math.cos(angle))))
    with pytest.raises(ellipse.FitError):
        ellipse._line_extent(np.diag([1.0, -1.0, 1.0]))                   # a hyperbola
