"""Synthetic phone photos of blinking ceiling lamps, with exact ground truth.

What a frame is made of, in the order the light goes through it:

1. each lamp is the exact perspective image of a disc (``conic.circle_conic``),
   rendered as area coverage (supersampled only in a band around the outline),
   times a diffuser falloff toward its rim;
2. optics: a Gaussian PSF (lens blur plus the diffuser's soft edge) and a faint,
   wide veiling glare around each lamp;
3. the rolling shutter: every readout line of a lamp is scaled by the fraction of
   that line's exposure during which the LED was on
   (``rolling_shutter.row_on_fraction`` of ``protocol.waveform_edges``), with an
   independent random clock phase per lamp.  The PSF comes before this step because
   a row integrates the already blurred image, which is why stripes stay sharp
   along the readout axis;
4. the rest of the scene: ambient ceiling light with a gradient, and clutter that is
   bright but not a lamp (a window with panes, a specular streak);
5. the sensor and ISP: blooming (charge above full scale spills to neighbours), shot and
   read noise, optional sharpening, clipping to 8 bits, an optional display gamma;
6. JPEG encoding.

Lens distortion (the profile's k1 k2 p1 p2 k3) moves the lamps: every (sub)sample of a
lamp is mapped to its ideal position before the inside test, so the rendered outline is
the distorted image of the circle while the truth keeps the ideal conic.  Clutter is
drawn undistorted (it has no ground truth to keep consistent).

Intensities are linear, 1.0 = full scale (255 DN).  Pixel (u, v) has (0, 0) at the
centre of the top-left pixel.  All per-lamp work happens inside the lamp's bounding
box; a 4032x3024 frame takes 0.3-1 s on a shared 2-core VM, mostly the full-frame noise.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from .signal import protocol
from .geometry.attitude import euler_from_rotation, rotation_from_euler
from .camera.profile import CameraProfile, profile_to_dict
from .geometry.conic import circle_conic, conic_to_ellipse
from .signal.rolling_shutter import edges_from_chips, row_on_fraction

LAMP_RADIUS_M = 0.0875          # the Ø175 mm fixture
DOWN = np.array([0.0, 0.0, -1.0])
TRUTH_VERSION = 1
MOTION_BAND_LINES = 4           # readout lines rendered from one pose when the camera moves


@dataclass(frozen=True)
class SimLamp:
    """A lamp to render: ``lamp_id`` 0..255 or None (unprovisioned, idle pattern),
    ``centre_m`` world position of the disc centre (m), ``radius_m`` (m), ``normal``
    the world direction its face points to (None: straight down; a real fixture is
    often tilted by a fraction of a degree, which the receiver does not know)."""

    lamp_id: int | None
    centre_m: tuple[float, float, float]
    radius_m: float = LAMP_RADIUS_M
    normal: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Clutter:
    """Something bright that is not a lamp.

    ``kind``: "window" (a rotated rectangle split into panes by dark bars),
    "streak" (a thin, elongated specular reflection), "disc" (a steady, unstriped round
    luminaire: another system's lamp, or one on mains power) or "tone" (a round lamp blinking
    a steady square wave of ``tone_hz`` Hz, 50 % duty: another system's beacon; it is striped
    along the readout axis with a period of 1 / (tone_hz * row time) lines).  ``centre_px``
    (u, v), ``size_px`` (full width, full height before rotation), ``angle_rad`` from +u
    toward +v, ``level`` linear brightness while lit (1.0 = full scale; above 1 saturates).
    """

    kind: str
    centre_px: tuple[float, float]
    size_px: tuple[float, float]
    angle_rad: float = 0.0
    level: float = 0.9
    tone_hz: float = 0.0


@dataclass(frozen=True)
class RenderOptions:
    """Knobs of the image model (linear units: 1.0 = full scale = 255 DN).

    lamp_level: brightness of a lamp's centre while its LED is on (without a hotspot).
    falloff: relative brightness drop from the centre to the rim (diffuser).
    hotspot_gain / hotspot_radius: a bright centre (the LED board behind a thin diffuser)
    hotspot_gain times the level around it, a Gaussian of e^-1/2 radius hotspot_radius disc
    radii (1 = no hotspot, the flat disc).
    psf_sigma_px: lens blur; edge_softness_px: extra blur of the diffuser's rim.
    glare_fraction / glare_sigma_px: veiling glare, a wide faint halo.
    bloom_fraction / bloom_sigma_px: share of the charge above full scale that spills.
    ambient / ambient_gradient: ceiling background level and its relative tilt across the frame.
    full_well_e / read_noise_e: electrons at full scale and read noise (shot noise follows).
    gamma: output encoding DN = 255 * x**(1/gamma); 1.0 keeps the JPEG linear.
    supersample: sub-samples per pixel side in the band around each outline.
    clutter: add the default random clutter when no explicit list is given.
    clutter_kinds / clutter_scale: the kinds of that random clutter (see :class:`Clutter`) and a
    factor on their levels (a short exposure dims windows as much as lamps).
    tone_hz_range: (low, high) Hz of a random "tone" clutter lamp's square wave.
    ring_gain / ring_leds / ring_radius / ring_width: a ring-of-LED luminaire: ring_gain times
    lamp_level added at its peak (0 = no ring) on ``ring_leds`` round LED spots evenly spaced on a
    circle (0 = a continuous annulus) of ring_radius disc radii, each a Gaussian of sigma
    ring_width disc radii (radius and spot positions are taken in the image ellipse, i.e. affine,
    not perspective, and ignore the lens distortion: fine for a brightness pattern).
    core_level / core_radius: a small bulb's LED core, a flat disc of core_radius disc radii at
    core_level (linear, 1.0 = full scale; above 1 it saturates and blooms) added while the LED is on
    (0 = no core); with glare it makes the striped glow around a bulb.
    """

    lamp_level: float = 0.78
    falloff: float = 0.12
    hotspot_gain: float = 1.0
    hotspot_radius: float = 0.3
    psf_sigma_px: float = 0.9
    edge_softness_px: float = 0.4
    glare_fraction: float = 0.01
    glare_sigma_px: float = 12.0
    bloom_fraction: float = 0.3
    bloom_sigma_px: float = 2.0
    ambient: float = 0.07
    ambient_gradient: float = 0.3
    full_well_e: float = 6000.0
    read_noise_e: float = 3.0
    gamma: float = 1.0
    sharpen: float = 0.0
    sharpen_sigma_px: float = 1.5
    clock_error: float = 0.0
    supersample: int = 12
    jpeg_quality: int = 90
    clutter: bool = True
    clutter_kinds: tuple[str, ...] = ("window", "streak")
    clutter_scale: float = 1.0
    tone_hz_range: tuple[float, float] = (2000.0, 5000.0)
    ring_gain: float = 0.0
    ring_leds: int = 0
    ring_radius: float = 0.75
    ring_width: float = 0.06
    core_level: float = 0.0
    core_radius: float = 0.3


def real_luminaire_options(**changes) -> RenderOptions:
    """What real phone photos of striped LED luminaires looked like (issue 11: a short
    exposure of ceiling fixtures): rims 5-20 DN of 255 over a 0-2 DN background, a centre
    hotspot ~5x the rim, OFF stripes as dark as the background.  Render with a profile whose
    readout_axis is "columns" for a portrait phone's stored raster.

    Its random clutter is what such photos hold besides our lamps, at the same dim exposure
    (clutter_scale 0.06: windows 12-20 DN, as bright as the rims): lit windows, specular
    streaks, steady round luminaires and lamps blinking a 2-5 kHz tone.  ``changes`` override
    any field; :func:`ring_luminaire_options` and :func:`bulb_options` are two variants."""
    opts = dict(lamp_level=0.05, falloff=0.3, hotspot_gain=5.0, hotspot_radius=0.3, ambient=0.004,
                ambient_gradient=0.3, glare_fraction=0.02, clutter_kinds=("window", "streak", "disc", "tone"),
                clutter_scale=0.06)
    opts.update(changes)
    return RenderOptions(**opts)


def ring_luminaire_options(**changes) -> RenderOptions:
    """:func:`real_luminaire_options` for a ring-of-LED luminaire: 12 LED spots at 0.75 disc
    radii, each 3x the rim's level brighter, and no centre hotspot."""
    return real_luminaire_options(**{"hotspot_gain": 1.0, "ring_gain": 3.0, "ring_leds": 12, **changes})


