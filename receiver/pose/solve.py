"""Camera pose and focal length from two or more identified circular lamps: the entry point
``solve_pose`` (its types are in receiver.pose.types).

API (frames and angles: docs/conventions.md)::

    from receiver.pose import LampObservation, CameraModel, solve_pose
    lamps = [LampObservation(lamp_id=7, conic_px=Q7, center_world_m=(0, 0, 2.5), radius_m=0.0875,
                             edge_points_px=pts7),          # edge points optional, (N, 2) undistorted
             LampObservation(lamp_id=9, conic_px=Q9, center_world_m=(0.6, 0, 2.5), radius_m=0.0875)]
    camera = CameraModel(cx=2015.5, cy=1511.5, fy_over_fx=1.0,
                         focal_px=None,            # known focal length (px) -> used as is
                         focal_px_prior=3000.0)    # rough focal length (px, e.g. EXIF) -> fallback
    # or CameraModel.from_profile(a receiver.camera.profile.CameraProfile); a measure.py fit maps to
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

Output ``PoseResult`` (receiver.pose.types): ``status`` is "ok" or one of the STATUS_* codes there; a
non-"ok" result still carries the best pose found (for diagnostics) but must not be used as a fix.
"""
from __future__ import annotations

from receiver.pose.default import solve_pose_default
from receiver.pose.paper import solve_pose_paper
from receiver.pose.types import CameraModel, LampObservation, PoseResult


def solve_pose(lamps: list[LampObservation], camera: CameraModel, solver: str = "default",
               **options) -> PoseResult:
    """Pose of the camera (world frame) and its focal length from identified lamps.

    ``solver="default"``: closed form + deterministic focal search + joint least squares
    (receiver.pose.default). ``solver="paper"``: the published method (receiver.pose.paper).
    ``options`` go to the chosen solver.
    """
    if solver == "default":
        return solve_pose_default(lamps, camera, **options)
    if solver == "paper":
        return solve_pose_paper(lamps, camera, **options)
    raise ValueError(f"unknown solver {solver!r} (use 'default' or 'paper')")
