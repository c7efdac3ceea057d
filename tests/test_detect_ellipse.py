"""Lamp detection and sub-pixel outlines on simulated 12 MP JPEGs (receiver/image/detect.py,
receiver/image/ellipse.py), checked against the simulator's exact conics."""
from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from receiver.geometry.attitude import rotation_from_euler
from receiver.camera.profile import default_profile
from receiver.geometry.conic import conic_to_ellipse, ellipse_to_conic
from receiver.signal.decoder import decode_rows
from receiver.image.detect import (EmptyImageError, ImageLoadError, ImageNotFoundError, TruncatedImageError,
                                   UnreadableImageError, detect_blobs, lamp_blobs, load_image, reduce_image)
from receiver.image.measure import measure_lamps
from receiver.image.ellipse import (FitError, fit_ellipse_direct, fit_lamp, normalise_conic, row_profile,
                                    sampson_distance)
from receiver.signal.protocol import waveform_edges
from receiver.signal.rolling_shutter import row_on_fraction
from receiver.simulate import RenderOptions, render, write_frame
from receiver.track.windows import MAX_LINES

LAMPS = [(17, (0.0, 0.0, 2.5)), (200, (0.6, 0.0, 2.5))]     # the paper's pair, 2 m above the camera
DIST = (0.06, -0.1, 0.0004, -0.0002, 0.02)

# name: focal, (pitch, roll, azimuth) deg, camera position (None: aim at the pair), readout,
# distortion, display gamma
FRAMES = {
    "tilt30_rows": (3000.0, (30, 20, 0), None, "rows", None, 1.0),
    "tilt45_columns_distorted": (3300.0, (-45, 35, 60), (1.6, 0.3, 0.5), "columns", DIST, 1.0),
    "roll45_gamma": (2800.0, (10, -45, -120), None, "rows", None, 2.2),
}


def _pose(angles_deg, position):
    R = rotation_from_euler(*np.radians(angles_deg))
    if position is None:     # optical axis through the midpoint of the pair, camera 2 m below
        position = np.array([0.3, 0.0, 2.5]) - R[:, 2] * (2.0 / R[2, 2])
    return np.asarray(position, float), R


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Each frame rendered once, written as a real JPEG (q 90) and read back."""
    out = {}
    root = tmp_path_factory.mktemp("frames")
    for seed, (name, (f, angles, position, axis, dist, gamma)) in enumerate(FRAMES.items(), start=1):
        prof = default_profile(readout_axis=axis, distortion=dist, focal_px=f)
        pos, R = _pose(angles, position)
        img, truth = render(LAMPS, prof, f, pos, R, seed=seed, options=RenderOptions(gamma=gamma))
        path = root / f"{name}.jpg"
        write_frame(path, img, truth, quality=90)
        gray = load_image(path)
        t = time.perf_counter()
        blobs = detect_blobs(gray, readout_axis=axis)
        t_detect = time.perf_counter() - t
        lamps = lamp_blobs(blobs)
        t = time.perf_counter()
        fits = [fit_lamp(gray, b, readout_axis=axis, K=prof.K(), dist=dist, gamma=gamma) for b in lamps]
        t_fit = time.perf_counter() - t
        out[name] = dict(path=path, gray=gray, truth=truth, profile=prof, blobs=blobs, lamps=lamps,
                         fits=fits, gamma=gamma, t_detect=t_detect, t_fit=t_fit)
    return out


def _truth_for(truth, centre_px):
    """The truth lamp whose rendered outline's box is centred nearest ``centre_px``."""
    def gap(lamp):
        lo_u, lo_v, hi_u, hi_v = lamp["outline_bbox_px"]
        return np.hypot(0.5 * (lo_u + hi_u) - centre_px[0], 0.5 * (lo_v + hi_v) - centre_px[1])
    return min((lamp for lamp in truth["lamps"] if "conic_px" in lamp), key=gap)


# ---------------------------------------------------------------- detection

