"""The front end (detect_blobs, fit_lamp) on the real-luminaire cases of issue 11 that
``vlp eval luminaire`` showed failing: small rendered frames, one lamp each, outline against
the renderer's true ellipse."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from receiver.camera.profile import default_profile
from receiver.image.detect import detect_blobs, lamp_blobs
from receiver.image.ellipse import fit_lamp
from receiver.simulate import SimLamp, bulb_options, render

LAMP = [SimLamp(17, (0.0, 0.0, 2.5))]


def profile_along(axis: str):
    return dataclasses.replace(default_profile(), readout_axis=axis)


def outline_errors(gray, truth, axis: str):
    """(centre error px, largest relative semi-axis error) of the outline fitted to the
    blob nearest the frame's one lamp."""
    e = truth["lamps"][0]["ellipse"]
    c = np.asarray(e["centre_px"])
    blobs = lamp_blobs(detect_blobs(gray, readout_axis=axis))
    blob = min(blobs, key=lambda b: np.hypot(*(np.asarray(b.centre_px) - c)))
    fit = fit_lamp(gray, blob, readout_axis=axis)
    true_axes = np.sort(np.asarray(e["semi_axes_px"]))
    return (float(np.hypot(*(fit.centre_px - c))),
            float(np.max(np.abs(np.sort(fit.semi_axes_px) - true_axes) / true_axes)))


@pytest.mark.parametrize("axis", ["rows", "columns"])
@pytest.mark.parametrize("core_level, core_radius", [(1.8, 0.27), (1.3, 0.2)])
def test_outline_of_a_luminaire_with_a_saturated_core_is_its_rim(axis, core_level, core_radius):
    """A saturated LED core (1.3-1.8x full scale, a fifth to a quarter of the radius, 10-20x
    the 12 DN rim) stays lit on lines whose rim is OFF.  The first edge guess took 5 % of the
    centre's level as "back near the background", which is the rim's own level: the fit failed
    ("need at least 6 edge points") or landed on the core.  Now each line is searched at its rim
    level and lines whose lit chord is the core alone are skipped.  Measured (seeds 1-3, ~170 px
    across): centre error <= 0.05 px, semi-axes <= 0.2 %."""
    for seed in (1, 2, 3):
        gray, truth = render(LAMP, profile_along(axis), 2000.0, (0.0, 0.0, 0.5), seed=seed,
                             options=bulb_options(clutter=False, core_level=core_level,
                                                  core_radius=core_radius))
        centre_err, axes_err = outline_errors(gray, truth, axis)
        assert centre_err < 0.1 and axes_err < 0.004, (seed, centre_err, axes_err)


# IDs whose frames hold long runs of alternating chips (the hotspot case failed on them)
HOTSPOT_IDS = (80, 119, 163, 241)


@pytest.fixture(scope="module")
def one_lamp_db(tmp_path_factory):
    from receiver.lampdb import Lamp, LampDB
    path = tmp_path_factory.mktemp("front_end") / "lamps.db"
    with LampDB(path) as d:
        for lamp_id in (LAMP[0].lamp_id,) + HOTSPOT_IDS:
            d.add(Lamp(lamp_id, (0.0, 0.0, 2.5 + lamp_id), 0.0875))
    return str(path)


@pytest.mark.parametrize("axis", ["rows", "columns"])
def test_id_of_a_luminaire_with_a_saturated_core(one_lamp_db, axis):
    """The core adds a clipped level to the lines it crosses, the same on ON and OFF lines,
    which buried the rim's stripes in each line's mean ("no_stripes"); the row profile now
    leaves the core out (its saturated pixels closed across the lines where an OFF stretch
    left it just below clipping, and widened by its blooming edge)."""
    from receiver.locate import locate
    profile = profile_along(axis)
    ids = []
    for seed in (1, 2, 3):
        gray, _ = render(LAMP, profile, 2000.0, (0.0, 0.0, 0.5), seed=seed,
                         options=bulb_options(clutter=False, core_level=1.8, core_radius=0.27))
        fix = locate(gray, one_lamp_db, profile, focal_px=2000.0)
        ids += [r.id for r in fix.lamps if r.fit is not None]
    assert ids == [17, 17, 17]


