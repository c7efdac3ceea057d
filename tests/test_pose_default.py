"""The default solver: exact conics, fronto-parallel, database checks, noise vs covariance."""
import numpy as np
import pytest

from receiver.geometry.attitude import euler_from_rotation, rotation_from_euler, wrap_angle
from receiver.pose import CameraModel, InstallationPrior, LampObservation, solve_pose
from receiver.pose.synthetic import camera_for, make_scene, random_scene, with_edge_points


def _errors(result, scene):
    e_pos = np.abs(result.position_m - scene.position_m)
    e_ang = np.abs(wrap_angle(result.euler - euler_from_rotation(scene.R_world_from_camera)))
    return e_pos, e_ang, abs(result.focal_px / scene.focal_px - 1.0)


def _moved(lamps, index, centre):
    return [LampObservation(l.lamp_id, l.conic_px, np.asarray(centre, float) if k == index else l.center_world_m,
                            l.radius_m, l.edge_points_px) for k, l in enumerate(lamps)]


@pytest.mark.parametrize("refine", [True, False])
def test_exact_conics_recover_pose_and_focal_over_tilts(refine):
    rng = np.random.default_rng(11)
    tilts = []
    for _ in range(25):
        scene = random_scene(rng)
        tilts.append(np.degrees(np.arccos(scene.R_world_from_camera[2, 2])))
        r = solve_pose(scene.lamps, camera_for(scene), refine=refine)
        e_pos, e_ang, e_f = _errors(r, scene)
        assert r.status == "ok" and r.focal_source == "estimated"
        assert e_pos.max() < 1e-6 and e_ang.max() < 1e-6 and e_f < 1e-6
        assert r.lamp_distance_error_m < 1e-6 and r.normal_angle_rad < 1e-6
        assert all(res.rms_px < 1e-3 for res in r.lamp_residuals)
    assert min(tilts) < 15 and max(tilts) > 35          # the set spans the 5-45 deg range


@pytest.mark.parametrize("tilt_deg", [5.0, 45.0])
def test_exact_conics_at_the_tilt_limits(tilt_deg):
    rng = np.random.default_rng(int(tilt_deg))
    for _ in range(5):
        scene = random_scene(rng, tilt_range_rad=(np.radians(tilt_deg - 0.01), np.radians(tilt_deg)))
        r = solve_pose(scene.lamps, camera_for(scene))
        e_pos, e_ang, e_f = _errors(r, scene)
        assert r.status == "ok" and e_pos.max() < 1e-6 and e_ang.max() < 1e-6 and e_f < 1e-6


def test_second_focal_solution_is_rejected_by_the_database():
    # Lamps far off-axis (outside this image, but the conics are exact): the normals also agree
    # at a second, wrong focal length; only the lamp distance tells the two apart.
    R = rotation_from_euler(np.radians(27), np.radians(36), 0.4)
    scene = make_scene([0.25, 0.2, 0.5], R, 2950.0)
    r = solve_pose(scene.lamps, camera_for(scene))
    e_pos, e_ang, e_f = _errors(r, scene)
    assert r.status == "ok" and e_pos.max() < 1e-6 and e_ang.max() < 1e-6 and e_f < 1e-6


def test_known_focal_length_is_used_as_is():
    scene = random_scene(np.random.default_rng(5))
    r = solve_pose(scene.lamps, camera_for(scene, focal_px=scene.focal_px))
    e_pos, e_ang, _ = _errors(r, scene)
    assert r.status == "ok" and r.focal_source == "known" and r.focal_px == scene.focal_px
    assert e_pos.max() < 1e-6 and e_ang.max() < 1e-6 and r.focal_sigma_px == 0.0


def test_non_square_pixels():
    R = rotation_from_euler(0.3, -0.15, 2.0)
    scene = make_scene([0.9, -0.4, 0.45], R, 3050.0, fy_over_fx=1.03)
    r = solve_pose(scene.lamps, camera_for(scene))
    e_pos, e_ang, e_f = _errors(r, scene)
    assert r.status == "ok" and e_pos.max() < 1e-6 and e_ang.max() < 1e-6 and e_f < 1e-6


