"""Closed-form circle pose per conic (default and paper variants) on exact synthetic conics."""
import numpy as np
import pytest

from receiver.pose.candidates import circle_candidates, cone_stack, normal_angle
from receiver.pose.paper import _S, paper_candidates
from receiver.geometry.conic import sampson_distance
from receiver.pose.projection import sample_conic_points
from receiver.pose.synthetic import camera_for, random_scene


def _truth(scene, lamp):
    r_cw = scene.R_world_from_camera.T
    return r_cw @ [0.0, 0.0, -1.0], r_cw @ (lamp.center_world_m - scene.position_m)


@pytest.mark.parametrize("seed", range(8))
def test_true_circle_is_one_of_the_two_candidates(seed):
    scene = random_scene(np.random.default_rng(seed))
    cam = camera_for(scene)
    for lamp in scene.lamps:
        n_true, c_true = _truth(scene, lamp)
        for scale in (1.0, -3.0):       # any scale and sign of the conic
            normals, centres = circle_candidates(scale * lamp.conic_px, scene.focal_px, cam.cx, cam.cy,
                                                 lamp.radius_m)
            err = [np.linalg.norm(normals[0, 0, j] - n_true) + np.linalg.norm(centres[0, 0, j] - c_true)
                   for j in range(2)]
            assert min(err) < 1e-9
            assert max(err) > 1e-3          # the other candidate is a genuinely different circle
            assert np.all(np.sum(normals[0, 0] * centres[0, 0], axis=1) < 0)    # normals face the camera
        pn = [(_S @ n, _S @ c) for n, c in paper_candidates(lamp.conic_px, scene.focal_px, lamp.radius_m, cam)]
        assert min(np.linalg.norm(n - n_true) + np.linalg.norm(c - c_true) for n, c in pn) < 1e-9


def test_a_circle_seen_head_on_has_its_pose_twice():
    # Its cone has a repeated eigenvalue (lambda1 = lambda2): any eigenvector pair of that plane
    # must give the one circle, as both candidates.
    from receiver.geometry.conic import circle_conic, intrinsic_matrix
    f, cx, cy = 3000.0, 2016.0, 1512.0
    for centre in ([0.0, 0.0, 2.0], [0.0, 0.0, 0.7]):
        conic = circle_conic(np.array(centre), np.array([0.0, 0.0, -1.0]), 0.0875, intrinsic_matrix(f, cx, cy))
        normals, centres = circle_candidates(conic, f, cx, cy, 0.0875)
        for j in range(2):
            assert np.allclose(normals[0, 0, j], [0.0, 0.0, -1.0], atol=1e-7)
            assert np.allclose(centres[0, 0, j], centre, atol=1e-7)


def test_normals_agree_only_at_the_true_focal_length():
    scene = random_scene(np.random.default_rng(42), tilt_range_rad=(0.5, 0.6))
    cam = camera_for(scene)
    f = scene.focal_px * np.array([0.9, 1.0, 1.1])
    conics = np.array([l.conic_px for l in scene.lamps])
    normals, _ = circle_candidates(conics, f, cam.cx, cam.cy, [l.radius_m for l in scene.lamps])
    best = normal_angle(normals[0][:, :, None], normals[1][:, None, :]).reshape(3, 4).min(axis=1)
    assert best[1] < 1e-9 and best[0] > 1e-3 and best[2] > 1e-3


def test_the_cones_are_k_transpose_c_k_signed_plus_plus_minus():
    """cone_stack (C): K^T C K / f^2 of the conic scaled to unit norm, whatever the conic's scale
    and sign, for every focal length; its eigenvalues are lambda3 < 0 < lambda2 <= lambda1."""
    scene = random_scene(np.random.default_rng(7))
    cam = camera_for(scene)
    conics = np.array([-2.5 * scene.lamps[0].conic_px, 0.1 * scene.lamps[1].conic_px])
    f = np.array([0.5, 1.0, 2.0]) * scene.focal_px
    cones = cone_stack(conics, f, cam.cx, cam.cy, 1.02)
    assert cones.shape == (2, 3, 3, 3)
    for i, q in enumerate(conics):
        q = q / np.linalg.norm(q) * np.sign(q[0, 0] + q[1, 1])
        for j, fj in enumerate(f):
            k = np.array([[fj, 0, cam.cx], [0, 1.02 * fj, cam.cy], [0, 0, 1.0]]) / fj
            assert np.allclose(cones[i, j], k.T @ q @ k, rtol=1e-12, atol=1e-18 * np.abs(cones[i, j]).max())
    w = np.linalg.eigvalsh(cones)
    assert np.all(w[..., 0] < 0) and np.all(w[..., 1] > 0)


def test_normal_angle_is_accurate_from_zero_to_pi():
    # The focal search minimises it to ~1e-9 rad on exact conics: the arccos of a dot product
    # cannot resolve below ~1e-8 rad there, the chord can.
    rng = np.random.default_rng(9)
    a = rng.normal(size=(6, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    axis = np.cross(a, rng.normal(size=(6, 3)))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    for angle in (1e-12, 1e-9, 1e-4, 0.5, 2.0, np.pi - 1e-6):
        # b: a turned about an axis perpendicular to it (Rodrigues' formula).
        b = a * np.cos(angle) + np.cross(axis, a) * np.sin(angle)
        assert np.allclose(normal_angle(a, b), angle, rtol=1e-9, atol=1e-15)


def test_sampson_distance_is_the_geometric_offset_for_small_errors():
    scene = random_scene(np.random.default_rng(3))
    q = scene.lamps[0].conic_px
    pts = sample_conic_points(q, 50)
    assert np.max(np.abs(sampson_distance(q, pts))) < 1e-9
    centre = np.linalg.solve(q[:2, :2], -q[:2, 2])
    outward = (pts - centre) / np.linalg.norm(pts - centre, axis=1, keepdims=True)
    # Moving 0.5 px along the radial direction moves about 0.5 px * cos(angle to the normal).
    d = np.abs(sampson_distance(q, pts + 0.5 * outward))
    assert np.all((d > 0.3) & (d < 0.51))


def test_real_ellipse_test_agrees_with_the_decomposition():
    # usable_lamps' quick test must refuse exactly what conic_to_ellipse refuses: hyperbolae,
    # parabolae and imaginary ellipses (x^2 + y^2 + 1 = 0), at any scale and sign.
    from receiver.geometry.conic import conic_to_ellipse, ellipse_to_conic, is_real_ellipse
    rng = np.random.default_rng(5)
    conics = [ellipse_to_conic(rng.normal(size=2) * 500, rng.uniform(1, 300, 2), rng.uniform(0, np.pi))
              * rng.choice([-2.0, 0.5]) for _ in range(200)]
    conics += [np.diag([1.0, 1.0, 1.0]), np.diag([1.0, -1.0, -1.0]), np.array([[1.0, 0, 0], [0, 0, -0.5], [0, -0.5, 0]])]
    conics += [s + s.T for s in rng.normal(size=(500, 3, 3))]
    verdicts = []
    for q in conics:
        try:
            conic_to_ellipse(q)
            real = True
        except ValueError:
            real = False
        assert is_real_ellipse(q) == real
        verdicts.append(real)
    assert 150 < sum(verdicts) < len(conics) - 150       # both kinds are exercised