def bulb_options(**changes) -> RenderOptions:
    """:func:`real_luminaire_options` for a small bulb (20-50 px across at phone distances): a
    saturated LED core (1.5x full scale, 0.3 bulb radii) that blooms, inside a dim striped
    glass, and a strong striped glow (glare 8 % at 4 px) around it."""
    return real_luminaire_options(**{"hotspot_gain": 1.0, "core_level": 1.5, "core_radius": 0.3,
                                     "glare_fraction": 0.08, "glare_sigma_px": 4.0, **changes})


def _number(value) -> float:
    """A finite JSON number (int or float, not bool); text such as "1_0" is refused, as
    float() would read it as 10."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(value):
        raise ValueError(f"lamp geometry must be finite numbers, got {value!r}")
    return float(value)


def as_sim_lamps(lamps) -> list[SimLamp]:
    """Accept SimLamp, ``lampdb.Lamp`` (``id``, ``position_m``, ``radius_m``), dicts with
    those keys (or ``centre_m``), or tuples ``(id, (x, y, z)[, radius_m])``."""
    out = []
    for lamp in lamps:
        if isinstance(lamp, SimLamp):
            out.append(lamp)
        elif isinstance(lamp, dict):
            centre = lamp.get("centre_m", lamp.get("position_m"))
            if centre is None:
                raise ValueError(f"lamp {lamp!r} has no centre_m/position_m")
            out.append(SimLamp(lamp.get("id", lamp.get("lamp_id")), tuple(map(_number, centre)),
                               _number(lamp.get("radius_m", LAMP_RADIUS_M))))
        elif hasattr(lamp, "position_m"):
            out.append(SimLamp(int(lamp.id), tuple(map(float, lamp.position_m)), float(lamp.radius_m)))
        else:
            lamp_id, centre, *rest = lamp
            out.append(SimLamp(lamp_id, tuple(map(float, centre)), float(rest[0]) if rest else LAMP_RADIUS_M))
    for lamp in out:
        if lamp.lamp_id is not None and not 0 <= lamp.lamp_id < protocol.N_IDS:
            raise ValueError(f"lamp ID must be 0..{protocol.N_IDS - 1} or None, got {lamp.lamp_id}")
        if len(lamp.centre_m) != 3 or not lamp.radius_m > 0:
            raise ValueError(f"bad lamp geometry: {lamp!r}")
    return out


# ---------------------------------------------------------------- geometry helpers

def distort_points(pts_px: np.ndarray, K: np.ndarray, dist) -> np.ndarray:
    """Ideal (undistorted) pixels -> distorted pixels with OpenCV's model. (N, 2)."""
    pts = np.asarray(pts_px, dtype=float).reshape(-1, 2)
    if dist is None:
        return pts
    xn = np.column_stack([(pts[:, 0] - K[0, 2]) / K[0, 0], (pts[:, 1] - K[1, 2]) / K[1, 1],
                          np.ones(len(pts))])
    out, _ = cv2.projectPoints(xn, np.zeros(3), np.zeros(3), K, np.asarray(dist, dtype=float))
    return out.reshape(-1, 2)