def _fronto_scene():
    return make_scene([0.2, 0.3, 0.5], rotation_from_euler(0.0, 0.0, 0.7), 3100.0)


def test_fronto_parallel_without_focal_says_unobservable():
    scene = _fronto_scene()
    r = solve_pose(scene.lamps, camera_for(scene))
    assert r.status == "focal_unobservable" and r.focal_source == "unobservable"
    assert r.focal_sigma_px > 0.1 * r.focal_px
    # The image is a scaled copy of the ceiling: horizontal position and attitude are still exact.
    e_pos, e_ang, _ = _errors(r, scene)
    assert e_pos[:2].max() < 1e-6 and e_ang.max() < 1e-6
    assert r.position_sigma_m[2] > 0.1                  # and the height is reported as unknown


def test_fronto_parallel_with_known_focal_is_exact():
    scene = _fronto_scene()
    r = solve_pose(scene.lamps, camera_for(scene, focal_px=3100.0, focal_px_prior=2900.0))
    e_pos, e_ang, _ = _errors(r, scene)
    assert r.status == "ok" and r.focal_source == "known" and e_pos.max() < 1e-6 and e_ang.max() < 1e-6


@pytest.mark.parametrize("noise", [False, True])
def test_fronto_parallel_with_prior_uses_it(noise):
    scene = _fronto_scene()
    lamps = with_edge_points(scene, np.random.default_rng(8), 200, 0.3) if noise else scene.lamps
    prior = 3000.0                                      # 3 % off the true 3100 px
    r = solve_pose(lamps, camera_for(scene, focal_px_prior=prior, focal_prior_sigma_rel=0.05))
    assert r.status == "ok" and r.focal_source == "prior"
    assert abs(r.focal_px - prior) < 0.01 * prior
    e_pos, e_ang, _ = _errors(r, scene)
    # Horizontal: a few mm, as the covariance says (f hardly matters for it here).
    assert e_pos[:2].max() < 0.01 and np.all(e_pos[:2] < 4 * r.position_sigma_m[:2])
    assert abs(r.position_m[2] - scene.position_m[2]) < 3 * r.position_sigma_m[2]
    assert e_ang.max() < np.radians(0.2)


def test_tilted_with_prior_trusts_the_data():
    scene = make_scene([0.8, -0.6, 0.5], rotation_from_euler(0.35, 0.2, -1.0), 3200.0)
    r = solve_pose(scene.lamps, camera_for(scene, focal_px_prior=3000.0))
    e_pos, _, e_f = _errors(r, scene)
    assert r.status == "ok" and r.focal_source == "estimated" and e_f < 1e-6 and e_pos.max() < 1e-6


@pytest.mark.parametrize("prior_factor", [0.5, 1.6])
def test_a_bad_prior_does_not_hurt_when_the_data_fix_f(prior_factor):
    scene = make_scene([0.8, -0.6, 0.5], rotation_from_euler(0.35, 0.2, -1.0), 3200.0)
    r = solve_pose(scene.lamps, camera_for(scene, focal_px_prior=prior_factor * 3200.0))
    e_pos, _, e_f = _errors(r, scene)
    assert r.status == "ok" and r.focal_source == "estimated" and e_f < 1e-6 and e_pos.max() < 1e-6


@pytest.mark.parametrize("moved_to", [[0.75, 0.0, 2.5], [0.65, 0.0, 2.5], [1.2, 0.0, 2.5]])
def test_wrong_lamp_position_gives_distance_mismatch(moved_to):
    scene = make_scene([0.2, 0.3, 0.5], rotation_from_euler(0.3, -0.2, 0.7), 3100.0)
    r = solve_pose(_moved(scene.lamps, 1, moved_to), camera_for(scene))
    assert r.status == "lamp_distance_mismatch"
    assert abs(r.lamp_distance_error_m - (np.linalg.norm(moved_to[:2]) - 0.6)) < 1e-6