@pytest.mark.parametrize("name", FRAMES)
def test_both_lamps_detected_and_clutter_rejected(frames, name):
    fr = frames[name]
    assert all(lamp["in_frame"] == "full" for lamp in fr["truth"]["lamps"])
    assert len(fr["lamps"]) == 2
    found = sorted(_truth_for(fr["truth"], b.centre_px)["id"] for b in fr["lamps"])
    assert found == [17, 200]
    for b in fr["lamps"]:
        lamp = _truth_for(fr["truth"], b.centre_px)
        lo_u, lo_v, hi_u, hi_v = lamp["outline_bbox_px"]      # as rendered, i.e. distorted
        middle = (0.5 * (lo_u + hi_u), 0.5 * (lo_v + hi_v))
        assert np.hypot(*np.subtract(b.centre_px, middle)) < 0.15 * lamp["ellipse"]["semi_axes_px"][1]
        u0, v0, u1, v1 = b.bbox            # the search box holds the whole outline
        assert u0 < lo_u and hi_u < u1 and v0 < lo_v and hi_v < v1
    clutter = fr["truth"]["clutter"]
    assert {c["kind"] for c in clutter} == {"window", "streak"}
    for c in clutter:                      # something bright was found there, and rejected
        near = [b for b in fr["blobs"] if np.hypot(*np.subtract(b.centre_px, c["centre_px"]))
                < 0.5 * max(c["size_px"])]
        assert near and not any(b.accepted for b in near)
        assert all(b.flags & {"not_elliptical", "elongated"} for b in near)


def test_reduced_image_is_the_block_mean():
    # Detection's reduced frame: factors of 2 by successive halvings, the rest in one step,
    # each rounding to whole DN; at most two steps are within 1 DN of each block's exact mean
    # (ragged edge pixels dropped).
    gray = np.random.default_rng(3).integers(0, 256, (303, 410), dtype=np.uint8)
    for scale in (2, 3, 4, 6):
        small = reduce_image(gray, scale)
        h, w = 303 // scale, 410 // scale
        exact = gray[:h * scale, :w * scale].reshape(h, scale, w, scale).mean(axis=(1, 3))
        assert small.shape == (h, w) and small.dtype == np.uint8
        assert np.abs(small - exact).max() <= 1.0


def test_partial_lamp_is_flagged(tmp_path):
    prof = default_profile(1600, 1200)
    img, truth = render(LAMPS, prof, 1300.0, (-0.63, 0.05, 0.5), seed=4)
    assert [lamp["in_frame"] for lamp in truth["lamps"]] == ["full", "partial"]
    write_frame(tmp_path / "edge.jpg", img, truth)
    blobs = detect_blobs(load_image(tmp_path / "edge.jpg"))
    cut = truth["lamps"][1]["ellipse"]["centre_px"]
    at_edge = [b for b in blobs if np.hypot(*np.subtract(b.centre_px, cut)) < 60]
    assert len(at_edge) == 1 and at_edge[0].partial and at_edge[0].bbox[2] == 1600
    assert at_edge[0] not in lamp_blobs(blobs)
    assert at_edge[0] in lamp_blobs(blobs, include_partial=True)
    whole = lamp_blobs(blobs)
    assert len(whole) == 1 and not whole[0].partial
    assert np.hypot(*np.subtract(whole[0].centre_px, truth["lamps"][0]["ellipse"]["centre_px"])) < 8
    # measured only on request; the arc still gives an outline, flagged partial
    gray = load_image(tmp_path / "edge.jpg")
    assert len(measure_lamps(gray, prof)) == 1
    both = measure_lamps(gray, prof, include_partial=True)
    assert len(both) == 2
    arc = next(m for m in both if m.blob.partial)
    assert "partial" in arc.fit.flags
    centre, axes, _ = conic_to_ellipse(np.array(truth["lamps"][1]["conic_px"]))
    # an arc of ~half the outline pins the ellipse down only roughly (measured ~1 px)
    assert np.max(np.abs(arc.fit.centre_px - centre)) < 2.5
    assert np.max(np.abs(arc.fit.semi_axes_px - axes)) < 2.5


