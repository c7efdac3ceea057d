"""Pose and focal length from identified lamps: shared types, closed form, the default and paper
solvers, focal calibration over photos. May import receiver.geometry only."""
from receiver.pose.solve import solve_pose
from receiver.pose.types import (FOCAL_ESTIMATED, FOCAL_KNOWN, FOCAL_PRIOR, FOCAL_SEARCH, FOCAL_UNOBSERVABLE,
                                 STATUS_AMBIGUOUS, STATUS_FOCAL_UNOBSERVABLE, STATUS_LAMP_DISTANCE_MISMATCH,
                                 STATUS_NO_SOLUTION, STATUS_OK, STATUS_RESIDUAL_TOO_HIGH, STATUS_TOO_FEW_LAMPS,
                                 CameraModel, InstallationPrior, LampObservation, LampResidual, PoseResult)

__all__ = ["solve_pose", "FOCAL_ESTIMATED", "FOCAL_KNOWN", "FOCAL_PRIOR", "FOCAL_SEARCH", "FOCAL_UNOBSERVABLE",
           "STATUS_AMBIGUOUS", "STATUS_FOCAL_UNOBSERVABLE", "STATUS_LAMP_DISTANCE_MISMATCH", "STATUS_NO_SOLUTION",
           "STATUS_OK", "STATUS_RESIDUAL_TOO_HIGH", "STATUS_TOO_FEW_LAMPS", "CameraModel", "InstallationPrior",
           "LampObservation", "LampResidual", "PoseResult"]