@pytest.mark.parametrize("axis", ["rows", "columns"])
def test_id_of_a_luminaire_with_an_8x_hotspot(one_lamp_db, axis):
    """A hotspot 8x the rim (not clipped: rims of 5-20 DN) makes the ON lines through the
    centre 3-6x brighter than the others.  Dividing the stripes' upper envelope out did not
    flatten it where a frame has no long ON run ("no_stripes", "residual_too_high"); the row
    profile now measures such a lamp's lines outside 0.7 of its radius, where the hotspot is
    under 1.5x the rim."""
    from receiver.locate import locate
    from receiver.simulate import real_luminaire_options
    profile = profile_along(axis)
    ids = []
    for seed, lamp_id in enumerate(HOTSPOT_IDS):
        gray, _ = render([SimLamp(lamp_id, LAMP[0].centre_m)], profile, 2000.0, (0.0, 0.0, 1.6), seed=seed,
                         options=real_luminaire_options(clutter=False, hotspot_gain=8.0))
        fix = locate(gray, one_lamp_db, profile, focal_px=2000.0)
        ids += [r.id for r in fix.lamps if r.fit is not None]
    assert ids == list(HOTSPOT_IDS)


@pytest.mark.parametrize("axis", ["rows", "columns"])
@pytest.mark.parametrize("diameter_px, hotspot", [(24.0, 1.0), (32.0, 6.0), (40.0, 4.0)])
def test_small_discs_are_found_and_outlined_at_their_rim(axis, diameter_px, hotspot):
    """Discs 20-40 px across: detect_blobs called them "too_small" (radius under 20 px), and
    their 8 px search box left no room for the background samples 4..16 px outside the edge;
    a hotspot then pulled the outline in (the plateau was sampled 3..9 px inside, i.e. at the
    centre).  Measured (seeds 1-2): semi-axes within ~5 %, centre within ~0.5 px."""
    from receiver.simulate import real_luminaire_options
    distance = 2000.0 * 0.175 / diameter_px
    for seed in (1, 2):
        gray, truth = render(LAMP, profile_along(axis), 2000.0, (0.0, 0.0, 2.5 - distance), seed=seed,
                             options=real_luminaire_options(clutter=False, hotspot_gain=hotspot))
        centre_err, axes_err = outline_errors(gray, truth, axis)
        assert centre_err < 1.0 and axes_err < 0.1, (seed, centre_err, axes_err)


def fitted_or_refused(gray, truth, axis: str):
    """(fitted semi-axes over the true ones (sorted), None) for the outline of the frame's one
    lamp, or (None, the FitError's message) if fit_lamp refused it; (None, None): no blob."""
    from receiver.image.ellipse import FitError
    e = truth["lamps"][0]["ellipse"]
    c = np.asarray(e["centre_px"])
    blobs = lamp_blobs(detect_blobs(gray, readout_axis=axis))
    if not blobs:
        return None, None
    blob = min(blobs, key=lambda b: np.hypot(*(np.asarray(b.centre_px) - c)))
    try:
        fit = fit_lamp(gray, blob, readout_axis=axis)
    except FitError as err:
        return None, str(err)
    return np.sort(fit.semi_axes_px) / np.sort(np.asarray(e["semi_axes_px"])), None