def undistort_points(pts_px: np.ndarray, K: np.ndarray, dist) -> np.ndarray:
    """Distorted pixels -> ideal pixels (inverse of :func:`distort_points`). (N, 2)."""
    pts = np.asarray(pts_px, dtype=float).reshape(-1, 2)
    if dist is None:
        return pts
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    out = cv2.undistortPointsIter(pts.reshape(-1, 1, 2), K, np.asarray(dist, dtype=float),
                                  None, K, crit)
    return out.reshape(-1, 2)


def ellipse_points(q: np.ndarray, n: int = 720) -> np.ndarray:
    """``n`` points (N, 2) on the ellipse of conic ``q``, pixels."""
    centre, axes, angle = conic_to_ellipse(q)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    c, s = np.cos(angle), np.sin(angle)
    x, y = axes[0] * np.cos(t), axes[1] * np.sin(t)
    return np.column_stack([centre[0] + c * x - s * y, centre[1] + s * x + c * y])


def _signed_conic(q: np.ndarray) -> np.ndarray:
    """``q`` scaled so that it is -1 at the ellipse centre (negative inside, 0 on the outline)."""
    centre, _, _ = conic_to_ellipse(q)
    p = np.array([centre[0], centre[1], 1.0])
    return q / -(p @ q @ p)