def test_swapped_ids_among_three_lamps_are_caught():
    centres = [np.array([0.0, 0.0, 2.5]), np.array([0.6, 0.0, 2.5]), np.array([0.0, 0.6, 2.5])]
    scene = make_scene([0.2, 0.3, 0.5], rotation_from_euler(0.3, -0.2, 0.7), 3100.0, centres_m=centres)
    ok = solve_pose(scene.lamps, camera_for(scene))
    assert ok.status == "ok" and np.abs(ok.position_m - scene.position_m).max() < 1e-6
    # Lamps 2 and 3 swap database entries: every pair distance still matches (0.6, 0.6, 0.85 m),
    # but no rotation maps the image onto the mirrored layout.
    lamps = _moved(_moved(scene.lamps, 1, centres[2]), 2, centres[1])
    r = solve_pose(lamps, camera_for(scene))
    assert r.status == "residual_too_high"
    # A third lamp moved 10 cm is caught by the distances.
    r = solve_pose(_moved(scene.lamps, 2, [0.1, 0.6, 2.5]), camera_for(scene))
    assert r.status == "lamp_distance_mismatch"


def test_lamp_at_a_different_height_is_caught_by_the_residuals():
    # 10 cm higher changes the pair distance by only 8 mm (within the distance test's
    # tolerance): the per-lamp innovation test must be what rejects it (measured NIS 54.6 and
    # 22.8 against the 25.7 gate of chi-square 5 dof at the default 1e-4).
    from scipy.stats import chi2
    scene = make_scene([0.2, 0.3, 0.5], rotation_from_euler(0.3, -0.2, 0.7), 3100.0)
    r = solve_pose(_moved(scene.lamps, 1, [0.6, 0.0, 2.6]), camera_for(scene))
    assert r.status == "residual_too_high", (r.status, r.message)
    assert 0.004 < r.lamp_distance_error_m < 0.012
    worst = max(r.lamp_residuals, key=lambda res: res.nis)
    assert worst.nis > 1.5 * chi2.isf(1e-4, 5)
    assert f"lamp {worst.lamp_id}: normalised innovation {worst.nis:.1f} > {chi2.isf(1e-4, 5):.1f}" in r.message


def test_per_lamp_gate_is_the_chi_square_5_dof_quantile():
    # Three lamps, 0.2 px edges, lamp 2 surveyed 3 cm too low: its normalised innovation v
    # (measured 14.7) is fixed by the data, whatever false_alarm says.  The gate must sit at
    # chi2.isf(false_alarm, 5) (the installation's 5 offsets per lamp): a false alarm that
    # puts that quantile 10 % above v passes, 10 % below rejects, and the message quotes the
    # quantile.  With 3 dof the first one would already reject (gate 12.3 < 14.7).
    from scipy.stats import chi2
    centres = [np.array([0.0, 0.0, 2.5]), np.array([0.6, 0.0, 2.5]), np.array([0.0, 0.6, 2.5])]
    scene = make_scene([0.2, 0.3, 0.5], rotation_from_euler(0.3, -0.2, 0.7), 3100.0, centres_m=centres)
    lamps = with_edge_points(scene, np.random.default_rng(3), 200, 0.2)
    lamps = _moved(lamps, 1, centres[1] + [0.0, 0.0, 0.03])
    nis = [res.nis for res in solve_pose(lamps, camera_for(scene)).lamp_residuals]
    v = max(nis)
    assert 10 < v < 20 and np.argmax(nis) == 1                   # the moved lamp, measured 14.7
    passes = chi2.sf(1.1 * v, 5)                                 # ~6e-3
    r = solve_pose(lamps, camera_for(scene), false_alarm=passes)
    assert r.status == "ok", r.message
    assert [res.nis for res in r.lamp_residuals] == pytest.approx(nis, rel=1e-6)
    assert chi2.isf(passes, 3) < v            # (so the test tells 5 dof from 3)
    rejects = chi2.sf(0.9 * v, 5)
    r = solve_pose(lamps, camera_for(scene), false_alarm=rejects)
    assert r.status == "residual_too_high"
    assert f"lamp 2: normalised innovation {v:.1f} > {0.9 * v:.1f}" in r.message