@pytest.mark.parametrize("axis", ["rows", "columns"])
def test_a_40_px_ring_lamp_is_never_outlined_on_its_ring(axis):
    """A 40 px luminaire with a bright annulus at 0.69 of its radius (3.3x the diffuser): the
    rim level was sampled 3..6 px inside the edge, i.e. on the annulus, the half-level put the
    outline on the annulus' outer flank and each pass moved it farther in: semi-axes 0.70-0.80
    of the truth, never flagged (issue 11, luminaire eval job 268).  Now the edge is the
    outermost place that reaches half of its own level 3..5 px further in, and an outline that
    still ends well inside the lines' light is refused with a reason.  Measured (seeds 1-3):
    refused ("... not the rim") on every frame; an outline, where given, must be the rim."""
    from receiver.simulate import ring_luminaire_options
    distance = 2000.0 * 0.175 / 40.0
    for seed in (1, 2, 3):
        gray, truth = render(LAMP, profile_along(axis), 2000.0, (0.0, 0.0, 2.5 - distance), seed=seed,
                             options=ring_luminaire_options(clutter=False, ring_leds=0, ring_gain=3.3,
                                                            ring_radius=0.69))
        ratios, refused = fitted_or_refused(gray, truth, axis)
        if ratios is not None:
            assert np.all(np.abs(ratios - 1) < 0.1), (seed, ratios)
        else:
            assert refused is not None and "not the rim" in refused, (seed, refused)


@pytest.mark.parametrize("axis", ["rows", "columns"])
def test_small_bulbs_are_outlined_at_their_glass_never_at_their_core(axis):
    """Bulbs 30-40 px across (a saturated core of 0.2-0.3 radii inside a 5-15 DN striped glass):
    one line whose first-pass chord ended at the core set the "lit" level of all lines to the
    core's, so the glass lines looked dark and the fit failed ("need at least 6 edge points",
    59 of 80 bulbs in the luminaire eval) or outlined the core.  The brightest lines now count
    at most twice the upper quartile, and a chord that ends at a core (under 0.7 of the blob's)
    is not lit.  Measured (seeds 1-3): all found bulbs outlined (5 along rows, 6 along columns),
    within 4.3 % of the glass; before, none."""
    from receiver.simulate import bulb_options
    outlined = 0
    for diameter_px, core in ((40.0, {}), (30.0, {"core_level": 1.6, "core_radius": 0.2})):
        distance = 2000.0 * 0.175 / diameter_px
        for seed in (1, 2, 3):
            gray, truth = render(LAMP, profile_along(axis), 2000.0, (0.0, 0.0, 2.5 - distance), seed=seed,
                                 options=bulb_options(clutter=False, **core))
            ratios, _ = fitted_or_refused(gray, truth, axis)
            if ratios is not None:
                assert np.all(np.abs(ratios - 1) < 0.06), (diameter_px, seed, ratios)
                outlined += 1
    assert outlined >= 5, outlined


@pytest.mark.parametrize("axis", ["rows", "columns"])
def test_small_hotspot_disc_gives_its_rim_or_no_outline(axis):
    """A 22 px disc with an 8x hotspot lit on a few lines through its centre: the outline came
    out on the hotspot (semi-axes 0.7 of the truth, eval jobs 90, 181).  Now it is its rim or
    refused; measured (seeds 1-3): refused or not found on every frame."""
    from receiver.simulate import real_luminaire_options
    distance = 2000.0 * 0.175 / 22.0
    for seed in (1, 2, 3):
        gray, truth = render(LAMP, profile_along(axis), 2000.0, (0.0, 0.0, 2.5 - distance), seed=seed,
                             options=real_luminaire_options(clutter=False, hotspot_gain=8.0))
        ratios, _ = fitted_or_refused(gray, truth, axis)
        assert ratios is None or np.min(ratios) > 0.9, (seed, ratios)