def _conic_value(qs: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return (qs[0, 0] * u * u + 2 * qs[0, 1] * u * v + qs[1, 1] * v * v
            + 2 * qs[0, 2] * u + 2 * qs[1, 2] * v + qs[2, 2])


def disc_coverage(qs: np.ndarray, u0: int, v0: int, w: int, h: int, K=None, dist=None,
                  supersample: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Area coverage (h, w) of the ellipse ``qs`` (from ``_signed_conic``) over the pixels
    u0..u0+w-1, v0..v0+h-1, plus rho^2 = 1 + qs(p) (0 at the centre, 1 on the rim).

    With ``dist``, the output pixels are distorted ones: each (sub)sample is mapped to
    its ideal position before the inside test.
    """
    vv, uu = np.mgrid[v0:v0 + h, u0:u0 + w].astype(float)
    if dist is not None:
        ideal = undistort_points(np.column_stack([uu.ravel(), vv.ravel()]), K, dist)
        iu, iv = ideal[:, 0].reshape(h, w), ideal[:, 1].reshape(h, w)
    else:
        iu, iv = uu, vv
    f = _conic_value(qs, iu, iv)
    gu = 2 * (qs[0, 0] * iu + qs[0, 1] * iv + qs[0, 2])
    gv = 2 * (qs[0, 1] * iu + qs[1, 1] * iv + qs[1, 2])
    dist_px = f / np.maximum(np.hypot(gu, gv), 1e-12)      # first-order signed distance
    cover = (f < 0).astype(np.float32)
    # Half a pixel diagonal is 0.71 px; 1.2 px leaves room for distortion and curvature.
    band = np.abs(dist_px) < 1.2
    if np.any(band):
        s = supersample
        off = (np.arange(s) + 0.5) / s - 0.5
        ou, ov = np.meshgrid(off, off)
        bu = uu[band][:, None] + ou.ravel()[None, :]
        bv = vv[band][:, None] + ov.ravel()[None, :]
        if dist is not None:
            ideal = undistort_points(np.column_stack([bu.ravel(), bv.ravel()]), K, dist)
            bu, bv = ideal[:, 0].reshape(bu.shape), ideal[:, 1].reshape(bv.shape)
        cover[band] = (_conic_value(qs, bu, bv) < 0).mean(axis=1)
    rho2 = np.clip(1.0 + f, 0.0, 1.0).astype(np.float32)
    return cover, rho2


def lamp_geometry(lamp: SimLamp, K: np.ndarray, position_m, R_world_from_camera) -> dict | None:
    """Camera-frame centre/normal and the exact image conic of one lamp, or None if the
    camera cannot see its face (behind the camera, seen edge-on or from above)."""
    R = np.asarray(R_world_from_camera, dtype=float)
    c_cam = R.T @ (np.asarray(lamp.centre_m, dtype=float) - np.asarray(position_m, dtype=float))
    normal = DOWN if lamp.normal is None else np.asarray(lamp.normal, dtype=float)
    n_cam = R.T @ (normal / np.linalg.norm(normal))
    if c_cam[2] <= 0 or n_cam @ c_cam >= 0:       # behind the camera, or its back faces us
        return None
    q = circle_conic(c_cam, n_cam, lamp.radius_m, K)
    try:
        centre, axes, angle = conic_to_ellipse(q)
    except ValueError:                            # the disc crosses the vanishing line
        return None
    x = K @ c_cam
    return {"c_cam": c_cam, "n_cam": n_cam, "conic": q, "centre": centre, "axes": axes,
            "angle": angle, "projected_centre": x[:2] / x[2]}


# ---------------------------------------------------------------- scene layers

def _clip_box(u0, v0, u1, v1, width, height):
    """Clip a half-open box [u0, u1) x [v0, v1) to the image; None if empty."""
    u0, v0 = max(int(u0), 0), max(int(v0), 0)
    u1, v1 = min(int(u1), width), min(int(v1), height)
    return None if u0 >= u1 or v0 >= v1 else (u0, v0, u1, v1)


def _line_fractions(lamp_id, t0_s: float, first_line: int, n_lines: int,
                    profile: CameraProfile, chip_s: float = protocol.CHIP_S,
                    waveform=None) -> np.ndarray:
    """On-fraction of readout lines first_line..first_line+n_lines-1 of this lamp.

    ``waveform``: a recorded drive (times_s, levels) to use instead of the encoder's;
    ``t0_s`` is then a time in that recording.
    """
    t_start = t0_s + first_line * profile.row_time_s
    t_end = t_start + n_lines * profile.row_time_s + profile.exposure_s
    if waveform is None:
        times, levels = protocol.waveform_edges(lamp_id, t_end + 2 * protocol.FRAME_S, chip_s)
    else:
        times, levels = waveform
    return row_on_fraction(times, levels, t_start, profile.row_time_s, profile.exposure_s, n_lines)


def _recording_t0(waveform, end_s: float, profile: CameraProfile, rng: np.random.Generator) -> float:
    """A random time in a recording at which line 0 can start so the whole readout fits.

    The first frame period after the first edge is skipped: the lamp is still booting.
    """
    lines = profile.height if profile.readout_axis == "rows" else profile.width
    readout_s = lines * profile.row_time_s + profile.exposure_s
    lo = float(waveform[0][1]) + protocol.FRAME_S if len(waveform[0]) > 1 else 0.0
    hi = end_s - readout_s
    if hi <= lo:
        raise ValueError(f"the recording ({end_s * 1e3:.1f} ms) is shorter than one readout of this "
                         f"camera ({readout_s * 1e3:.1f} ms) after the lamp's boot")
    return float(rng.uniform(lo, hi))


@dataclass(frozen=True)
class _LinePose:
    """Readout line index -> the camera's pose while that line exposes, from ``motion`` (see
    :func:`render`): the frame time is the middle line's exposure start."""

    motion: object
    profile: CameraProfile

    @property
    def columns(self) -> bool:
        return self.profile.readout_axis != "rows"

    def __call__(self, lines: np.ndarray):
        lines = np.asarray(lines, float)
        order = (self.profile.n_lines - 1 - lines) if self.profile.readout_reversed else lines
        return self.motion((order - 0.5 * (self.profile.n_lines - 1)) * self.profile.row_time_s)


def _moving_disc_coverage(lamp: SimLamp, box, profile: CameraProfile, K, dist, supersample: int,
                          line_pose) -> tuple[np.ndarray, np.ndarray]:
    """:func:`disc_coverage` of a lamp seen by a moving camera: each band of MOTION_BAND_LINES
    readout lines from the pose ``line_pose`` gives at its middle line."""
    u0, v0, u1, v1 = box
    columns = profile.readout_axis != "rows"
    first, last = (u0, u1) if columns else (v0, v1)
    starts = np.arange(first, last, MOTION_BAND_LINES)
    positions, rotations = line_pose(np.minimum(starts + 0.5 * (MOTION_BAND_LINES - 1), last - 1))
    cover = np.zeros((v1 - v0, u1 - u0), np.float32)
    rho2 = np.ones_like(cover)
    for a, p, R in zip(starts, positions, rotations):
        b = min(a + MOTION_BAND_LINES, last)
        geom = lamp_geometry(lamp, K, p, R)
        if geom is None:
            continue
        qs = _signed_conic(geom["conic"])
        if columns:
            c, r = disc_coverage(qs, a, v0, b - a, v1 - v0, K, dist, supersample)
            cover[:, a - u0:b - u0], rho2[:, a - u0:b - u0] = c, r
        else:
            c, r = disc_coverage(qs, u0, a, u1 - u0, b - a, K, dist, supersample)
            cover[a - v0:b - v0], rho2[a - v0:b - v0] = c, r
    return cover, rho2


def _outline_box(lamp: SimLamp, geom: dict, K, dist, line_pose) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) pixel corners of the lamp's outline; with ``line_pose`` the union over the poses
    of the lines it spans (the frame's outline moves while it is read out)."""
    outline = distort_points(ellipse_points(geom["conic"]), K, dist)
    lo, hi = outline.min(axis=0), outline.max(axis=0)
    if line_pose is None:
        return lo, hi
    for _ in range(2):              # the lines the outline spans move it: grow the box twice
        axis = 0 if line_pose.columns else 1
        positions, rotations = line_pose(np.linspace(lo[axis], hi[axis], 5))
        for p, R in zip(positions, rotations):
            g = lamp_geometry(lamp, K, p, R)
            if g is not None:
                pts = distort_points(ellipse_points(g["conic"], 180), K, dist)
                lo, hi = np.minimum(lo, pts.min(axis=0)), np.maximum(hi, pts.max(axis=0))
    return lo, hi


def _ellipse_angle(geom: dict, box) -> np.ndarray:
    """Polar angle (rad) of each pixel of ``box`` (u0, v0, u1, v1) about the lamp's image ellipse,
    in the frame where that ellipse is a circle (0 along its major axis)."""
    u0, v0, u1, v1 = box
    vv, uu = np.mgrid[v0:v1, u0:u1].astype(np.float32)
    du, dv = uu - np.float32(geom["centre"][0]), vv - np.float32(geom["centre"][1])
    c, s = np.cos(geom["angle"]), np.sin(geom["angle"])
    return np.arctan2((-s * du + c * dv) / geom["axes"][1], (c * du + s * dv) / geom["axes"][0])


def _ring_pattern(rho2: np.ndarray, phi: np.ndarray, opts: RenderOptions) -> np.ndarray:
    """A ring of LEDs, peak 1: an annulus of Gaussian section (``ring_leds`` 0) or that many round
    Gaussian spots on it.  ``rho2``: squared radius in disc radii; ``phi``: angle (rad)."""
    rho = np.sqrt(rho2)
    w2 = 2 * opts.ring_width ** 2
    if opts.ring_leds <= 0:
        return np.exp(-(rho - opts.ring_radius) ** 2 / w2)
    # Nearest spot: the angle to it, wrapped into half a spacing, as a chord on the ring.
    step = 2 * np.pi / opts.ring_leds
    dphi = (phi + 0.5 * step) % step - 0.5 * step
    x, y = rho * np.cos(dphi) - opts.ring_radius, rho * np.sin(dphi)
    return np.exp(-(x * x + y * y) / w2)


def _core_mask(rho2: np.ndarray, axes_px, core_radius: float) -> np.ndarray:
    """A flat disc of ``core_radius`` disc radii with a one-pixel linear edge (0..1, float32)."""
    px_per_radius = float(np.min(axes_px))
    edge = (core_radius - np.sqrt(rho2)) * px_per_radius + 0.5
    return np.clip(edge, 0.0, 1.0).astype(np.float32)


def _render_lamp(sig: np.ndarray, geom: dict, lamp: SimLamp, t0_s: float, profile: CameraProfile,
                 K: np.ndarray, opts: RenderOptions, chip_s: float = protocol.CHIP_S,
                 waveform=None, line_pose=None) -> dict:
    """Add one lamp into ``sig`` (linear, H x W) and return its ground-truth record."""
    height, width = sig.shape
    dist = profile.dist_coeffs()
    lo, hi = _outline_box(lamp, geom, K, dist, line_pose)
    in_frame = bool(lo[0] >= -0.5 and lo[1] >= -0.5 and hi[0] <= width - 0.5 and hi[1] <= height - 0.5)
    sigma = float(np.hypot(opts.psf_sigma_px, opts.edge_softness_px))
    pad = int(np.ceil(max(4 * sigma, 3 * opts.glare_sigma_px if opts.glare_fraction > 0 else 0))) + 2
    box = _clip_box(np.floor(lo[0]) - pad, np.floor(lo[1]) - pad, np.ceil(hi[0]) + pad + 1,
                    np.ceil(hi[1]) + pad + 1, width, height)
    record = {"id": lamp.lamp_id, "centre_m": list(map(float, lamp.centre_m)), "radius_m": lamp.radius_m,
              "t0_s": float(t0_s), "chip_s": float(chip_s), "conic_px": geom["conic"].tolist(),
              "ellipse": {"centre_px": geom["centre"].tolist(), "semi_axes_px": geom["axes"].tolist(),
                          "angle_rad": float(geom["angle"])},
              "projected_centre_px": geom["projected_centre"].tolist(),
              "centre_cam_m": geom["c_cam"].tolist(), "normal_cam": geom["n_cam"].tolist(),
              "outline_bbox_px": [float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])],
              "in_frame": "full" if in_frame else ("partial" if box is not None else "outside")}
    if box is None:
        return record
    u0, v0, u1, v1 = box
    if line_pose is None:
        cover, rho2 = disc_coverage(_signed_conic(geom["conic"]), u0, v0, u1 - u0, v1 - v0, K, dist,
                                    opts.supersample)
    else:
        cover, rho2 = _moving_disc_coverage(lamp, box, profile, K, dist, opts.supersample, line_pose)
    shade = 1.0 - opts.falloff * rho2
    if opts.hotspot_gain != 1.0:
        shade *= 1.0 + (opts.hotspot_gain - 1.0) * np.exp(-rho2 / (2 * opts.hotspot_radius ** 2))
    if opts.ring_gain > 0:
        shade = shade + opts.ring_gain * _ring_pattern(rho2, _ellipse_angle(geom, box), opts)
    radiance = cover * shade.astype(np.float32) * np.float32(opts.lamp_level)
    if opts.core_level > 0:
        radiance += cover * _core_mask(rho2, geom["axes"], opts.core_radius) * np.float32(opts.core_level)
    img = cv2.GaussianBlur(radiance, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)
    if opts.glare_fraction > 0:
        img += opts.glare_fraction * cv2.GaussianBlur(radiance, (0, 0), opts.glare_sigma_px,
                                                      borderType=cv2.BORDER_CONSTANT)
    if profile.readout_axis == "rows":
        frac = _line_fractions(lamp.lamp_id, t0_s, v0, v1 - v0, profile, chip_s, waveform)
        img *= frac.astype(np.float32)[:, None]
    else:
        frac = _line_fractions(lamp.lamp_id, t0_s, u0, u1 - u0, profile, chip_s, waveform)
        img *= frac.astype(np.float32)[None, :]
    sig[v0:v1, u0:u1] += img
    record["render_box_px"] = [u0, v0, u1, v1]
    return record


