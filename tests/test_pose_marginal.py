"""The marginalised MAP (receiver.pose.marginal) against the full joint MAP over pose and every
lamp's installation offsets (receiver.pose.refine), on the same lamps."""
import numpy as np
import pytest

from receiver.geometry.conic import circle_conic
from receiver.pose import InstallationPrior, LampObservation, solve_pose
from receiver.pose.default import edge_noise_variance
from receiver.pose.projection import sample_conic_points
from receiver.pose.refine import N_LAMP, N_POSE, EllipseSummaryModel, FocalProfile, refine, rotvec_from_matrix
from receiver.pose.synthetic import CX, CY, camera_for, random_scene


# A tight installation (1 mm, 0.2 deg) and 0.3 px edges: the ellipses' own noise is then a
# sizeable part of each lamp's covariance S, so a wrong propagation through the closed form shows.
INSTALLATION = InstallationPrior(0.001, np.radians(0.2))


def _installed_lamps(rng, tilt_range_rad, n_lamps=2, noise_px=0.3, installation=INSTALLATION):
    """A scene whose lamps are tilted and off the database as ``installation`` says, seen with
    200 edge points of ``noise_px`` each."""
    scene = random_scene(rng, tilt_range_rad=tilt_range_rad)
    K = np.array([[scene.focal_px, 0, CX], [0, scene.focal_px, CY], [0, 0, 1.0]])
    r_cw = scene.R_world_from_camera.T
    lamps = []
    for lamp in scene.lamps[:n_lamps]:
        tilt, direction = installation.tilt_sigma_rad * rng.rayleigh(), rng.uniform(0, 2 * np.pi)
        normal = [np.sin(tilt) * np.cos(direction), np.sin(tilt) * np.sin(direction), -np.cos(tilt)]
        true_centre = lamp.center_world_m + rng.normal(0, installation.position_sigma_m, 3)
        q = circle_conic(r_cw @ (true_centre - scene.position_m), r_cw @ normal, lamp.radius_m, K)
        points = sample_conic_points(q, 200) + rng.normal(0, noise_px, (200, 2))
        lamps.append(LampObservation(lamp.lamp_id, q, lamp.center_world_m, lamp.radius_m, points))
    return scene, lamps


def _full_map_at(lamps, camera, result):
    """The full MAP (pose + 5 offsets per lamp, INSTALLATION) at the focal length of
    ``result``, started from its pose with zero offsets: (fit, model, profile, data sigma px)."""
    points = [l.edge_points_px for l in lamps]
    model = EllipseSummaryModel([l.center_world_m for l in lamps], [l.radius_m for l in lamps], points,
                                [l.conic_px for l in lamps], camera.cx, camera.cy, camera.fy_over_fx,
                                result.R_world_from_camera, nuisance=True)
    data_sigma = np.sqrt(edge_noise_variance(model.own_residuals, ["edge_points"] * len(lamps), 0.3))
    n = model.n_params
    free = np.ones(n, bool)
    prior_mean, prior_sigma = np.zeros(n), np.full(n, np.inf)
    prior_sigma[N_POSE:] = np.tile([INSTALLATION.position_sigma_m] * 3 + [INSTALLATION.tilt_sigma_rad] * 2, len(lamps))
    x0 = np.zeros(n)
    x0[:3], x0[6] = result.position_m, np.log(result.focal_px)
    profile = FocalProfile(model, lambda logf, base: x0, free, data_sigma, prior_mean, prior_sigma,
                           max_iterations=100)
    hold = np.zeros(n, bool)
    hold[6] = True
    fit = refine(model, x0, free, data_sigma, prior_mean, prior_sigma, max_iterations=100, hold=hold)
    return fit, model, profile, data_sigma


@pytest.mark.parametrize("seed", range(6))
def test_the_marginalised_fit_is_the_full_map(seed):
    # Same pose, same focal length (the full MAP's profile is flat there) and the same per-lamp
    # innovations, to a small fraction of their sigmas.
    rng = np.random.default_rng(seed)
    scene, lamps = _installed_lamps(rng, (np.radians(10), np.radians(40)), n_lamps=2 + seed % 2)
    cam = camera_for(scene)
    r = solve_pose(lamps, cam, installation=INSTALLATION)
    assert r.status == "ok" and r.focal_source == "estimated"
    fit, model, profile, data_sigma = _full_map_at(lamps, cam, r)
    R_full = model.rotations(fit.x[None])[0]
    sigma_pos = r.position_sigma_m
    assert np.all(np.abs(fit.x[:3] - r.position_m) < 0.05 * sigma_pos)
    turn = np.linalg.norm(rotvec_from_matrix(R_full @ r.R_world_from_camera.T))
    assert turn < 0.05 * r.euler_sigma_rad.min()
    slope, curvature = profile.derivatives(fit)
    sigma_logf = np.sqrt(2.0 / curvature)
    assert abs(slope / curvature) < 0.05 * sigma_logf           # the full MAP's f is within 0.05 sigma
    assert sigma_logf == pytest.approx(r.focal_sigma_px / r.focal_px, rel=0.05)
    for k, lamp in enumerate(r.lamp_residuals):
        offsets = fit.prior_residuals[N_POSE + N_LAMP * k:N_POSE + N_LAMP * (k + 1)]
        nis_full = float(fit.lamp_residuals[k] @ fit.lamp_residuals[k]) / data_sigma ** 2 + offsets @ offsets
        assert lamp.nis == pytest.approx(nis_full, rel=0.02, abs=0.02)


