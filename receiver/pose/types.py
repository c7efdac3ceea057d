"""Types every pose solver shares: the lamps it is given (LampObservation), the camera
(CameraModel), the installation prior, the result (PoseResult) and its status codes.

The API that uses them: receiver.pose.solve (``solve_pose``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from receiver.geometry.conic import is_real_ellipse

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

    def offset_sigmas(self, lamp: "LampObservation") -> np.ndarray:
        """(5,) 1-sigma of one lamp's installation offsets as receiver.pose.refine orders them:
        centre offset (3, m, world), tilt (2, rad)."""
        survey, tilt = self.for_lamp(lamp)
        return np.array([survey, survey, survey, tilt, tilt])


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
        number or (mean_px, sigma_px or None) as in receiver.camera.profile.CameraProfile."""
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
    out = []
    for lamp in lamps:
        q = np.asarray(lamp.conic_px, dtype=float)
        if q.shape == (3, 3) and np.all(np.isfinite(q)) and is_real_ellipse(q):
            out.append(lamp)
    return out
