"""What is known of the camera: its profile (profile: size, principal point, row time, readout) and
what a JPEG's EXIF says (exif). May import receiver.geometry."""