def test_a_120_px_disc_with_an_8x_hotspot_is_outlined_within_0_3_percent():
    """A 120 px disc with an 8x hotspot: its rim level was taken 3..9 px inside the edge and
    extrapolated to the edge with a slope the hotspot steepens, which put the outline outward
    by up to 0.4 % (0.2 % on average).  Now the level is taken 3..5 px inside each candidate
    position: measured (seeds 1-4, both axes) at most 0.28 %, +0.16 % on average (was 0.40 %,
    +0.21 %)."""
    from receiver.simulate import real_luminaire_options
    distance = 2000.0 * 0.175 / 120.0
    errors = []
    for axis in ("rows", "columns"):
        for seed in (1, 2, 3, 4):
            gray, truth = render(LAMP, profile_along(axis), 2000.0, (0.0, 0.0, 2.5 - distance), seed=seed,
                                 options=real_luminaire_options(clutter=False, hotspot_gain=8.0))
            ratios, refused = fitted_or_refused(gray, truth, axis)
            assert ratios is not None, (axis, seed, refused)
            errors.append(ratios - 1)
    errors = np.array(errors)
    assert np.max(np.abs(errors)) < 0.003 and abs(float(np.mean(errors))) < 0.0018, errors


@pytest.mark.parametrize("axis", ["rows", "columns"])
def test_small_bright_lamps_are_not_refused_as_inside_their_light(axis):
    """The refusal of an outline that ends inside its lines' light (a hotspot's, a ring's) must
    allow for how far outside the rim the first pass's guesses land: 5 % of a bright lamp's
    level lies 1.6 px out in the blur (2.4-2.7 px to the guesses, measured on the default
    preset at 16-40 px), against 0.5 px at a dim rim's 30 %.  A fixed 2 px allowance refused
    these lamps; every one is outlined within 5 %."""
    from receiver.simulate import RenderOptions
    for diameter_px in (16.0, 24.0, 40.0):
        distance = 2000.0 * 0.175 / diameter_px
        for seed in (1, 2):
            gray, truth = render(LAMP, profile_along(axis), 2000.0, (0.0, 0.0, 2.5 - distance), seed=seed,
                                 options=RenderOptions())
            ratios, refused = fitted_or_refused(gray, truth, axis)
            assert ratios is not None and np.all(np.abs(ratios - 1) < 0.05), (diameter_px, seed, ratios, refused)


def test_ring_luminaires_with_led_spots_at_the_rim_are_refitted_or_flagged_rough():
    """Ring luminaires whose LED spots sit 0.80-0.85 radii in (luminaire eval, seed 0): the
    level 3..5 px inside the rim is on the spots' flanks on many lines, and the outlines came
    out 1.1 % (job 276, 139 px) and 6.7 % (job 298, 89 px) small with no flag.  Their edge
    points lie off the outline by several times their noise (roughness 4.5-4.9): fitted again
    with the rim's level 2..3 px in, both are within 0.5 % and smooth.  Job 316 (75 px, 16 spots)
    stays rough and is flagged, so that a pose does not use it."""
    from receiver.eval import luminaire as L
    from receiver.image.ellipse import MAX_ROUGHNESS, ROUGH_FLAG
    jobs = L.make_jobs(0, False)
    for index, refitted in ((276, True), (298, True), (316, False)):
        job = jobs[index]
        profile = L.profile_for(job["axis"], job.get("large", False))
        gray, truth, fix = L._located(job, profile, True)
        lamp = next(t for t in truth["lamps"] if "ellipse" in t)
        e = lamp["ellipse"]
        rep = L._near(np.asarray(e["centre_px"]), 0.5 * min(e["semi_axes_px"]) + 5, fix.lamps)[0]
        rec = L.lamp_record(lamp, fix, profile, gray)
        if refitted:
            assert rec["axes_rel_err"] < 0.005 and rep.fit.roughness < MAX_ROUGHNESS, (index, rec["axes_rel_err"])
            assert ROUGH_FLAG not in rep.fit.flags and rep.fit.refits == ("near_rim",)
        else:
            assert ROUGH_FLAG in rep.fit.flags and rep.fit.roughness > MAX_ROUGHNESS, index
            assert rep.to_json()["ellipse"]["roughness"] > MAX_ROUGHNESS


