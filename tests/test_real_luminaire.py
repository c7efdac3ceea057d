"""The real-luminaire image model (simulate.real_luminaire_options): what real phone photos of
striped LED luminaires look like, as an assumption to vary against our flat bright disc."""
from __future__ import annotations

import dataclasses

import numpy as np

from receiver.camera.profile import default_profile
from receiver.simulate import RenderOptions, SimLamp, real_luminaire_options, render

LAMP = [SimLamp(17, (0.0, 0.0, 2.5))]


def lamp_levels(gray, truth):
    """(hotspot DN, rim DN, background DN) of the frame's one lamp, over its ON lines."""
    e = truth["lamps"][0]["ellipse"]
    (cu, cv), (a, b) = np.round(e["centre_px"]).astype(int), e["semi_axes_px"]
    inner = gray[cv - 4:cv + 5, cu - 4:cu + 5].astype(float)
    ring_u = (cu + np.array([-1, 1]) * int(0.85 * a))
    rim = gray[cv - int(0.5 * b):cv + int(0.5 * b), ring_u].astype(float)
    on = rim.max(axis=1) > np.median(rim)              # ON lines only (the stripes)
    return float(np.percentile(inner, 95)), float(np.median(rim[on])), float(np.median(gray))


def test_real_luminaire_preset_has_dim_rims_a_hotspot_and_a_dark_background():
    gray, truth = render(LAMP, default_profile(), 3000.0, (0.0, 0.0, 0.5), seed=2,
                         options=real_luminaire_options(clutter=False))
    hot, rim, bg = lamp_levels(gray, truth)
    assert 5 <= rim <= 20 and bg <= 2
    assert 3.5 <= hot / rim <= 8


def test_hotspot_gain_one_is_the_flat_disc():
    profile = default_profile()
    flat, _ = render(LAMP, profile, 3000.0, (0.0, 0.0, 0.5), seed=2, options=RenderOptions(clutter=False))
    same, _ = render(LAMP, profile, 3000.0, (0.0, 0.0, 0.5), seed=2,
                     options=RenderOptions(clutter=False, hotspot_gain=1.0, hotspot_radius=0.1))
    assert np.array_equal(flat, same)
    hot, truth = render(LAMP, profile, 3000.0, (0.0, 0.0, 0.5), seed=2,
                        options=RenderOptions(clutter=False, hotspot_gain=3.0, lamp_level=0.2))
    h, r, _ = lamp_levels(hot, truth)
    assert 2.0 <= h / r <= 4.0


def test_preset_renders_along_columns_too():
    from receiver.readout import stripe_axis
    columns = dataclasses.replace(default_profile(), readout_axis="columns")
    for profile in (columns, default_profile()):
        gray, truth = render(LAMP, profile, 3000.0, (0.0, 0.0, 0.5), seed=2,
                             options=real_luminaire_options(clutter=False))
        u0, v0, u1, v1 = truth["lamps"][0]["outline_bbox_px"]
        assert stripe_axis(gray, (u0, v0, u1, v1), profile.row_time_s)[0] == profile.readout_axis
