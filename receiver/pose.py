"""Camera pose and focal length from two or more identified circular lamps: shared types and
the entry point ``solve_pose``.

API (frames and angles: docs/conventions.md)::

    from receiver.pose import LampObservation, CameraModel, solve_pose
    lamps = [LampObservation(lamp_id=7, conic_px=Q7, center_world_m=(0, 0, 2.5), radius_m=0.0875,
                             edge_points_px=pts7),          # edge points optional, (N, 2) undistorted
             LampObservation(lamp_id=9, conic_px=Q9, center_world_m=(0.6, 0, 2.5), radius_m=0.0875)]
    camera = CameraModel(cx=2015.5, cy=1511.5, fy_over_fx=1.0,
                         focal_px=None,            # known focal length (px) -> used as is
                         focal_px_prior=3000.0)    # rough focal length (px, e.g. EXIF) -> fallback
    # or CameraModel.from_profile(receiver.camera profile); a measure.py fit maps to
    # LampObservation(lamp_id, fit.conic, centre_m, radius_m, fit.edge_points_px).
    result = solve_pose(lamps, camera, solver="default")     # or solver="paper"
    if result.status == "ok":
        result.position_m            # (3,) optical centre, world frame, m
        result.R_world_from_camera   # (3, 3) camera -> world
        result.euler                 # (pitch, roll, azimuth), rad, docs/conventions.md
        result.focal_px, result.focal_source

Inputs per lamp: the image conic (3x3, pixels, any scale), optional sub-pixel edge points (N x 2
pixels, undistorted), the lamp's world centre (3,) and radius (m), its ID. Nominally every lamp is
horizontal and facing down (world -z) at its database centre.

Installation prior (``solve_pose(..., installation=InstallationPrior(...))``, default solver): the
database centres are a survey, not the truth, and fixtures hang a little tilted. The default
solver treats each lamp's centre offset (3, m, world frame) and tilt (2, rad: its normal is
(t_x, t_y, -1) normalised) as nuisance parameters with zero-mean Gaussian priors of
``position_sigma_m`` per axis (default 3 mm) and ``tilt_sigma_rad`` per component (default 0.5 deg),
estimated jointly with the pose (MAP); the reported covariance is marginalised over them.
``InstallationPrior.exact()`` (both 0) treats the database as exact. Its checks ("residual_too_high",
"lamp_distance_mismatch") are tests against this modelled uncertainty at a false-alarm rate
``false_alarm`` (default 1e-4 per test).

Output ``PoseResult``: see the dataclass. ``status`` is "ok" or one of the codes below; a
non-"ok" result still carries the best pose found (for diagnostics) but must not be used as a fix.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

# Status codes (PoseResult.status).
STATUS_OK = "ok"
STATUS_TOO_FEW_LAMPS = "too_few_lamps"                 # fewer than two usable lamps
STATUS_NO_SOLUTION = "no_solution"                     # no focal length / pose satisfies the model
STATUS_AMBIGUOUS = "ambiguous"                         # two distinct poses explain the ellipses equally
STATUS_LAMP_DISTANCE_MISMATCH = "lamp_distance_mismatch"  # solved lamp distances != database
STATUS_RESIDUAL_TOO_HIGH = "residual_too_high"         # a lamp's edge points miss its projected circle
STATUS_FOCAL_UNOBSERVABLE = "focal_unobservable"       # near fronto-parallel and no focal given:
                                                       # horizontal position fine, height and f not

# Focal sources (PoseResult.focal_source).
FOCAL_ESTIMATED = "estimated"      # from the images alone
FOCAL_KNOWN = "known"              # CameraModel.focal_px, held fixed
FOCAL_PRIOR = "prior"              # data too weak; CameraModel.focal_px_prior dominates
FOCAL_UNOBSERVABLE = "unobservable"  # data too weak and nothing given: the value is arbitrary
FOCAL_SEARCH = "search"            # paper solver: the search result, no quality measure


@dataclass(frozen=True)
class LampObservation:
    """One identified lamp in one image."""
    lamp_id: int | str
    conic_px: np.ndarray                      # (3, 3) image conic, pixels
    center_world_m: np.ndarray                # (3,) lamp centre, world frame, m
    radius_m: float                           # lamp radius, m
    edge_points_px: np.ndarray | None = None  # (N, 2) undistorted edge points, pixels
    survey_sigma_m: float | None = None       # this lamp's InstallationPrior.position_sigma_m, if known
    tilt_sigma_rad: float | None = None       # this lamp's InstallationPrior.tilt_sigma_rad, if known


@dataclass(frozen=True)
class InstallationPrior:
    """How far the lamps may be from the database: zero-mean Gaussian, 1-sigma per component."""
    position_sigma_m: float = 0.003                     # per axis, world frame, m (tape-measure survey)
    tilt_sigma_rad: float = float(np.radians(0.5))      # per component of the normal's tilt, rad

    @classmethod
    def exact(cls) -> "InstallationPrior":
        """The database is the truth and every lamp faces exactly down."""
        return cls(0.0, 0.0)

    @property
    def is_exact(self) -> bool:
        return self.position_sigma_m <= 0.0 and self.tilt_sigma_rad <= 0.0

    def for_lamp(self, lamp: "LampObservation") -> tuple[float, float]:
        """(position sigma m, tilt sigma rad) of one lamp: its own (from the lamp database)
        where known, this prior's otherwise."""
        return (self.position_sigma_m if lamp.survey_sigma_m is None else float(lamp.survey_sigma_m),
                self.tilt_sigma_rad if lamp.tilt_sigma_rad is None else float(lamp.tilt_sigma_rad))


