"""Pixels to lamp outlines: image loading and blob detection (detect), sub-pixel ellipse and row
profile (ellipse), both per lamp (measure), annotated output (annotate). May import camera, geometry."""