def test_saturated_lamp_is_flagged(tmp_path):
    prof = default_profile(1200, 900)
    for level, expect in ((0.78, False), (2.0, True)):
        img, truth = render([(5, (0.0, 0.0, 2.5))], prof, 1500.0, (0.0, 0.0, 0.5), seed=5,
                            options=RenderOptions(lamp_level=level, clutter=False))
        write_frame(tmp_path / "sat.jpg", img, truth)
        (m,) = measure_lamps(load_image(tmp_path / "sat.jpg"), prof)
        assert m.fit.saturated is expect
        _, axes, _ = conic_to_ellipse(np.array(truth["lamps"][0]["conic_px"]))
        if expect:         # clipped plateau + blooming: the outline grows, hence the flag
            assert np.mean(m.fit.semi_axes_px - axes) > 0.08      # measured +0.20 / +0.10 px
        else:
            assert np.max(np.abs(m.fit.semi_axes_px - axes)) < 0.1


def test_detection_and_fit_are_fast_on_12mp(frames):
    fr = frames["tilt30_rows"]
    assert fr["gray"].shape == (3024, 4032)
    # measured ~20 ms and ~10 ms for both lamps on a shared 2-core VM
    assert fr["t_detect"] < 0.5 and fr["t_fit"] < 0.5


# ---------------------------------------------------------------- outlines

@pytest.mark.parametrize("name", FRAMES)
def test_ellipse_matches_exact_conic(frames, name):
    """Centre, semi-axes and outline against the exact image conic.  Measured on these frames
    and 12 more lamps (other seeds): centre error <= 0.0096 px per coordinate (0.002-0.009 here),
    semi-axes <= 0.038 px (the gamma frame; <= 0.018 in the others), edge RMS 0.037-0.047 px,
    exact outline points <= 0.041 px from the fit.  Bounds at 2.5-3x those: a bias that shifts
    every crossing by 0.1 px (the centre by 0.1 px) fails, as 0.15 px did not catch."""
    fr = frames[name]
    for fit in fr["fits"]:
        exact = np.array(_truth_for(fr["truth"], fit.centre_px)["conic_px"])
        centre, axes, angle = conic_to_ellipse(exact)
        assert np.max(np.abs(fit.centre_px - centre)) < 0.03
        assert np.max(np.abs(fit.semi_axes_px - axes)) < 0.1
        assert fit.rms_px < 0.1 and not fit.saturated
        assert len(fit.edge_points_px) >= 40
        assert fit.refits == ()             # a plain disc's rim needs its edge level taken only once
        # the whole outline, not just five numbers: exact outline points lie on the fit
        t = np.linspace(0, 2 * np.pi, 90, endpoint=False)
        c, s = np.cos(angle), np.sin(angle)
        pts = centre + np.column_stack([axes[0] * np.cos(t) * c - axes[1] * np.sin(t) * s,
                                        axes[0] * np.cos(t) * s + axes[1] * np.sin(t) * c])
        assert np.max(np.abs(sampson_distance(fit.conic, pts))) < 0.08


def _moved_and_resized(conic_image: np.ndarray, shift_px, grow_px: float) -> np.ndarray:
    centre, axes, angle = conic_to_ellipse(conic_image)
    return ellipse_to_conic(centre + np.asarray(shift_px), axes + grow_px, angle)


@pytest.mark.parametrize("name", FRAMES)
def test_outline_from_a_prediction_is_the_outline_from_scratch(frames, name):
    """The tracked fit (``predicted``: last frame's outline) lands where the full search does,
    though the prediction is 30 px off (a swaying hand between frames) and 5 px too large or
    small (a lamp near the frame's edge): centre and semi-axes within 0.01 px (measured <= 0.0073
    px, at 1.5-2 px off in one pass; 0.044 px if one pass were kept at 5 px off).  A prediction
    where no lamp is (the window moved off it) is a FitError or a fit a size check rejects,
    never the old outline."""
    fr = frames[name]
    axis = fr["profile"].readout_axis
    opts = dict(readout_axis=axis, K=fr["profile"].K(), dist=fr["profile"].dist_coeffs(), gamma=fr["gamma"])
    for blob, fit in zip(fr["lamps"], fr["fits"]):
        for shift, grow in (((30.0, -20.0), 5.0), ((-25.0, 15.0), -5.0), ((10.0, 10.0), 1.5), ((0.4, 0.2), -0.3)):
            guess = _moved_and_resized(fit.conic_image, shift, grow)
            tracked = fit_lamp(fr["gray"], blob, predicted=guess, **opts)
            assert np.max(np.abs(tracked.centre_px - fit.centre_px)) < 0.01
            assert np.max(np.abs(tracked.semi_axes_px - fit.semi_axes_px)) < 0.01
        u0, v0, u1, v1 = blob.bbox
        elsewhere = _moved_and_resized(fit.conic_image, (0.0, 0.0), 0.0)
        empty = fr["gray"].copy()
        empty[v0:v1, u0:u1] = np.median(fr["gray"])
        try:
            ghost = fit_lamp(empty, blob, predicted=elsewhere, **opts)
        except FitError:
            continue
        assert not np.allclose(ghost.semi_axes_px, fit.semi_axes_px, rtol=0.2)