def test_a_conic_that_is_not_an_ellipse_is_left_out():
    centres = [np.array([0.0, 0.0, 2.5]), np.array([0.6, 0.0, 2.5]), np.array([0.0, 0.6, 2.5])]
    scene = make_scene([0.2, 0.3, 0.5], rotation_from_euler(0.3, -0.2, 0.7), 3100.0, centres_m=centres)
    hyperbola = np.diag([1.0, -1.0, 1.0])
    lamps = [scene.lamps[0], LampObservation(9, hyperbola, np.array([1.0, 1.0, 2.5]), 0.0875)] + scene.lamps[1:]
    r = solve_pose(lamps, camera_for(scene))
    assert r.status == "ok" and 9 not in r.lamps_used
    assert np.abs(r.position_m - scene.position_m).max() < 1e-6
    assert solve_pose(lamps[:2], camera_for(scene)).status == "too_few_lamps"


def test_too_few_lamps():
    scene = random_scene(np.random.default_rng(1))
    r = solve_pose(scene.lamps[:1], camera_for(scene))
    assert r.status == "too_few_lamps" and np.all(np.isnan(r.position_m))


def test_noisy_edge_points_errors_match_the_covariance():
    rng = np.random.default_rng(2024)
    z, pos_err = [], []
    for _ in range(40):
        scene = random_scene(rng, tilt_range_rad=(np.radians(10), np.radians(45)))
        # The synthetic lamps are exactly where the database says: tell the solver so, and its
        # covariance is the image noise alone (the default prior would add mm and 0.5 deg).
        r = solve_pose(with_edge_points(scene, rng, 200, 0.3), camera_for(scene),
                       installation=InstallationPrior.exact())
        assert r.status == "ok" and r.focal_source == "estimated"
        e_pos = r.position_m - scene.position_m
        e_ang = wrap_angle(r.euler - euler_from_rotation(scene.R_world_from_camera))
        z.append(np.r_[e_pos / r.position_sigma_m, e_ang / r.euler_sigma_rad,
                       (r.focal_px - scene.focal_px) / r.focal_sigma_px])
        pos_err.append(np.linalg.norm(e_pos))
        # Residuals are the injected noise level.
        assert all(0.2 < res.rms_px < 0.4 and res.source == "edge_points" for res in r.lamp_residuals)
    rms_z = np.sqrt(np.mean(np.square(z), axis=0))
    assert np.all((rms_z > 0.6) & (rms_z < 1.6)), rms_z
    assert np.median(pos_err) < 0.02
    # The covariance is a real covariance: symmetric, positive definite.
    assert np.allclose(r.covariance, r.covariance.T) and np.all(np.linalg.eigvalsh(r.covariance) > 0)


def test_camera_model_from_a_profile():
    class Profile:                              # the fields of receiver.camera.profile.CameraProfile
        cx, cy, fy_over_fx, focal_px, focal_px_prior = 2015.5, 1511.5, 1.01, None, (3000.0, 90.0)
    cam = CameraModel.from_profile(Profile())
    assert (cam.cx, cam.cy, cam.fy_over_fx, cam.focal_px) == (2015.5, 1511.5, 1.01, None)
    assert cam.focal_px_prior == 3000.0 and np.isclose(cam.focal_prior_sigma_rel, 0.03)


def test_solver_name_is_checked():
    scene = random_scene(np.random.default_rng(1))
    with pytest.raises(ValueError):
        solve_pose(scene.lamps, CameraModel(cx=0, cy=0), solver="nope")


