"""The camera side of VLP: one photo's pixels -> blobs -> (ellipse, ID) -> lamps from the database -> pose.

Subpackages by stage, lowest first; a module imports only from its own stage or lower ones:

    native      builds and loads the C kernels beside the modules that use them (no other receiver module)
    geometry/   conics, Sampson distances, rotations and Euler angles  (native)
    camera/     the camera profile and EXIF                     (geometry)
    signal/     OOK protocol, rolling-shutter model, ID decoder, VCD  (nothing above)
    lampdb      the ID-location database (SQLite)               (nothing above)
    image/      loading, blob detection, sub-pixel ellipse, row profiles, annotation  (camera, geometry, native)
    pose/       pose and focal length from identified lamps: closed form, solvers, calibration  (geometry, native)
    readout     a frame's stripe direction and tone (readout axis, row time from a known tone)  (image, signal)
    locate      one photo -> one fix: the stages above in order (all of the above)
    track/      a stream of frames -> a track: filter, smoother, f from the stream, readout motion  (locate and below)
    simulate    synthetic photos with ground truth              (signal, camera, geometry)
    walk        walks under the lamps as video, with per-frame truth  (simulate and below)
    eval/       the paper's experiments on simulated frames     (all of the above)
    cli/        the `vlp` command, one module per subcommand    (everything)
"""
