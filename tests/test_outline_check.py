"""The outline self-check (receiver.image.outline_check): an outline with lit or striped pixels
just outside it is not the lamp (a luminaire's hotspot, a bulb's saturated core), is flagged,
and is not used for the pose; real lamps' outlines pass."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from receiver.camera.profile import default_profile
from receiver.geometry.conic import ellipse_to_conic
from receiver.image.annotate import _lamp_label, draw
from receiver.image.ellipse import ROUGH_FLAG
from receiver.image.measure import measure_lamps
from receiver.image.outline_check import FLAG, check_outline, frame_background, ring_scales
from receiver.simulate import RenderOptions, SimLamp, real_luminaire_options, render

from test_real_luminaire import PAIR, pair_db  # noqa: F401 (lamps 17, 42; their database)

AXES = ["rows", "columns"]


def frame(axis, options, lamps=PAIR, position=(0.3, 0.0, 0.5), seed=2):
    profile = dataclasses.replace(default_profile(), readout_axis=axis)
    gray, truth = render(lamps, profile, 3000.0, position, seed=seed, options=options)
    return profile, gray, truth


def scaled_outline(lamp_truth, scale):
    """The true outline of a rendered lamp, shrunk about its centre by ``scale``."""
    e = lamp_truth["ellipse"]
    return ellipse_to_conic(e["centre_px"], scale * np.array(e["semi_axes_px"]), e["angle_rad"])


@pytest.mark.parametrize("axis", AXES)
@pytest.mark.parametrize("options", [RenderOptions(), real_luminaire_options(hotspot_gain=1.0),
                                     real_luminaire_options(), real_luminaire_options(hotspot_gain=8.0),
                                     RenderOptions(lamp_level=2.0)],
                         ids=["default", "luminaire-flat", "luminaire-5x", "luminaire-8x", "overexposed"])
def test_real_lamps_pass(axis, options):
    profile, gray, _ = frame(axis, options)
    measured = measure_lamps(gray, profile, include_partial=True)
    assert len(measured) >= 2
    for m in measured:
        # an overexposed lamp's clipped plateau has no noise: its outline is saturated, not rough
        assert FLAG not in m.fit.flags and ROUGH_FLAG not in m.fit.flags
        if "partial" in m.fit.flags:              # cut by the border: the lamp lies beyond its arc
            assert m.check is None
            continue
        assert m.check.ok, m.check.reason
        # the outside is the background: a share of the lamp's level far below the limit
        assert m.check.lit_share < 0.05 and m.check.lines > 50


@pytest.mark.parametrize("axis", AXES)
@pytest.mark.parametrize("gain", [5.0, 8.0])
def test_an_outline_on_the_hotspot_is_flagged(axis, gain):
    """The hotspot's own ellipse: the luminaire's dimmer striped disc lies all around it."""
    profile, gray, truth = frame(axis, real_luminaire_options(hotspot_gain=gain))
    for lt in truth["lamps"]:
        assert check_outline(gray, scaled_outline(lt, 1.0), readout_axis=axis).ok
        for scale in (0.3, 0.5, 0.7):
            chk = check_outline(gray, scaled_outline(lt, scale), readout_axis=axis)
            assert not chk.ok and chk.lit_share > 0.5
            assert chk.reason.startswith("lit pixels outside the outline")


@pytest.mark.parametrize("axis", AXES)
def test_a_fit_forced_onto_the_hotspot_is_flagged(axis):
    """Fit on a copy of the frame where only the hotspot is left (the rest of the disc set
    to the background), check on the real frame: the fit is the hotspot's, and flagged."""
    profile, gray, truth = frame(axis, real_luminaire_options(clutter=False))
    e = truth["lamps"][0]["ellipse"]
    h, w = gray.shape
    v, u = np.mgrid[0:h, 0:w]
    r = np.hypot(u - e["centre_px"][0], v - e["centre_px"][1]) / np.mean(e["semi_axes_px"])
    hotspot = np.where(r < 0.45, gray, np.uint8(np.median(gray)))
    (m,) = [m for m in measure_lamps(hotspot, profile, check=False) if m.fit is not None]
    assert np.max(m.fit.semi_axes_px) < 0.5 * np.min(e["semi_axes_px"])      # the hotspot, not the rim
    chk = check_outline(gray, m.fit.conic_image, readout_axis=axis)
    assert not chk.ok and "not the lamp's rim" in chk.reason