@pytest.mark.parametrize("name", FRAMES)
def test_a_tracked_fit_on_fewer_lines_keeps_the_outline(frames, name):
    """``max_lines`` (the tracked frame's speed, track.windows.MAX_LINES): the edge points come
    from at most that many lines, spread over the lit ones, and the outline stays within
    0.02 px of the fit from every line (measured <= 0.012 px at 64 lines, 0.017 at 32)."""
    fr = frames[name]
    opts = dict(readout_axis=fr["profile"].readout_axis, K=fr["profile"].K(), dist=fr["profile"].dist_coeffs(),
                gamma=fr["gamma"])
    for max_lines in (MAX_LINES, 32):
        for blob, fit in zip(fr["lamps"], fr["fits"]):
            guess = _moved_and_resized(fit.conic_image, (3.0, -2.0), 0.5)
            every = fit_lamp(fr["gray"], blob, predicted=guess, **opts)
            few = fit_lamp(fr["gray"], blob, predicted=guess, max_lines=max_lines, **opts)
            if every.lines_lit <= max_lines:
                assert np.array_equal(few.conic, every.conic)
                continue
            assert len(few.edge_points_px) <= 2 * max_lines < len(every.edge_points_px)      # two ends per line
            assert np.max(np.abs(few.centre_px - every.centre_px)) < 0.02
            assert np.max(np.abs(few.semi_axes_px - every.semi_axes_px)) < 0.02


@pytest.mark.parametrize("name", [n for n in FRAMES if FRAMES[n][5] == 1.0])
def test_edge_points_are_unbiased(frames, name):
    """The edge points lie on the exact outline on average: mean signed distance (px, + outside)
    below 0.008 px per lamp (measured <= 0.005).  Taking the plateau along the row (not the
    normal) and 3..9 px inside (not at the rim) made it -0.01..-0.02 px: the whole outline shrank,
    and more at the sides than near the caps, which biased the focal length and height."""
    fr = frames[name]
    for fit in fr["fits"]:
        exact = np.array(_truth_for(fr["truth"], fit.centre_px)["conic_px"])
        d = sampson_distance(normalise_conic(exact), fit.edge_points_px)
        assert abs(np.mean(d)) < 0.008, np.mean(d)


def test_undistortion_and_linearisation_matter(frames):
    """Skipping the profile's distortion or the JPEG's gamma costs accuracy the fit otherwise has."""
    fr = frames["tilt45_columns_distorted"]
    for b, fit in zip(fr["lamps"], fr["fits"]):
        exact = np.array(_truth_for(fr["truth"], fit.centre_px)["conic_px"])
        centre, axes, _ = conic_to_ellipse(exact)
        raw = fit_lamp(fr["gray"], b, readout_axis="columns")
        assert np.max(np.abs(raw.centre_px - centre)) > 1.0        # the corner moves by pixels
        assert np.max(np.abs(fit.centre_px - centre)) < 0.03       # measured <= 0.005
    fr = frames["roll45_gamma"]
    for b, fit in zip(fr["lamps"], fr["fits"]):
        exact = np.array(_truth_for(fr["truth"], fit.centre_px)["conic_px"])
        _, axes, _ = conic_to_ellipse(exact)
        raw = fit_lamp(fr["gray"], b)                               # half-levels in gamma space
        assert np.min(raw.semi_axes_px - axes) > 0.2                # the outline grows
        assert np.max(np.abs(fit.semi_axes_px - axes)) < 0.1        # measured <= 0.038


