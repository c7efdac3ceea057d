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


# -- the receiver on it ----------------------------------------------------------------------

import pytest

from receiver.lampdb import Lamp, LampDB
from receiver.locate import locate

PAIR = [SimLamp(17, (0.0, 0.0, 2.5)), SimLamp(42, (0.6, 0.0, 2.5))]


@pytest.fixture(scope="module")
def pair_db(tmp_path_factory):
    path = tmp_path_factory.mktemp("rl") / "lamps.db"
    with LampDB(path) as d:
        for lamp in PAIR:
            d.add(Lamp(lamp.lamp_id, lamp.centre_m, 0.0875))
    return str(path)


@pytest.mark.parametrize("axis", ["rows", "columns"])
@pytest.mark.parametrize("hotspot", [1.0, 5.0, 8.0])
def test_outline_ids_and_fix_on_dim_luminaires_with_a_hotspot(pair_db, axis, hotspot):
    """Rims 5-20 DN, a centre up to 8x brighter: the outline is the rim, not the hotspot (it
    was the hotspot, 40 % small, before detection and the first edge guess stopped taking
    half the centre level), and the IDs decode once the shading is divided out.  Measured
    over 24 frames: centre error median 0.02-0.03 px, p95 0.05 px; semi-axes 0.02 %, max 0.05 %."""
    profile = dataclasses.replace(default_profile(), readout_axis=axis)
    rng = np.random.default_rng(int(hotspot * 10) + (axis == "columns"))
    centre_err, axes_err, fixes = [], [], 0
    for seed in range(3):
        pos = (rng.uniform(-0.2, 0.8), rng.uniform(-0.3, 0.3), rng.uniform(0.4, 0.9))
        gray, truth = render(PAIR, profile, 3000.0, pos, pitch=np.radians(rng.uniform(-10, 10)), seed=seed,
                             options=real_luminaire_options(hotspot_gain=hotspot))
        fix = locate(gray, pair_db, profile, focal_px=3000.0)
        fixes += fix.ok
        for lt in truth["lamps"]:
            c, ax = np.array(lt["ellipse"]["centre_px"]), np.array(lt["ellipse"]["semi_axes_px"])
            rep, = [r for r in fix.lamps if np.linalg.norm(np.array(r.blob.centre_px) - c) < 0.5 * ax.min()]
            assert rep.id == lt["id"]
            centre_err.append(np.linalg.norm(rep.fit.centre_px - c))
            axes_err.append(np.max(np.abs(np.sort(rep.fit.semi_axes_px) - np.sort(ax)) / ax))
    assert fixes == 3
    assert np.median(centre_err) <= 0.1 and np.max(centre_err) <= 0.3
    assert np.max(axes_err) <= 0.002


