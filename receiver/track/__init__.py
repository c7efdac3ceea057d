"""Tracking over a stream of frames: one camera's track and its focal length, frame by frame.

    tracker  Tracker: each frame through receiver.locate, gated against the track, fused
    filter   constant-velocity Kalman filter and RTS smoother
    focal    the focal length learned from the stream's tilted frames
    motion   the camera's motion during one frame's readout, undone on the lamps' edge points
    source   frames from a video file or image files, with their times
"""
from .tracker import TrackedFrame, Tracker

__all__ = ["Tracker", "TrackedFrame"]