def test_direct_fit_exact_points_far_from_origin():
    """Hartley normalisation: exact points of a 12 MP-corner ellipse come back to 1e-7 px."""
    rng = np.random.default_rng(0)
    q = ellipse_to_conic((3950.3, 2980.7), (140.0, 95.0), 0.7)
    centre, axes, angle = conic_to_ellipse(q)
    t = np.sort(rng.uniform(0, 2 * np.pi, 200))
    c, s = np.cos(angle), np.sin(angle)
    pts = centre + np.column_stack([axes[0] * np.cos(t) * c - axes[1] * np.sin(t) * s,
                                    axes[0] * np.cos(t) * s + axes[1] * np.sin(t) * c])
    fit = fit_ellipse_direct(pts)
    fc, fa, fang = conic_to_ellipse(fit)
    assert np.allclose(fc, centre, atol=1e-7) and np.allclose(fa, axes, atol=1e-7)
    assert abs(fang - angle) < 1e-9
    assert sampson_distance(fit, centre[None, :])[0] < 0               # negative inside
    arc = fit_ellipse_direct(pts[t < np.pi])                           # half an outline still fits
    assert np.allclose(conic_to_ellipse(arc)[0], centre, atol=1e-6)
    with pytest.raises(FitError):
        fit_ellipse_direct(pts[:5])


# ---------------------------------------------------------------- row profile for the decoder

@pytest.mark.parametrize("name", ["tilt30_rows", "tilt45_columns_distorted"])
def test_row_profile_follows_the_lamp_timing_and_decodes(frames, name):
    fr = frames[name]
    prof = fr["profile"]
    for fit in fr["fits"]:
        lamp = _truth_for(fr["truth"], fit.centre_px)
        rp = row_profile(fr["gray"], fit, readout_axis=prof.readout_axis, gamma=fr["gamma"])
        n = len(rp.profile)
        assert rp.weights.min() > 0 and n > 2 * min(fit.semi_axes_px) - 10
        # line k of the profile is readout line first_line + k: it follows that line's on-fraction
        times, levels = waveform_edges(lamp["id"], 0.05)
        expected = row_on_fraction(times, levels, lamp["t0_s"] + rp.first_line * prof.row_time_s,
                                   prof.row_time_s, prof.exposure_s, n)
        assert np.corrcoef(rp.profile, expected)[0, 1] > 0.97
        shifted = row_on_fraction(times, levels, lamp["t0_s"] + (rp.first_line + 3) * prof.row_time_s,
                                  prof.row_time_s, prof.exposure_s, n)
        assert np.corrcoef(rp.profile, shifted)[0, 1] < 0.9
        result = decode_rows(rp.profile, prof.row_time_s, prof.exposure_s, weights=rp.weights)
        assert result.lamp_id == lamp["id"], result.reason


# ---------------------------------------------------------------- loading

def test_load_image_errors(tmp_path, frames):
    good = frames["tilt30_rows"]["path"].read_bytes()
    assert load_image(frames["tilt30_rows"]["path"]).shape == (3024, 4032)
    with pytest.raises(ImageNotFoundError):
        load_image(tmp_path / "nope.jpg")
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(EmptyImageError, match="empty"):
        load_image(tmp_path / "empty.jpg")
    (tmp_path / "cut.jpg").write_bytes(good[: len(good) // 2])
    with pytest.raises(TruncatedImageError, match="truncated"):
        load_image(tmp_path / "cut.jpg")
    (tmp_path / "header.jpg").write_bytes(good[:300])
    with pytest.raises(TruncatedImageError):
        load_image(tmp_path / "header.jpg")
    (tmp_path / "text.jpg").write_bytes(b"this is not an image at all\n" * 10)
    with pytest.raises(UnreadableImageError):
        load_image(tmp_path / "text.jpg")
    png = cv2.imencode(".png", np.zeros((50, 60), np.uint8))[1].tobytes()
    (tmp_path / "cut.png").write_bytes(png[:-20])
    with pytest.raises(TruncatedImageError):
        load_image(tmp_path / "cut.png")
    assert issubclass(TruncatedImageError, ImageLoadError) and issubclass(ImageNotFoundError, FileNotFoundError)