def _random_clutter(rng: np.random.Generator, width: int, height: int, avoid: list,
                    opts: RenderOptions | None = None) -> list[Clutter]:
    """One item of each of ``opts.clutter_kinds`` (default a window and a streak) at random places
    that do not overlap the lamps' boxes, levels times ``opts.clutter_scale``."""
    opts = opts or RenderOptions()
    out = []
    scale = min(width, height)
    for kind in opts.clutter_kinds:
        for _ in range(200):
            if kind == "window":
                size = (rng.uniform(0.18, 0.3) * scale, rng.uniform(0.12, 0.2) * scale)
                level = rng.uniform(0.8, 1.3)
            elif kind == "streak":
                size = (rng.uniform(0.2, 0.35) * scale, rng.uniform(0.012, 0.025) * scale)
                level = rng.uniform(0.4, 0.8)
            elif kind in ("disc", "tone"):
                # A tone lamp big enough to hold 3+ periods of a 2 kHz tone at 11 us lines.
                d = rng.uniform(*((0.04, 0.12) if kind == "disc" else (0.1, 0.2))) * scale
                size = (d, d * rng.uniform(0.8, 1.0))
                level = rng.uniform(0.6, 1.2)
            else:
                raise ValueError(f"unknown clutter kind {kind!r}")
            angle = rng.uniform(-0.4, 0.4)
            r = 0.5 * np.hypot(*size) + 20
            cu, cv_ = rng.uniform(r, width - r), rng.uniform(r, height - r)
            box = (cu - r, cv_ - r, cu + r, cv_ + r)
            tone_hz = float(rng.uniform(*opts.tone_hz_range)) if kind == "tone" else 0.0
            if all(box[2] < a[0] or box[0] > a[2] or box[3] < a[1] or box[1] > a[3] for a in avoid):
                out.append(Clutter(kind, (float(cu), float(cv_)), (float(size[0]), float(size[1])),
                                   float(angle), float(level * opts.clutter_scale), tone_hz))
                avoid = avoid + [box]
                break
    return out