@pytest.mark.parametrize("axis", ["rows", "columns"])
def test_outlines_nudged_by_led_spots_at_the_rim_stay_within_1_percent(axis):
    """8 LED spots at 0.85 radii of a 140 px ring luminaire.  Along rows, without the near_rim
    refit the outlines came out 1.7-2.1 % small at roughness 2.5-2.8, under the flag; fitted
    again with the rim's level 2..3 px in they were within 0.7 % at 1.0-1.2.  The spots also
    lift their lines' interior level 2-3x, and the lit test dropped the ON lines between them
    (33 of 128 lit), leaving the caps without points: 0.4-2.2 % small (along columns) and up to
    1.45 % (rows), unflagged.  Judged by the lower of their interior and body levels
    (edges.c, SPOT_BODY_RATIO), the 12 frames (seeds 1-6) are within 0.83 % (measured)."""
    from receiver.image.ellipse import REFIT_ROUGHNESS
    from receiver.simulate import ring_luminaire_options
    for seed in range(1, 7):
        gray, truth = render(LAMP, profile_along(axis), 2000.0, (0.0, 0.0, 0.0), seed=seed,
                             options=ring_luminaire_options(clutter=False, ring_leds=8, ring_gain=3.0,
                                                            ring_radius=0.85))
        e = truth["lamps"][0]["ellipse"]
        blobs = lamp_blobs(detect_blobs(gray, readout_axis=axis))
        blob = min(blobs, key=lambda b: np.hypot(*(np.asarray(b.centre_px) - e["centre_px"])))
        fit = fit_lamp(gray, blob, readout_axis=axis)
        true_axes = np.sort(np.asarray(e["semi_axes_px"]))
        err = float(np.max(np.abs(np.sort(fit.semi_axes_px) - true_axes) / true_axes))
        assert err < 0.01 and fit.roughness < REFIT_ROUGHNESS, (seed, err, fit.roughness)


@pytest.mark.parametrize("axis", ["rows", "columns"])
def test_an_led_annulus_just_inside_the_rim_does_not_pull_the_outline_in(axis):
    """A continuous LED annulus at 0.82-0.85 radii (2.2-2.8x the diffuser's level): the rim's
    step runs on into the annulus' flank, and the half-level of the level a few px further in
    lay up that ramp.  At 60-100 px the outlines came out 5-11 % small with smooth edges and
    nothing lit outside them, or were refused as ending inside their light.  Fitted again with
    the edge level capped at the lamp's body level (ellipse.BODY_CAP of it), each is within
    1.5 % (measured, seeds 1 and 2: 1.1 % at 100 px, 1.4 % at 60 px)."""
    from receiver.simulate import ring_luminaire_options
    for diameter_px, radius, gain in ((100.0, 0.82, 2.8), (100.0, 0.85, 2.2), (60.0, 0.82, 2.8)):
        distance = 2000.0 * 0.175 / diameter_px
        gray, truth = render(LAMP, profile_along(axis), 2000.0, (0.0, 0.0, 2.5 - distance), seed=2,
                             options=ring_luminaire_options(clutter=False, ring_leds=0, ring_gain=gain,
                                                            ring_radius=radius))
        ratios, refused = fitted_or_refused(gray, truth, axis)
        assert ratios is not None, (diameter_px, radius, refused)
        assert np.all(np.abs(ratios - 1) < 0.015), (diameter_px, radius, ratios)