def bulb_frame(axis):
    """Two small bulbs (30 px radius) with a saturated core (40x the glass, clipped) inside a
    dim striped glass."""
    bulbs = [SimLamp(17, (0.0, 0.0, 2.5), 0.02), SimLamp(42, (0.3, 0.0, 2.5), 0.02)]
    return frame(axis, RenderOptions(lamp_level=0.1, hotspot_gain=40.0, hotspot_radius=0.3, clutter=False),
                 lamps=bulbs, position=(0.1, 0.0, 0.5), seed=3)


@pytest.mark.parametrize("axis", AXES)
def test_a_saturated_core_in_a_striped_glow_is_flagged(axis):
    profile, gray, truth = bulb_frame(axis)
    for lt in truth["lamps"]:
        cu, cv = np.round(lt["ellipse"]["centre_px"]).astype(int)
        assert gray[cv - 8:cv + 9, cu - 8:cu + 9].max() == 255          # the core clips on its ON lines
        assert check_outline(gray, scaled_outline(lt, 1.0), readout_axis=axis).ok
        for scale in (0.25, 0.35, 0.5):
            chk = check_outline(gray, scaled_outline(lt, scale), readout_axis=axis)
            assert not chk.ok, (scale, chk)


def test_a_clipped_inside_is_held_to_a_lower_share():
    """Inside clipped at 255, a glass at ~5 % of full scale outside: flagged only because the
    inside is clipped (its true level is unknown)."""
    gray = np.full((400, 400), 2, np.uint8)
    v, u = np.mgrid[0:400, 0:400]
    r = np.hypot(u - 200.0, v - 200.0)
    stripes = (v // 5) % 2 == 0
    gray[(r < 120) & stripes] = 14                                     # the striped glass
    gray[(r < 40) & stripes] = 255                                     # the clipped core
    q = ellipse_to_conic((200.0, 200.0), (40.0, 40.0), 0.0)
    assert not check_outline(gray, q).ok
    assert check_outline(gray, -q) == check_outline(gray, q)           # either sign of the conic
    dim = np.where(gray == 255, np.uint8(240), gray)                   # same shape, not clipped
    chk = check_outline(dim, q)
    assert chk.ok and 0.03 < chk.lit_share < 0.15
    assert not check_outline(dim, q, clipped=True).ok


def test_ring_geometry_and_frame_background():
    near, far = ring_scales(100.0)
    assert near == pytest.approx(1.03) and far == pytest.approx(1.15)
    near, far = ring_scales(10.0)                                      # a small bulb: 3 px gap, 3 px wide
    assert near == pytest.approx(1.3) and far == pytest.approx(1.6)
    gray = np.full((600, 800), 9, np.uint8)
    gray[100:300, 100:400] = 200                                       # a lamp: a sixth of the frame
    assert frame_background(gray) == 9


def test_partial_and_non_contiguous_frames():
    """A lamp near the border reads the border pixels for samples beyond the frame; a view of
    a frame (not C-contiguous) gives the same answer as a copy."""
    profile, gray, truth = frame("rows", real_luminaire_options(clutter=False))
    q = scaled_outline(truth["lamps"][0], 0.5)
    wide = np.zeros((gray.shape[0], 2 * gray.shape[1]), np.uint8)
    wide[:, ::2] = gray
    view = wide[:, ::2]
    assert not view.flags.c_contiguous
    a, b = check_outline(gray, q), check_outline(view, q)
    assert a == b and not a.ok


# -- locate: a flagged lamp is reported and not used ------------------------------------------

def test_locate_leaves_out_a_lamp_whose_outline_is_its_hotspot(pair_db, monkeypatch):
    """Lamp 42's outline is forced onto its hotspot (fitted on the hotspot alone): it still
    decodes, is flagged in its report, not used, and the frame says why it has no fix."""
    import receiver.locate as loc
    profile, gray, truth = frame("rows", real_luminaire_options(clutter=False))
    ok = loc.locate(gray, pair_db, profile, focal_px=3000.0)
    assert ok.status == "ok" and all(r.outline.ok for r in ok.lamps)
    assert all(d["outline_check"]["ok"] and d["outline_check"]["reason"] is None for d in ok.to_json()["lamps"])
    e = truth["lamps"][1]["ellipse"]
    h, w = gray.shape
    v, u = np.mgrid[0:h, 0:w]
    # 0.7 disc radii: enough lines (> one frame period) to decode
    inside = np.hypot(u - e["centre_px"][0], v - e["centre_px"][1]) < 0.7 * np.mean(e["semi_axes_px"])
    real_fit = loc.fit_lamp

    def fit_on_hotspot(image, blob, **kw):
        if np.hypot(*(np.array(blob.centre_px) - e["centre_px"])) < 20:
            image = np.where(inside, image, np.uint8(1))
        return real_fit(image, blob, **kw)

    monkeypatch.setattr(loc, "fit_lamp", fit_on_hotspot)
    fix = loc.locate(gray, pair_db, profile, focal_px=3000.0, keep_image=True)
    assert fix.status == loc.STATUS_OUTLINE and "1 lamp outline(s) not used: ID 42 (lit or striped" in fix.message
    assert "a fix needs two" in fix.message and not np.isfinite(fix.position_m).any()
    bad = next(r for r in fix.lamps if r.id == 42)
    good = next(r for r in fix.lamps if r.id == 17)
    assert bad.note == FLAG and not bad.used and good.used is False and good.outline.ok
    j = next(d for d in fix.to_json()["lamps"] if d["id"] == 42)
    assert FLAG in j["flags"] and j["outline_check"]["ok"] is False and "lit pixels" in j["outline_check"]["reason"]
    assert "outline not the lamp" in _lamp_label(bad)[0]
    assert draw(fix.gray, fix).shape == (*gray.shape, 3)


def test_locate_leaves_out_a_lamp_whose_outline_is_rough(pair_db, monkeypatch):
    """An outline flagged rough (its edge points farther off it than their noise: LED light at
    the rim) is reported with its note and roughness, is not used, and the frame says why."""
    import receiver.locate as loc
    profile, gray, truth = frame("rows", real_luminaire_options(clutter=False))
    e = truth["lamps"][1]["ellipse"]
    real_fit = loc.fit_lamp

    def rough_fit(image, blob, **kw):
        fit = real_fit(image, blob, **kw)
        if np.hypot(*(np.array(blob.centre_px) - e["centre_px"])) < 20:
            fit = dataclasses.replace(fit, flags=fit.flags | {ROUGH_FLAG}, roughness=4.2)
        return fit

    monkeypatch.setattr(loc, "fit_lamp", rough_fit)
    fix = loc.locate(gray, pair_db, profile, focal_px=3000.0, keep_image=True)
    assert fix.status == loc.STATUS_OUTLINE and "ID 42 (edge points farther off it than their noise" in fix.message
    bad = next(r for r in fix.lamps if r.id == 42)
    assert bad.note == ROUGH_FLAG and not bad.used and bad.outline.ok
    j = next(d for d in fix.to_json()["lamps"] if d["id"] == 42)
    assert ROUGH_FLAG in j["flags"] and j["ellipse"]["roughness"] == 4.2
    assert "outline rough" in _lamp_label(bad)[0]


@pytest.mark.parametrize("axis", AXES)
def test_no_bulb_core_outline_is_used_for_a_pose(pair_db, axis):
    """simulate.bulb_options: a clipped core inside a dim striped glass.  Whatever the outline
    fit finds, an outline much smaller than the bulb (its core) is flagged, never used; the
    bulb's own outline passes, glow (8 % glare at 4 px) and all.  Bulbs 31 and 54 px in radius."""
    from receiver.locate import locate
    from receiver.simulate import bulb_options
    bulbs = [SimLamp(17, (0.0, 0.0, 2.5), 0.0125), SimLamp(42, (0.6, 0.0, 2.5), 0.0125)]
    for position in [(0.3, 0.1, 1.3), (0.3, 0.0, 1.8)]:
        profile, gray, truth = frame(axis, bulb_options(clutter=False), lamps=bulbs, position=position)
        fix = locate(gray, pair_db, profile, focal_px=3000.0)
        for lt in truth["lamps"]:
            c, ax = np.array(lt["ellipse"]["centre_px"]), np.array(lt["ellipse"]["semi_axes_px"])
            (rep,) = [r for r in fix.lamps if np.linalg.norm(np.array(r.blob.centre_px) - c) < ax.min()]
            if rep.fit is None:                   # no outline at all: nothing to check, nothing used
                assert not rep.used and rep.outline is None
                continue
            assert "partial" not in rep.fit.flags
            size = np.max(rep.fit.semi_axes_px) / ax.min()
            if size < 0.8:                        # the core
                assert FLAG in rep.fit.flags and not rep.outline.ok and not rep.used
            elif abs(size - 1) < 0.03:            # the bulb
                assert rep.outline.ok, rep.outline.reason
        if not fix.ok:
            assert fix.status in ("outline_not_lamp", "decode_failed", "one_lamp_only", "no_lamps_found")