def _tone_fractions(tone_hz: float, first_line: int, n_lines: int, profile: CameraProfile) -> np.ndarray:
    """On-fraction of readout lines first_line.. of a 50 % square wave of ``tone_hz`` Hz that
    rises at t = 0, when line 0 starts exposing."""
    if not tone_hz > 0:
        raise ValueError(f"a tone clutter lamp needs tone_hz > 0, got {tone_hz}")
    t_end = (first_line + n_lines) * profile.row_time_s + profile.exposure_s
    half = 0.5 / tone_hz
    times, levels = edges_from_chips(np.resize([1, 0], int(np.ceil(t_end / half)) + 2), half)
    return row_on_fraction(times, levels, first_line * profile.row_time_s, profile.row_time_s,
                           profile.exposure_s, n_lines)


def _render_clutter(sig: np.ndarray, item: Clutter, opts: RenderOptions,
                    profile: CameraProfile | None = None) -> None:
    """Add one clutter item into ``sig``; drawn with OpenCV at 1/16 px and blurred.  A "tone"
    needs the ``profile`` for its readout timing."""
    height, width = sig.shape
    w, h = item.size_px
    r = 0.5 * np.hypot(w, h) + 4 * opts.psf_sigma_px + 4
    box = _clip_box(item.centre_px[0] - r, item.centre_px[1] - r, item.centre_px[0] + r + 1,
                    item.centre_px[1] + r + 1, width, height)
    if box is None:
        return
    u0, v0, u1, v1 = box
    mask = np.zeros((v1 - v0, u1 - u0), np.uint8)
    shift = 4
    c, s = np.cos(item.angle_rad), np.sin(item.angle_rad)

    def poly(x0, y0, x1, y1):       # a rotated rectangle in item coordinates -> fixed-point pixels
        pts = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)
        uv = np.column_stack([item.centre_px[0] - u0 + c * pts[:, 0] - s * pts[:, 1],
                              item.centre_px[1] - v0 + s * pts[:, 0] + c * pts[:, 1]])
        return np.round(uv * (1 << shift)).astype(np.int32)

    if item.kind == "window":
        bar = 0.06 * min(w, h)      # mullions split the window into 2 x 2 panes
        pw, ph = (w - 3 * bar) / 2, (h - 3 * bar) / 2
        polys = [poly(-w / 2 + bar + i * (pw + bar), -h / 2 + bar + j * (ph + bar),
                      -w / 2 + bar + i * (pw + bar) + pw, -h / 2 + bar + j * (ph + bar) + ph)
                 for i in range(2) for j in range(2)]
        cv2.fillPoly(mask, polys, 255, cv2.LINE_AA, shift)
    elif item.kind in ("streak", "disc", "tone"):
        centre = (int(round((item.centre_px[0] - u0) * (1 << shift))),
                  int(round((item.centre_px[1] - v0) * (1 << shift))))
        axes = (int(round(w / 2 * (1 << shift))), int(round(h / 2 * (1 << shift))))
        cv2.ellipse(mask, centre, axes, np.degrees(item.angle_rad), 0, 360, 255, -1, cv2.LINE_AA, shift)
    else:
        raise ValueError(f"unknown clutter kind {item.kind!r}")
    layer = mask.astype(np.float32) * np.float32(item.level / 255.0)
    blur = opts.psf_sigma_px * (4.0 if item.kind == "streak" else 1.0)   # reflections are soft
    layer = cv2.GaussianBlur(layer, (0, 0), blur)
    if item.kind == "tone":
        if profile is None:
            raise ValueError("a tone clutter lamp needs the camera profile")
        if profile.readout_axis == "rows":
            layer *= _tone_fractions(item.tone_hz, v0, v1 - v0, profile).astype(np.float32)[:, None]
        else:
            layer *= _tone_fractions(item.tone_hz, u0, u1 - u0, profile).astype(np.float32)[None, :]
    sig[v0:v1, u0:u1] += layer