def test_the_luminaire_eval_s_annulus_lamps_at_the_rim_are_outlined_at_the_rim():
    """The luminaire eval's (seed 0) annulus lamps at 0.82-0.85 radii: job 306 (98 px) came out
    9.2 % small and job 279 (51 px) 6.2 %, both smooth and unflagged; job 288 (104 px) was
    refused as ending 8.8 px inside its light.  With the body-capped refit each is within 1 %
    (measured 0.48, 0.96, 0.21 %), and its JSON says how it was fitted.  Job 288's cap plateau,
    sampled by the stretch, lay too shallow near its caps (0.58 %); sampled at its true depth
    (edges.c, TRUE_DEPTH_MIN_RADIUS) it is within 0.3 %."""
    from receiver.eval import luminaire as L
    jobs = L.make_jobs(0, False)
    for index, tolerance in ((306, 0.01), (279, 0.01), (288, 0.003)):
        job = jobs[index]
        profile = L.profile_for(job["axis"], job.get("large", False))
        gray, truth, fix = L._located(job, profile, True)
        lamp = next(t for t in truth["lamps"] if "ellipse" in t)
        rec = L.lamp_record(lamp, fix, profile, gray)
        assert rec["axes_rel_err"] is not None and rec["axes_rel_err"] < tolerance, (index, rec)
        e = lamp["ellipse"]
        rep = L._near(np.asarray(e["centre_px"]), 0.5 * min(e["semi_axes_px"]) + 5, fix.lamps)[0]
        assert rep.fit.refits == ("body_cap",) and rep.to_json()["ellipse"]["refits"] == ["body_cap"], index


def test_a_bulb_s_glow_curving_up_to_its_core_does_not_inflate_the_outline():
    """Small bulbs (40-48 px) whose saturated core lights a striped glow: the level rises ever
    faster away from the rim, and the rim slope over 3..15 px (edges.edge_crossings' k) read
    that rise, put the half-level too low and the outlines 1.0-2.7 % off.  Taken over 3..9 px
    where the lamp's level curves so, they are within 1 % (measured 0.6-0.9 %)."""
    from receiver.simulate import bulb_options
    for axis, diameter_px, core_radius, seeds in (("rows", 48.0, 0.34, (1, 2, 3)), ("columns", 40.0, 0.3, (2, 3))):
        distance = 2000.0 * 0.175 / diameter_px
        for seed in seeds:
            gray, truth = render(LAMP, profile_along(axis), 2000.0, (0.0, 0.0, 2.5 - distance), seed=seed,
                                 options=bulb_options(clutter=False, core_level=1.8, core_radius=core_radius))
            ratios, refused = fitted_or_refused(gray, truth, axis)
            assert ratios is not None, (axis, seed, refused)
            assert np.all(np.abs(ratios - 1) < 0.01), (axis, diameter_px, seed, ratios)


@pytest.mark.parametrize("axis", ["rows", "columns"])
def test_a_hotspot_s_gentle_curve_toward_the_rim_does_not_inflate_the_outline(axis):
    """8x hotspots on 80 and 120 px discs, rendered noise-free at 3x the preset's brightness so
    that only the edge model's bias is left: a line fitted to the level 3..15 px in (edges.c's
    k) overstates its slope at the rim, where the hotspot still curves the level up, and the
    outlines came out 0.15-0.36 % large.  Taken to the rim along the parabola fitted there
    (a lamp whose body is over 1.8x its rim: edges.edge_crossings' ``curved``), they are
    within 0.06 % at 120 px and 0.16 % at 80 px (measured; asserted: the largest error under
    0.08 % at 120 px, the two seeds' mean under 0.13 % at 80 px)."""
    from receiver.simulate import real_luminaire_options
    options = real_luminaire_options(clutter=False, hotspot_gain=8.0, lamp_level=0.15, full_well_e=1e12,
                                     read_noise_e=0.0)
    for diameter_px, tolerance in ((80.0, 0.0013), (120.0, 0.0008)):
        distance = 2000.0 * 0.175 / diameter_px
        errors = []
        for seed in (1, 2):
            gray, truth = render(LAMP, profile_along(axis), 2000.0, (0.0, 0.0, 2.5 - distance), seed=seed,
                                 options=options)
            ratios, refused = fitted_or_refused(gray, truth, axis)
            assert ratios is not None, (diameter_px, seed, refused)
            errors.append(np.max(np.abs(ratios - 1)))
        assert (np.mean(errors) if diameter_px < 100 else np.max(errors)) < tolerance, (diameter_px, errors)