def test_shading_is_divided_out_only_where_the_lamp_is_shaded():
    from receiver.signal.shading import flatten_shading
    n = 300
    chips = (np.arange(n) // 4) % 7 < 4                    # stripes of a few lines
    flat = np.where(chips, 40.0, 1.0)
    w = np.full(n, 100.0)
    y, ww, ratio = flatten_shading(flat, w, 11e-6, 83e-6)
    assert ratio < 1.3 and np.array_equal(y, flat) and np.array_equal(ww, w)
    shade = 1 + 4 * np.exp(-0.5 * ((np.arange(n) - n / 2) / 60) ** 2)   # a hotspot 5x the rim
    y, ww, ratio = flatten_shading(flat * shade, w, 11e-6, 83e-6)
    assert ratio > 3
    on = chips[40:-40]
    raw = (flat * shade)[40:-40][on]
    # ON lines level again: within +-9 % (measured) where they spanned a factor of 4
    assert raw.max() > 2.5 * raw.min()
    assert np.ptp(y[40:-40][on]) < 0.25 * np.median(y[40:-40][on])


@pytest.mark.parametrize("axis", ["rows", "columns"])
def test_camera_init_reads_the_readout_axis_off_the_stripes(tmp_path, capsys, axis):
    """A portrait phone stores its raster turned: the stripes run along the columns, and a
    profile that said rows found no lamp at all."""
    import json
    from receiver.cli import main as cli_main
    from receiver.simulate import simulate_to_files
    profile = dataclasses.replace(default_profile(), readout_axis=axis)
    photo = tmp_path / "photo.jpg"
    simulate_to_files(photo, PAIR, profile, 3000.0, (0.3, 0.0, 0.6), pitch=np.radians(8), seed=4,
                      options=real_luminaire_options())
    out_json = tmp_path / "camera.json"
    assert cli_main(["camera", "init", str(out_json), "--from-image", str(photo)]) == 0
    assert f"readout axis {axis} from the stripes" in capsys.readouterr().out
    assert json.loads(out_json.read_text())["readout_axis"] == axis


def test_a_profile_without_exposure_says_how_to_add_it(tmp_path):
    from receiver.camera.profile import ProfileError, profile_from_dict
    d = {"width": 640, "height": 480, "cx": 319.5, "cy": 239.5, "row_time_us": 11.0}
    with pytest.raises(ProfileError, match="--exposure-us US"):
        profile_from_dict(d)


# -- the rest of the preset: rings, bulbs with cores, windows, tone lamps --------------------

from receiver.simulate import Clutter, bulb_options, ring_luminaire_options


def on_level(gray, u, v, axis, lines=10):
    """A lamp pixel's level while its LED is on: the brightest of the few lines around it
    along the readout axis (the stripes are a few lines wide)."""
    u, v = int(round(u)), int(round(v))
    if axis == "rows":
        return float(gray[v - lines:v + lines + 1, u].max())
    return float(gray[v, u - lines:u + lines + 1].max())


def levels_on_circle(gray, truth, radius, n=72):
    """Pixel levels at ``radius`` (disc radii) around the frame's one lamp, n angles."""
    e = truth["lamps"][0]["ellipse"]
    (cu, cv), a = e["centre_px"], float(np.mean(e["semi_axes_px"]))
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return gray[np.round(cv + radius * a * np.sin(t)).astype(int), np.round(cu + radius * a * np.cos(t)).astype(int)]


@pytest.mark.parametrize("axis", ["rows", "columns"])
def test_ring_of_led_spots_and_annulus_are_brighter_than_the_diffuser(axis):
    # A 15 ms exposure spans ten frames: every line sees the LED on half the time, no stripes,
    # which leaves the luminaire's own pattern to look at.
    profile = dataclasses.replace(default_profile(exposure_us=15000.0), readout_axis=axis)
    opts = dict(clutter=False, lamp_level=0.3, ring_gain=3.0)
    spots, truth = render(LAMP, profile, 3000.0, (0.0, 0.0, 0.5), seed=2,
                          options=ring_luminaire_options(ring_leds=12, **opts))
    ring, inner = levels_on_circle(spots, truth, 0.75, 360), levels_on_circle(spots, truth, 0.45)
    # 12 spots, 4x the diffuser's level at their peak: the ring swings spot to gap, the inner circle does not
    assert ring.max() >= 3.0 * np.median(inner)
    assert np.percentile(ring, 95) >= 2.0 * np.percentile(ring, 5)
    assert np.ptp(inner) <= 0.25 * np.median(inner)
    lit = ring > 0.5 * (ring.max() + np.median(inner))
    assert np.count_nonzero(lit & ~np.roll(lit, 1)) == 12          # one bright arc per LED spot
    annulus, truth = render(LAMP, profile, 3000.0, (0.0, 0.0, 0.5), seed=2,
                            options=ring_luminaire_options(ring_leds=0, **opts))
    ring = levels_on_circle(annulus, truth, 0.75)
    assert ring.min() >= 3.0 * np.median(levels_on_circle(annulus, truth, 0.45))
    assert np.ptp(ring) <= 0.15 * np.median(ring)


@pytest.mark.parametrize("axis", ["rows", "columns"])
def test_bulb_has_a_saturated_core_inside_a_dim_striped_glow(axis):
    profile = dataclasses.replace(default_profile(), readout_axis=axis)
    bulb = [SimLamp(17, (0.0, 0.0, 2.5), 0.0125)]          # 2 m away: ~37 px across at f 3000
    gray, truth = render(bulb, profile, 3000.0, (0.0, 0.0, 0.5), seed=2, options=bulb_options(clutter=False))
    e = truth["lamps"][0]["ellipse"]
    assert 30 <= 2 * e["semi_axes_px"][0] <= 45
    assert on_level(gray, *e["centre_px"], axis) == 255                 # the core clips
    # The glass beside the core, across the readout axis (along it, the window would reach the core)
    across = np.array([1, 0] if axis == "rows" else [0, 1])
    glass = [on_level(gray, *(np.array(e["centre_px"]) + k * 0.7 * e["semi_axes_px"][1] * across), axis)
             for k in (-1, 1)]
    assert 5 <= np.median(glass) <= 40 and np.median(glass) < 0.3 * 255
    # The glow around the core, between it and the rim, is lit on ON lines only: striped
    (cu, cv), a = np.round(e["centre_px"]).astype(int), e["semi_axes_px"][0]
    lo, hi, h = int(0.5 * a), int(0.9 * a), int(0.7 * a)
    band = gray[cv - h:cv + h + 1, cu + lo:cu + hi] if axis == "rows" else gray[cv + lo:cv + hi, cu - h:cu + h + 1].T
    lines = band.astype(float).mean(axis=1)
    assert lines.max() >= 5 + np.median(gray) and lines.max() >= 2.5 * max(lines.min(), 1.0)


def test_new_knobs_off_are_the_default_image():
    """Ring, core and clutter knobs at their "off" values leave the default image bit for bit."""
    profile = default_profile()
    plain, _ = render(LAMP, profile, 3000.0, (0.0, 0.0, 0.5), seed=2, options=RenderOptions())
    off, _ = render(LAMP, profile, 3000.0, (0.0, 0.0, 0.5), seed=2,
                    options=RenderOptions(ring_gain=0.0, ring_leds=12, core_level=0.0, core_radius=0.1,
                                          clutter_scale=1.0, tone_hz_range=(1.0, 2.0)))
    assert np.array_equal(plain, off)


def test_preset_clutter_is_dim_and_of_every_kind():
    _, default = render(LAMP, default_profile(), 3000.0, (0.0, 0.0, 0.5), seed=2)
    assert [c["kind"] for c in default["clutter"]] == ["window", "streak"]
    _, truth = render(LAMP, default_profile(), 3000.0, (0.0, 0.0, 0.5), seed=2, options=real_luminaire_options())
    kinds = {c["kind"]: c for c in truth["clutter"]}
    assert set(kinds) == {"window", "streak", "disc", "tone"}
    assert 10 <= 255 * kinds["window"]["level"] <= 21             # as bright as the rims, not saturated
    assert 2000 <= kinds["tone"]["tone_hz"] <= 5000


PRESET_PROFILES = [dataclasses.replace(default_profile(), readout_axis=a) for a in ("rows", "columns")]


@pytest.mark.parametrize("profile", PRESET_PROFILES, ids=["rows", "columns"])
def test_dim_window_and_steady_disc_are_not_lamps_and_a_tone_lamp_is_a_tone(pair_db, profile):
    clutter = [Clutter("window", (700.0, 2400.0), (700.0, 450.0), 0.2, 0.07),
               Clutter("disc", (3300.0, 600.0), (260.0, 250.0), 0.0, 0.06),
               Clutter("tone", (3300.0, 2300.0), (300.0, 300.0), 0.0, 0.06, tone_hz=3000.0)]
    gray, _ = render(PAIR, profile, 3000.0, (0.3, 0.0, 0.5), seed=5, options=real_luminaire_options(),
                     clutter=clutter)
    fix = locate(gray, pair_db, profile, focal_px=3000.0)
    assert fix.status == "ok" and sorted(r.id for r in fix.lamps if r.used) == [17, 42]

    def at(u, v):
        return [r for r in fix.lamps if np.hypot(r.blob.centre_px[0] - u, r.blob.centre_px[1] - v) < 100]
    assert all(r.signal == "not_blinking" for r in at(700, 2400))           # if it is a blob at all
    steady, = at(3300, 600)
    assert steady.signal == "not_blinking" and steady.id is None
    tone, = at(3300, 2300)
    assert tone.signal == "tone" and tone.tone_hz == pytest.approx(3000.0, rel=0.01)


def test_a_tone_clutter_lamp_needs_its_frequency():
    with pytest.raises(ValueError, match="tone_hz"):
        render(LAMP, default_profile(), 3000.0, (0.0, 0.0, 0.5),
               clutter=[Clutter("tone", (500.0, 500.0), (100.0, 100.0))])


@pytest.mark.parametrize("preset, knob, value", [("real-ring", "ring_leds", 12), ("real-bulb", "core_level", 1.5),
                                                 ("real-luminaire", "clutter_scale", 0.06)])
def test_vlp_simulate_renders_each_preset(tmp_path, capsys, preset, knob, value):
    import json
    from receiver.cli import main as cli_main
    out = tmp_path / "frame.png"
    assert cli_main(["simulate", str(out), "--preset", preset, "--radius", "0.03", "--no-clutter",
                     "--lamp", "17", "0", "0", "2.5"]) == 0
    truth = json.loads((tmp_path / "frame.truth.json").read_text())
    assert truth["options"][knob] == value and truth["clutter"] == []
