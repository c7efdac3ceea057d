"""The paper's solver (baseline) on exact conics: works, within its looser, measured tolerance."""
import numpy as np

from receiver.geometry.attitude import euler_from_rotation, wrap_angle
from receiver.pose import solve_pose
from receiver.pose.synthetic import camera_for, random_scene


def _errors(result, scene):
    e_pos = np.linalg.norm(result.position_m - scene.position_m)
    e_ang = np.abs(wrap_angle(result.euler - euler_from_rotation(scene.R_world_from_camera))).max()
    return e_pos, e_ang, abs(result.focal_px / scene.focal_px - 1.0)


def test_paper_solver_recovers_pose_on_exact_conics():
    # Measured on 100 scenes (scripts/bench_pose.py): median ~1 cm, 95th percentile ~6 cm,
    # angles < 0.4 deg, f within ~3 %: annealing on the flat quartic cost stops short.
    rng = np.random.default_rng(7)
    errs = []
    for _ in range(12):
        scene = random_scene(rng)
        r = solve_pose(scene.lamps, camera_for(scene), solver="paper")
        assert r.status == "ok" and r.solver == "paper" and r.focal_source == "search"
        errs.append(_errors(r, scene))
        assert np.allclose(r.R_world_from_camera @ r.R_world_from_camera.T, np.eye(3), atol=1e-9)
    errs = np.array(errs)
    assert np.median(errs[:, 0]) < 0.03 and errs[:, 0].max() < 0.2
    assert errs[:, 1].max() < np.radians(1.5)
    assert np.median(errs[:, 2]) < 0.01 and errs[:, 2].max() < 0.05


def test_paper_solver_with_known_focal_is_exact():
    scene = random_scene(np.random.default_rng(3))
    r = solve_pose(scene.lamps, camera_for(scene, focal_px=scene.focal_px), solver="paper")
    e_pos, e_ang, e_f = _errors(r, scene)
    assert r.status == "ok" and r.focal_source == "known" and e_f == 0.0
    assert e_pos < 1e-6 and e_ang < 1e-6


def test_paper_solver_is_reproducible_and_seeded():
    scene = random_scene(np.random.default_rng(9))
    a = solve_pose(scene.lamps, camera_for(scene), solver="paper", seed=1)
    b = solve_pose(scene.lamps, camera_for(scene), solver="paper", seed=1)
    c = solve_pose(scene.lamps, camera_for(scene), solver="paper", seed=2)
    assert a.focal_px == b.focal_px and np.array_equal(a.position_m, b.position_m)
    assert a.focal_px != c.focal_px


def test_default_solver_beats_the_paper_on_the_same_scenes():
    rng = np.random.default_rng(21)
    paper, default = [], []
    for _ in range(6):
        scene = random_scene(rng)
        paper.append(_errors(solve_pose(scene.lamps, camera_for(scene), solver="paper"), scene))
        default.append(_errors(solve_pose(scene.lamps, camera_for(scene), solver="default"), scene))
    assert np.all(np.max(default, axis=0) < np.median(paper, axis=0))