def _ambient(width: int, height: int, opts: RenderOptions, rng: np.random.Generator) -> np.ndarray:
    """Ceiling background: a level with a random linear gradient and a mild vignette."""
    ang = rng.uniform(0, 2 * np.pi)
    x = (np.arange(width, dtype=np.float32) - width / 2) / max(width, height)
    y = (np.arange(height, dtype=np.float32) - height / 2) / max(width, height)
    g = np.float32(opts.ambient_gradient)
    col = 1 + g * np.cos(ang) * x - 0.5 * x * x
    row = g * np.sin(ang) * y - 0.5 * y * y
    out = row.astype(np.float32)[:, None] + col.astype(np.float32)[None, :]
    out *= np.float32(opts.ambient)
    return out


def _sensor(sig: np.ndarray, opts: RenderOptions, rng: np.random.Generator) -> np.ndarray:
    """Blooming, shot and read noise, clipping and 8-bit quantisation (in place on ``sig``)."""
    if opts.bloom_fraction > 0:
        excess = np.maximum(sig - np.float32(1.0), np.float32(0.0))
        if np.any(excess):
            # Spilled charge spreads a few pixels; the clipped core keeps the rest.
            spill = cv2.GaussianBlur(excess, (0, 0), opts.bloom_sigma_px)
            spill *= np.float32(opts.bloom_fraction)
            sig += spill
    # Shot + read noise, sigma = sqrt(electrons + read^2) / full_well.  This is the one
    # full-frame step that costs, so it runs in place with OpenCV's (seeded) generator,
    # about 5x faster than numpy's for 12 MP.
    var = np.maximum(sig, np.float32(0))
    var *= np.float32(1.0 / opts.full_well_e)
    var += np.float32((opts.read_noise_e / opts.full_well_e) ** 2)
    cv2.sqrt(var, dst=var)
    noise = np.empty_like(sig)
    cv2.setRNGSeed(int(rng.integers(0, 2**31 - 1)))
    cv2.randn(noise, 0.0, 1.0)
    noise *= var
    sig += noise
    if opts.sharpen > 0:
        # The ISP sharpens the (noisy) raw image before encoding: an unsharp mask.
        blurred = cv2.GaussianBlur(sig, (0, 0), opts.sharpen_sigma_px)
        sig *= np.float32(1 + opts.sharpen)
        blurred *= np.float32(opts.sharpen)
        sig -= blurred
    np.clip(sig, np.float32(0), np.float32(1), out=sig)
    if opts.gamma != 1.0:
        np.power(sig, np.float32(1.0 / opts.gamma), out=sig)
    sig *= np.float32(255)
    sig += np.float32(0.5)
    return sig.astype(np.uint8)


# ---------------------------------------------------------------- public API