def test_a_fixed_focal_fit_starts_at_its_minimum(monkeypatch):
    # The weighted alignment of the closed form's lamps is the fixed-f MAP up to the ellipses'
    # noise, which is small against a real installation's: no Gauss-Newton step is needed.
    import receiver.pose.marginal as pm
    steps = []
    original = pm.LampAlignment.state
    monkeypatch.setattr(pm.LampAlignment, "state", lambda self, R, t, logf: steps.append(logf) or original(self, R, t, logf))
    rng = np.random.default_rng(77)
    for _ in range(6):
        scene, lamps = _installed_lamps(rng, (np.radians(15), np.radians(40)), noise_px=0.1,
                                        installation=InstallationPrior())
        steps.clear()
        r = solve_pose(lamps, camera_for(scene, focal_px=scene.focal_px))
        assert r.status == "ok"
        assert len(steps) == 1                          # the start itself; the fit is converged there


def test_the_edge_summary_is_the_points_sampson_cost_to_second_order():
    """summarise_edge_points (C): near its ellipse g the points' sum of squared Sampson distances
    to any ellipse g' is |own|^2 + |R (g' - g)|^2, and g is that sum's minimum."""
    from receiver.image.ellipse import fit_ellipse_direct, sampson_distance
    from receiver.pose.refine import conics_from_coordinates, summarise_edge_points
    rng = np.random.default_rng(5)
    t = rng.uniform(0, 2 * np.pi, 300)
    pts = np.column_stack([2100 + 80 * np.cos(t), 1500 + 50 * np.sin(t)])
    pts = pts @ np.array([[np.cos(0.4), np.sin(0.4)], [-np.sin(0.4), np.cos(0.4)]]) + rng.normal(0, 0.2, pts.shape)
    g, R, own = summarise_edge_points(pts, fit_ellipse_direct(pts))
    assert np.allclose(R, np.triu(R)) and np.all(np.diag(R) > 0)

    def cost(g2):
        return float(np.sum(sampson_distance(conics_from_coordinates(g2), pts) ** 2))

    assert cost(g) == pytest.approx(own @ own, rel=1e-4)
    for _ in range(5):
        d = rng.normal(0, 1, 5) * np.array([0.05, 0.05, 5.0, 5.0, 5.0])     # px, px^2
        model = float(np.sum((R @ d) ** 2))
        # the rise both ways is the model's (no linear term: g is the minimum)
        assert cost(g + d) - cost(g) == pytest.approx(model, rel=0.05)
        assert cost(g - d) - cost(g) == pytest.approx(model, rel=0.05)


def _alignment_cost(R, t, centres_c, normals_c, centres_w, w_centre, w_normal):
    return float(np.sum(w_centre * np.sum((centres_c @ R.T + t - centres_w) ** 2, axis=1))
                 + np.sum(w_normal * np.sum((normals_c @ R.T - [0.0, 0.0, -1.0]) ** 2, axis=1)))


def test_the_weighted_alignment_is_the_best_rotation_and_exact_on_exact_lamps():
    from scipy.spatial.transform import Rotation
    from receiver.pose.marginal import weighted_alignment
    rng = np.random.default_rng(4)
    for k in range(200):
        m = 2 + k % 4
        R0 = Rotation.random(random_state=k).as_matrix()
        p0 = rng.normal(0.0, 2.0, 3)
        centres_w = np.column_stack([rng.normal(0.0, 3.0, (m, 2)), np.full(m, 3.0)])
        centres_c = (centres_w - p0) @ R0                      # R0^T (C - p0), camera frame
        normals_c = np.tile(R0.T @ [0.0, 0.0, -1.0], (m, 1))
        w_centre, w_normal = rng.uniform(0.5, 2.0, m), rng.uniform(0.5, 2.0, m)
        R, t = weighted_alignment(centres_c, normals_c, centres_w, w_centre, w_normal)
        assert np.allclose(R, R0, atol=1e-12) and np.allclose(t, p0, atol=1e-11)
        # with noise: a rotation, and no rotation near it does better
        noisy_c = centres_c + rng.normal(0.0, 0.3, (m, 3))
        noisy_n = normals_c + rng.normal(0.0, 0.3, (m, 3))
        R, t = weighted_alignment(noisy_c, noisy_n, centres_w, w_centre, w_normal)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-13) and np.linalg.det(R) == pytest.approx(1.0, abs=1e-13)
        best = _alignment_cost(R, t, noisy_c, noisy_n, centres_w, w_centre, w_normal)
        for turn in Rotation.random(20, random_state=1000 + k).as_rotvec() * 0.05:
            Rt = Rotation.from_rotvec(turn).as_matrix() @ R
            tt = np.average(centres_w - noisy_c @ Rt.T, axis=0, weights=w_centre)    # its best position
            assert _alignment_cost(Rt, tt, noisy_c, noisy_n, centres_w, w_centre, w_normal) >= best * (1 - 1e-12)


def test_the_weighted_alignment_of_a_mirrored_scene_is_still_a_rotation():
    # camera-frame lamps that only a reflection maps onto the database: the best rotation, not a mirror
    from receiver.pose.marginal import weighted_alignment
    centres_w = np.array([[0.0, 0.0, 3.0], [1.0, 0.0, 3.0], [0.0, 1.0, 3.0], [0.0, 0.0, 4.0]])
    centres_c = centres_w * [1.0, 1.0, -1.0]
    R, t = weighted_alignment(centres_c, np.zeros((4, 3)), centres_w, np.ones(4), np.zeros(4))
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    best = _alignment_cost(R, t, centres_c, np.zeros((4, 3)), centres_w, np.ones(4), np.zeros(4))
    mirror_free = [np.diag(d) for d in ([1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0], [1.0, 1.0, 1.0])]
    for Rt in mirror_free:
        tt = np.mean(centres_w - centres_c @ Rt.T, axis=0)
        assert _alignment_cost(Rt, tt, centres_c, np.zeros((4, 3)), centres_w, np.ones(4), np.zeros(4)) >= best - 1e-12