@dataclass(frozen=True)
class CameraModel:
    """What is known of the camera. Focal lengths in pixels along u."""
    cx: float
    cy: float
    fy_over_fx: float = 1.0
    focal_px: float | None = None             # known: held fixed
    focal_px_prior: float | None = None       # rough value (EXIF, old calibration)
    focal_prior_sigma_rel: float = 0.05       # 1-sigma relative uncertainty of the prior

    @classmethod
    def from_profile(cls, profile, default_prior_sigma_rel: float = 0.05) -> "CameraModel":
        """From any object with cx, cy, fy_over_fx, focal_px and focal_px_prior, the latter a
        number or (mean_px, sigma_px or None) as in receiver.camera.CameraProfile."""
        prior = getattr(profile, "focal_px_prior", None)
        sigma_rel = default_prior_sigma_rel
        if isinstance(prior, (tuple, list)):
            mean, sigma = prior
            if sigma is not None:
                sigma_rel = float(sigma) / float(mean)
            prior = mean
        return cls(cx=float(profile.cx), cy=float(profile.cy),
                   fy_over_fx=float(getattr(profile, "fy_over_fx", 1.0)),
                   focal_px=getattr(profile, "focal_px", None),
                   focal_px_prior=None if prior is None else float(prior), focal_prior_sigma_rel=sigma_rel)


@dataclass
class LampResidual:
    """How well one lamp's edge points fit its projected circle under the final pose."""
    lamp_id: int | str
    rms_px: float
    max_px: float
    n_points: int
    source: str             # "edge_points" or "conic" (points sampled on the input conic)
    # Normalised innovation of the lamp (default solver): its share of the MAP cost beyond its own
    # ellipse fit, (excess Sampson residuals / edge sigma)^2 + (installation offsets / prior sigma)^2;
    # about chi-square with 5 degrees of freedom (or fewer) when the lamp is where the prior says.
    nis: float = float("nan")


@dataclass
class PoseResult:
    status: str
    solver: str
    position_m: np.ndarray                    # (3,) optical centre, world frame, m
    R_world_from_camera: np.ndarray           # (3, 3)
    euler: np.ndarray                         # (pitch, roll, azimuth), rad
    focal_px: float
    focal_source: str
    # Covariance of (x, y, z [m], pitch, roll, azimuth [rad], focal_px [px]); None if not computed.
    covariance: np.ndarray | None = None
    position_sigma_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    euler_sigma_rad: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    focal_sigma_px: float = float("nan")
    lamp_residuals: list[LampResidual] = field(default_factory=list)
    lamp_distance_error_m: float = float("nan")   # max |solved - database| lamp-pair distance
    normal_angle_rad: float = float("nan")        # angle between the two lamp normals at focal_px
    lamps_used: tuple = ()                         # IDs, reference lamp first
    timing_s: dict = field(default_factory=dict)   # "total" and solver-specific stages, s
    message: str = ""


def failed_result(status: str, solver: str, message: str, t0: float) -> PoseResult:
    """A PoseResult without a pose (all NaN)."""
    return PoseResult(status=status, solver=solver, position_m=np.full(3, np.nan),
                      R_world_from_camera=np.full((3, 3), np.nan), euler=np.full(3, np.nan),
                      focal_px=float("nan"), focal_source="none", message=message,
                      timing_s={"total": time.perf_counter() - t0})


def usable_lamps(lamps: list[LampObservation]) -> list[LampObservation]:
    """The lamps whose conic is a real ellipse (a hyperbola, a parabola or an imaginary conic
    cannot be the image of a lamp in front of the camera)."""
    from receiver.conic import is_real_ellipse
    out = []
    for lamp in lamps:
        q = np.asarray(lamp.conic_px, dtype=float)
        if q.shape == (3, 3) and np.all(np.isfinite(q)) and is_real_ellipse(q):
            out.append(lamp)
    return out


def solve_pose(lamps: list[LampObservation], camera: CameraModel, solver: str = "default",
               **options) -> PoseResult:
    """Pose of the camera (world frame) and its focal length from identified lamps.

    ``solver="default"``: closed form + deterministic focal search + joint least squares
    (receiver.pose_default). ``solver="paper"``: the published method (receiver.pose_paper).
    ``options`` go to the chosen solver.
    """
    if solver == "default":
        from receiver.pose_default import solve_pose_default
        return solve_pose_default(lamps, camera, **options)
    if solver == "paper":
        from receiver.pose_paper import solve_pose_paper
        return solve_pose_paper(lamps, camera, **options)
    raise ValueError(f"unknown solver {solver!r} (use 'default' or 'paper')")