def test_sigmas_are_honest_on_simulated_jpegs():
    """On rendered 12 MP JPEGs (the paper's pair 2 m above, f unknown) the reported sigmas match
    the actual errors: RMS error / sigma near 1 per component over a fixed set of frames
    (measured 0.95 overall).  Before the outline fit sampled its levels along the edge normal and
    extrapolated them to the edge, a shape and size bias of 0.02-0.04 px made it 2.4
    (scripts/calibrate_sigma.py: 2-3.5 per component over 36 frames)."""
    import cv2

    from receiver.camera.profile import default_profile
    from receiver.image.measure import measure_lamps
    from receiver.simulate import SimLamp, lamp_geometry, render

    prof = default_profile()
    lamps = [SimLamp(17, (0.0, 0.0, 2.5)), SimLamp(42, (0.6, 0.0, 2.5))]
    rng = np.random.default_rng(3)
    z, pos_err = [], []
    while len(z) < 10:
        f = rng.uniform(2800.0, 3300.0)
        pos = np.array([rng.uniform(-1.2, 1.8), rng.uniform(-1.5, 1.5), 0.5])
        angles = np.r_[np.radians(rng.uniform(-45.0, 45.0, 2)), rng.uniform(-np.pi, np.pi)]
        R = rotation_from_euler(*angles)
        geo = [lamp_geometry(lamp, prof.K(f), pos, R) for lamp in lamps]
        # both lamps whole in the frame, 20 px from the border
        if any(g is None or not (max(g["axes"]) + 20 < g["centre"][0] < prof.width - max(g["axes"]) - 20
                                 and max(g["axes"]) + 20 < g["centre"][1] < prof.height - max(g["axes"]) - 20)
               for g in geo):
            continue
        img, _ = render(lamps, prof, f, pos, R, seed=int(rng.integers(0, 2 ** 31 - 1)))
        gray = cv2.imdecode(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1], cv2.IMREAD_GRAYSCALE)
        fits = [m.fit for m in measure_lamps(gray, prof)]
        obs = []
        for lamp, g in zip(lamps, geo):        # match by image centre: the ID decoder is not under test
            fit = min(fits, key=lambda fit: np.linalg.norm(fit.centre_px - g["centre"]))
            obs.append(LampObservation(lamp.lamp_id, fit.conic, np.array(lamp.centre_m), lamp.radius_m,
                                       fit.edge_points_px))
        # Level lamps at their database places (SimLamp defaults): an exact installation.
        r = solve_pose(obs, CameraModel.from_profile(prof), installation=InstallationPrior.exact())
        assert r.status == "ok" and r.focal_source == "estimated"
        e_ang = wrap_angle(r.euler - angles)
        z.append(np.r_[(r.position_m - pos) / r.position_sigma_m, e_ang / r.euler_sigma_rad,
                       (r.focal_px - f) / r.focal_sigma_px])
        pos_err.append(np.linalg.norm(r.position_m - pos))
    z = np.array(z)
    rms_all = np.sqrt(np.mean(z ** 2))
    rms_z = np.sqrt(np.mean(z ** 2, axis=0))
    assert 0.5 < rms_all < 2.0, rms_z
    assert np.all(rms_z < 2.5), rms_z                  # x, y, z, pitch, roll, azimuth, f
    assert np.median(pos_err) < 0.003                  # m; ~1 mm measured


def test_euler_jacobian_matches_finite_differences():
    # The reported angle sigmas go through this derivative; near-vertical and strongly
    # tilted cameras alike.
    from receiver.pose.default import _euler_jacobian
    from receiver.pose.refine import rotvec_matrices
    rng = np.random.default_rng(3)
    for angles in [(0.0, 0.0, 0.0), *rng.uniform(-0.8, 0.8, (6, 3))]:
        R0 = rotation_from_euler(*angles)
        h = 1e-6
        numeric = np.column_stack([wrap_angle(euler_from_rotation(R) - euler_from_rotation(R0)) / h
                                   for R in rotvec_matrices(h * np.eye(3)) @ R0])
        assert np.allclose(_euler_jacobian(R0), numeric, atol=2e-6)