def render(lamps, profile: CameraProfile, focal_px: float, position_m, R_world_from_camera=None, *,
           pitch: float = 0.0, roll: float = 0.0, azimuth: float = 0.0, seed: int = 0,
           options: RenderOptions | None = None, clutter: list[Clutter] | None = None,
           t0_s: list[float] | None = None, recordings: dict | None = None,
           motion=None) -> tuple[np.ndarray, dict]:
    """Render one grayscale frame; returns (uint8 H x W image, ground-truth dict).

    ``lamps``: see :func:`as_sim_lamps`.  ``position_m``: optical centre in the world (m).
    Orientation: ``R_world_from_camera`` or, if None, (``pitch``, ``roll``, ``azimuth``) in rad
    as in docs/conventions.md.  ``clutter``: explicit items, or None for random ones when
    ``options.clutter``.  ``t0_s``: per lamp, the lamp-clock time (s, from the start of one
    of its frames) at which readout line 0 starts exposing; random in [0, 1.5 ms) if None.
    ``recordings``: lamp ID -> ``vcd.VcdTrace`` of a recorded LED drive (e.g. from hil_sim)
    to use instead of the encoder for that lamp; line 0 then starts at a random time of
    the recording, and the lamp-clock error option does not apply to it.
    ``motion``: the camera moving during the readout, a function of dt (s, array) -> (positions
    (n, 3) world m, R_world_from_camera (n, 3, 3)): each band of readout lines is rendered from
    the pose at its exposure time, dt from the middle line's.  ``position_m`` / R are the pose
    at dt = 0, which the truth keeps (motion blur within one line's exposure, ~0.1 mm at
    walking speed, is not rendered).
    The conics in the truth are the *ideal* (undistorted) image conics in pixels, at dt = 0.
    """
    opts = options or RenderOptions()
    rng = np.random.default_rng(seed)
    lamps = as_sim_lamps(lamps)
    if R_world_from_camera is None:
        R = rotation_from_euler(pitch, roll, azimuth)
    else:
        R = np.asarray(R_world_from_camera, dtype=float)
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
            raise ValueError("R_world_from_camera must be a rotation matrix")
    position_m = np.asarray(position_m, dtype=float)
    K = profile.K(focal_px)
    width, height = profile.width, profile.height
    if t0_s is None:
        t0_s = rng.uniform(0, protocol.FRAME_S, len(lamps))
    elif len(t0_s) != len(lamps):
        raise ValueError("t0_s needs one value per lamp")

    chips = protocol.CHIP_S * (1 + rng.uniform(-opts.clock_error, opts.clock_error, len(lamps)))
    sig = _ambient(width, height, opts, rng)
    records, avoid = [], []
    for lamp, t0, chip_s in zip(lamps, t0_s, chips):
        geom = lamp_geometry(lamp, K, position_m, R)
        if geom is None:
            records.append({"id": lamp.lamp_id, "centre_m": list(map(float, lamp.centre_m)),
                            "radius_m": lamp.radius_m, "t0_s": float(t0), "in_frame": "not_visible"})
            continue
        trace = (recordings or {}).get(lamp.lamp_id)
        waveform = None
        if trace is not None:
            waveform = trace.edges()
            t0 = _recording_t0(waveform, trace.end_s, profile, rng)
            chip_s = protocol.CHIP_S
        rec = _render_lamp(sig, geom, lamp, float(t0), profile, K, opts, float(chip_s), waveform,
                           None if motion is None else _LinePose(motion, profile))
        rec["waveform"] = "recording" if trace is not None else "encoder"
        records.append(rec)
        avoid.append(rec["outline_bbox_px"])
    if clutter is None:
        clutter = _random_clutter(rng, width, height, avoid, opts) if opts.clutter else []
    for item in clutter:
        _render_clutter(sig, item, opts, profile)
    image = _sensor(sig, opts, rng)

    truth = {
        "version": TRUTH_VERSION,
        "width": width, "height": height,
        "profile": profile_to_dict(profile),
        "focal_px": float(focal_px), "K": K.tolist(),
        "distortion": None if profile.distortion is None else list(profile.distortion),
        "camera": {"position_m": position_m.tolist(), "R_world_from_camera": R.tolist(),
                   "pitch_roll_azimuth_rad": euler_from_rotation(R).tolist()},
        "seed": int(seed), "options": asdict(opts),
        "lamps": records,
        "clutter": [asdict(c) for c in clutter],
    }
    return image, truth


def truth_path_for(image_path: str | Path) -> Path:
    """Where the ground truth of ``image_path`` goes: ``<stem>.truth.json`` beside it."""
    p = Path(image_path)
    return p.with_name(p.stem + ".truth.json")


def write_frame(image_path: str | Path, image: np.ndarray, truth: dict, quality: int = 90) -> Path:
    """Write ``image`` as JPEG (or any format cv2 knows by the suffix) and its truth JSON."""
    image_path = Path(image_path)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if image_path.suffix.lower() in (".jpg", ".jpeg") else []
    if not cv2.haveImageWriter(str(image_path)):
        raise ValueError(f"{image_path}: OpenCV cannot write an image of that name (end it with .jpg or .png)")
    tp = truth_path_for(image_path)
    truth = dict(truth, image=image_path.name, jpeg_quality=int(quality))
    # The truth first: an image without its truth is a photo nobody can check.
    tp.write_text(json.dumps(truth, indent=1) + "\n")
    if not cv2.imwrite(str(image_path), image, params):
        tp.unlink()
        raise OSError(f"could not write image {image_path}")
    return tp


def simulate_to_files(image_path: str | Path, lamps, profile: CameraProfile, focal_px: float,
                      position_m, R_world_from_camera=None, **kwargs) -> dict:
    """:func:`render` then :func:`write_frame`; returns the truth dict (as written)."""
    image, truth = render(lamps, profile, focal_px, position_m, R_world_from_camera, **kwargs)
    opts = kwargs.get("options") or RenderOptions()
    tp = write_frame(image_path, image, truth, opts.jpeg_quality)
    return json.loads(tp.read_text())


def load_truth(path: str | Path) -> dict:
    """Read a ground-truth JSON (give the image path or the .truth.json path)."""
    p = Path(path)
    if not p.name.endswith(".truth.json"):
        p = truth_path_for(p)
    return json.loads(p.read_text())
