"""Geometry shared by every stage: conics and ellipses (conic), rotations and Euler angles (attitude).
Imports no other receiver module."""
