"""The default solver under the project's realism (docs/simulation.md): lamps tilted by up to 1 deg
and a database off by a few mm, on rendered 12 MP JPEGs through the whole pipeline (locate).

Each frame gets its own installation draw: the installation prior (receiver.pose.InstallationPrior,
3 mm per axis, 0.5 deg per tilt component) is a statement about installations in general, so the
sigmas are checked over several of them, not over many frames of one (whose errors share one draw).
"""
import cv2
import numpy as np

from receiver.geometry.attitude import wrap_angle
from receiver.eval import common as C
from receiver.eval import focal
from receiver.locate import locate


def test_realistic_installation_gives_fixes_with_honest_sigmas():
    realism = C.Realism()
    z, n_ok, n = [], 0, 0
    for s in range(12):
        inst = C.make_installation(C.PAPER_LAMPS, realism, 100 + s)
        jobs = focal.make_jobs(realism, inst.true_lamps, 100 + s, quick=False)
        job = jobs[16 + 8 * (s % 6)]                  # camera tilted 10, 15, ..., 35 deg, 2 m below
        jpeg, _ = C.render_jpeg(C.Scene(inst, realism), job)
        gray = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
        fix = locate(gray, C.MemoryDB(inst.db_lamps), realism.receiver_profile())
        n += 1
        if fix.status != "ok":
            continue
        n_ok += 1
        err = np.r_[fix.position_m - np.asarray(job.position_m),
                    wrap_angle(fix.euler_rad - np.array([job.pitch, job.roll, job.azimuth])),
                    fix.focal_px - job.focal_px]
        sigma = np.r_[fix.sigma_position_m, fix.sigma_euler_rad, fix.sigma_focal_px]
        z.append(err / sigma)
    # Measured: 12 of 12 frames with a fix (the fixed 1 px / 3 % gates refused about a third).
    assert n_ok >= 10, f"{n_ok}/{n} frames with a fix"
    z = np.array(z)
    rms_all = np.sqrt(np.mean(z ** 2))
    rms_z = np.sqrt(np.mean(z ** 2, axis=0))        # x, y, z, pitch, roll, azimuth, f
    # Measured 1.35 overall, 1.2-1.45 per component (the database-as-truth solver gave 9-70 on
    # scripts/realism_check.py's frames).
    assert 0.5 < rms_all < 2.5, rms_z
    assert np.all(rms_z < 2.5), rms_z


def test_a_fit_that_slides_f_to_where_nothing_fixes_it_is_not_a_fix():
    """third_lamp eval, installation 4, point 31, orientation 1 (three lamps, camera 4.8 deg from
    level, f unknown): the focal search's f passed the unobservable test, then the fit slid f
    to 1247 px (truth 3068) where it has a 86 % sigma, and the frame came out "ok" 1.19 m off.
    The test is now taken at the fitted f too: focal_unobservable."""
    from receiver.eval import calibrated, installations, third_lamp
    s = installations.installation_seeds(0, 10)[4]
    scene = C.paper_scene(s, (C.OURS,), nominal=third_lamp.LAMPS)
    phone = installations.phone_focal_px(scene.realism, s)
    jobs = calibrated.one_frame_per_point(third_lamp.make_jobs(scene, phone, s, False, n_images=1),
                                          third_lamp.N_ORIENTATIONS)
    job = next(j for j in jobs if j.tags["point"] == 31 and j.tags["orientation"] == 1)
    rec = C.run_frame((scene, job))
    ours = rec["variants"][C.OURS]
    assert len(rec["truth"]["in_frame"]) == 3 and not ours["ok"], ours
    assert ours["status"] == "focal_unobservable"


def test_a_fitted_f_that_the_prior_knows_better_is_the_priors():
    """focal eval, installation 4, frame 16 (camera tilted 40 deg, a 5 % focal prior): at the
    focal search's f the images fixed f better than the prior, but the fit moved f to 2815 px
    (truth 3068) where they fix it to 5.01 %, and the frame came out "estimated", 20 cm off.
    The prior's rule is now taken at the fitted f too: the MAP with the prior."""
    from receiver.eval import installations
    s = installations.installation_seeds(0, 10)[4]
    scene = C.paper_scene(s, (C.OURS_PRIOR,))
    jobs = focal.make_jobs(scene.realism, scene.installation.true_lamps, s, False, 10,
                           installations.phone_focal_px(scene.realism, s))
    rec = C.run_frame((scene, jobs[16]))
    ours = rec["variants"][C.OURS_PRIOR]
    assert ours["ok"] and ours["focal_source"] == "prior", ours
    assert abs(ours["focal_px"] / rec["truth"]["focal_px"] - 1) < 0.04
    assert np.linalg.norm(np.subtract(ours["position_m"], rec["truth"]["position_m"])) < 0.10