def test_focal_search_stops_at_the_end_of_its_range(monkeypatch):
    # A pair whose normals only agree better toward the end of the range (near level): the
    # polish must stop there instead of spending its whole budget against the bound.
    import receiver.pose.default as pd
    calls = []
    original = pd.ClosedForm.pair_normals
    monkeypatch.setattr(pd.ClosedForm, "pair_normals", lambda self, f: calls.append(1) or original(self, f))
    scene = make_scene([0.3, 0.05, 0.5], rotation_from_euler(np.radians(0.3), 0.0, 0.4), 3000.0)
    closed = pd.ClosedForm(scene.lamps, camera_for(scene), (0, 1))
    lo, hi = np.log(1000.0), np.log(9000.0)
    x = closed.minimise(lo, 0.0365, lo, hi, tol=1e-8)
    calls_polish = len(calls)
    at_end = [closed.angles(f).min() for f in np.exp([lo, lo + 1e-3])]
    assert at_end[1] > at_end[0]                     # the set-up: the minimum lies beyond the end
    assert x == lo and calls_polish <= 3             # (it took 30 before)


def test_covariance_keeps_prior_held_directions():
    # Whitened curvatures spanning 1e12 (sub-pixel data, a soft prior): the inverse must be
    # exact in the weak direction too (a floor at 1e-12 of the largest eigenvalue halved its
    # sigma); a direction nothing constrains gets a huge variance.
    from receiver.pose.refine import covariance
    rng = np.random.default_rng(4)
    stiff = rng.normal(size=(10, 4)) * 3e5                   # curvatures ~1e12, as 0.05 px edges give
    stiff[:, 3] = stiff[:, 0] + stiff[:, 1]                  # column 3: a combination ...
    prior = np.diag([0.0, 0.0, 0.0, 1.0])                    # ... held only by its prior
    jac = np.vstack([stiff, prior])
    u, s, vt = np.linalg.svd(jac, full_matrices=False)
    exact = (vt.T / s ** 2) @ vt
    assert np.allclose(np.sqrt(np.diag(covariance(jac, 1.0))), np.sqrt(np.diag(exact)), rtol=1e-9)
    free = np.hstack([jac, np.zeros((len(jac), 1))])         # a parameter nothing constrains
    assert covariance(free, 1.0)[4, 4] > 1e6 * exact.max()


@pytest.mark.parametrize("seed", [10, 53, 55])
def test_a_prior_takes_over_when_the_profile_runs_off(seed):
    # Near level with the lamps tilted by ~0.6 deg: the covariance at the search's f looks
    # better than the 5 % prior, but the profile then only falls toward the end of the range.
    # With a prior at hand that is a prior fix, not "focal_unobservable" (as these were).
    from receiver.geometry.conic import circle_conic
    from receiver.pose.projection import sample_conic_points
    from receiver.pose.synthetic import CX, CY
    rng = np.random.default_rng(seed)
    scene = random_scene(rng, tilt_range_rad=(np.radians(2), np.radians(7)))
    K = np.array([[scene.focal_px, 0, CX], [0, scene.focal_px, CY], [0, 0, 1.0]])
    r_cw = scene.R_world_from_camera.T
    lamps = []
    for lamp in scene.lamps:
        tilt, direction = np.radians(0.8) * rng.uniform(0.5, 1.0), rng.uniform(0, 2 * np.pi)
        normal = [np.sin(tilt) * np.cos(direction), np.sin(tilt) * np.sin(direction), -np.cos(tilt)]
        q = circle_conic(r_cw @ (lamp.center_world_m - scene.position_m), r_cw @ normal, lamp.radius_m, K)
        points = sample_conic_points(q, 200) + rng.normal(0, 0.05, (200, 2))
        lamps.append(LampObservation(lamp.lamp_id, q, lamp.center_world_m, lamp.radius_m, points))
    r = solve_pose(lamps, camera_for(scene, focal_px_prior=scene.focal_px * 1.02))
    assert r.status == "ok" and r.focal_source == "prior"
    assert abs(r.focal_px / scene.focal_px - 1) < 0.05
