"""The paper's pose solver as published (Chen et al., JLT 2022, Sections III-IV), the baseline.

Steps, with the paper's equation numbers:

- The two lamps nearest the image centre are used; the nearer one is the reference lamp (ties:
  the smaller ID).
- Each conic, shifted to the principal point, gives the cone M(f) of Eq. (5). The paper's camera
  frame is OpenCV's turned 180 deg about the optical axis (u = -f x/z, v = -f y/z), which is where
  the -D/f and -E/f come from; results are turned back with S = diag(-1, -1, 1).
- M = U diag(m1, m2, m3) U^T with m1 m2 > 0, m2 m3 < 0, |m1| >= |m2| (Eq. 11); normal and centre
  by Eq. (15) for the signs (t1, t2); the signs of z0 (Eq. 14 fixes only z0^2) and of N are set
  by Eq. (16) (C_z > 0, N_z < 0): two candidates per lamp.
- f minimises (N1 . N2 - 1)^2 (Eq. 17) on [(1 - t) f0, (1 + t) f0], f0 = d H / D (Eq. 22) with d the
  pixel distance of the two ellipse centres, D the lamps' distance and H the camera-to-ceiling
  height of the paper's one-time horizontal calibration. Here f0 = CameraModel.focal_px_prior when
  given (that calibration), else Eq. (22) with H = ``f0_height_m``. The paper does not say which
  candidate normals to compare; the best-agreeing pair at each f is used (anything else fails half
  the time).
- Simulated annealing (seeded, so runs repeat); the solution is accepted if |i . k| < 0.2 (i, k of
  Eq. 18); after five failures at one t, t grows by 0.1 up to 1, then "no_solution".
- Frame by Eq. (18): i = (C2 - C1)/|C2 - C1|, k = N1, j = k x i; camera position by Eq. (21),
  P = -[i j k]^T C1, with {P} anchored to the database: origin at the reference lamp, i toward the
  second lamp, k = world -z. [i j k] is not orthogonal when i . k != 0; the reported
  R_world_from_camera is its nearest rotation, the position uses it as published.

No covariance; the only quality gate is the paper's i . k test. Frames: docs/conventions.md.
"""
from __future__ import annotations

import time

import numpy as np

from receiver.geometry.attitude import euler_from_rotation
from receiver.geometry.conic import sampson_distance
from receiver.pose.types import (FOCAL_KNOWN, FOCAL_SEARCH, STATUS_NO_SOLUTION, STATUS_OK, STATUS_TOO_FEW_LAMPS,
                                 CameraModel, LampObservation, LampResidual, PoseResult, failed_result, usable_lamps)
from receiver.pose.projection import lamp_conic_px, sample_conic_points

_S = np.diag([-1.0, -1.0, 1.0])     # paper camera frame <-> OpenCV camera frame


def _ellipse_centre(q: np.ndarray) -> np.ndarray:
    return np.linalg.solve(q[:2, :2], -q[:2, 2])


def paper_cone(conic_px: np.ndarray, f: float, camera: CameraModel) -> np.ndarray:
    """M(f) of Eq. (5) in the paper's camera frame, from the conic shifted to the principal point
    (and v scaled by 1/fy_over_fx so both axes use f)."""
    t = np.array([[1.0, 0.0, camera.cx], [0.0, camera.fy_over_fx, camera.cy], [0.0, 0.0, 1.0]])
    c = t.T @ conic_px @ t
    c = c / np.linalg.norm(c)
    A, B, C, D, E, F = c[0, 0], c[0, 1], c[1, 1], c[0, 2], c[1, 2], c[2, 2]
    return np.array([[A, B, -D / f], [B, C, -E / f], [-D / f, -E / f, F / f**2]])


def paper_candidates(conic_px: np.ndarray, f: float, radius_m: float, camera: CameraModel):
    """Eq. (11)-(16): list of (N, C) (paper camera frame) that satisfy C_z > 0 and N_z < 0."""
    m, u = np.linalg.eigh(paper_cone(conic_px, f, camera))
    # Eq. (11): m3 is the eigenvalue whose sign differs; m1 the larger in magnitude of the others.
    pos = m > 0
    odd = int(np.flatnonzero(pos)[0]) if pos.sum() == 1 else int(np.flatnonzero(~pos)[0])
    others = [i for i in range(3) if i != odd]
    i1, i2 = sorted(others, key=lambda i: -abs(m[i]))
    m1, m2, m3 = m[i1], m[i2], m[odd]
    u1, u3 = u[:, i1], u[:, odd]
    if m1 * m2 <= 0 or m2 * m3 >= 0:
        return []
    L = np.sqrt(max((m1 - m2) / (m1 - m3), 0.0))
    J = np.sqrt(max((m2 - m3) / (m1 - m3), 0.0))
    z0 = radius_m * m2 / np.sqrt(-m1 * m3)
    out = []
    # Eq. (14) fixes only z0^2, so z0 = +-|z0| (the sign choice of C), and N and -N are the same
    # plane; Eq. (16) picks both: C_z > 0 and N_z < 0. Taken literally with the printed z0 of
    # Eq. (15), N and C share their sign and Eq. (16) would reject every candidate.
    # (t1, t2) and (-t1, -t2) then give the same circle: two candidates remain.
    for t1, t2 in ((1.0, 1.0), (1.0, -1.0)):
        n = t2 * L * u1 - t1 * J * u3
        c = z0 * (t2 * m3 / m2 * L * u1 - t1 * m1 / m2 * J * u3)
        c = c if c[2] > 0 else -c
        n = n if n[2] < 0 else -n
        if c[2] > 0 and n[2] < 0:                         # Eq. (16)
            out.append((n / np.linalg.norm(n), c))
    return out


def _best_pair(cands1, cands2):
    """(cost (N1.N2 - 1)^2, (N1, C1), (N2, C2)) of the best-agreeing candidates, Eq. (17)."""
    best = (np.inf, None, None)
    for a in cands1:
        for b in cands2:
            cost = (a[0] @ b[0] - 1.0) ** 2
            if cost < best[0]:
                best = (cost, a, b)
    return best


def _anneal(cost, lo: float, hi: float, rng: np.random.Generator, iterations: int) -> float:
    """Simulated annealing of a scalar cost on [lo, hi]: Gaussian moves shrinking with the
    temperature, Metropolis acceptance; returns the best point visited."""
    x = rng.uniform(lo, hi)
    y = cost(x)
    best_x, best_y = x, y
    t0 = 1e-3                                  # cost scale: (1 - cos 2.6 deg)^2 ~ 1e-6 ... 1e-2
    for k in range(iterations):
        temp = t0 * 0.95 ** k
        step = (hi - lo) * 0.2 * 0.98 ** k
        x_new = float(np.clip(x + rng.normal(0.0, step), lo, hi))
        y_new = cost(x_new)
        if y_new < y or rng.random() < np.exp(-(y_new - y) / max(temp, 1e-300)):
            x, y = x_new, y_new
            if y < best_y:
                best_x, best_y = x, y
    return best_x


def solve_pose_paper(lamps: list[LampObservation], camera: CameraModel, seed: int = 0,
                     f0_height_m: float = 2.0, sa_iterations: int = 300, t_start: float = 0.5,
                     ik_max: float = 0.2, n_conic_points: int = 48) -> PoseResult:
    """The published method (see the module docstring). ``seed`` fixes the annealing."""
    t_start_s = time.perf_counter()
    lamps = usable_lamps(lamps)
    if len(lamps) < 2:
        return failed_result(STATUS_TOO_FEW_LAMPS, "paper", "need two lamps", t_start_s)
    # The two lamps nearest the image centre; the nearer is the reference.
    centre = np.array([camera.cx, camera.cy])
    order = sorted(range(len(lamps)), key=lambda k: (np.linalg.norm(_ellipse_centre(lamps[k].conic_px) - centre),
                                                   str(lamps[k].lamp_id)))
    ref, other = lamps[order[0]], lamps[order[1]]
    D = float(np.linalg.norm(other.center_world_m - ref.center_world_m))

    def pose_at(f):
        return _best_pair(paper_candidates(ref.conic_px, f, ref.radius_m, camera),
                          paper_candidates(other.conic_px, f, other.radius_m, camera))

    def i_dot_k(f):
        _, a, b = pose_at(f)
        if a is None:
            return np.inf
        i = (b[1] - a[1]) / np.linalg.norm(b[1] - a[1])
        return abs(i @ a[0])

    rng = np.random.default_rng(seed)
    if camera.focal_px is not None:
        f_hat, source = float(camera.focal_px), FOCAL_KNOWN
    else:
        source = FOCAL_SEARCH
        if camera.focal_px_prior:
            f0 = float(camera.focal_px_prior)
        else:
            d = np.linalg.norm(_ellipse_centre(other.conic_px) - _ellipse_centre(ref.conic_px))
            f0 = d * f0_height_m / D                                    # Eq. (22)

        def cost(f):
            return min(pose_at(f)[0], 4.0)

        f_hat, t = None, t_start
        while t <= 1.0 + 1e-9 and f_hat is None:
            for _ in range(5):
                f_try = _anneal(cost, (1 - t) * f0 + 1e-6 * f0, (1 + t) * f0, rng, sa_iterations)
                if i_dot_k(f_try) < ik_max:
                    f_hat = f_try
                    break
            t += 0.1
        if f_hat is None:
            return failed_result(STATUS_NO_SOLUTION, "paper", "no focal length with i.k < 0.2", t_start_s)
    t_search = time.perf_counter() - t_start_s

    _, (n1, c1), (n2, c2) = pose_at(f_hat)
    # Eq. (18) and (21) in the paper's camera frame.
    i = (c2 - c1) / np.linalg.norm(c2 - c1)
    k = n1
    j = np.cross(k, i)
    m_cp = np.column_stack([i, j, k])                  # [i j k], paper camera <- {P}
    p_cam = -m_cp.T @ c1                               # camera position in {P}
    # {P} in the world: origin at the reference lamp, i toward the other lamp, k = world -z.
    i_w = other.center_world_m - ref.center_world_m
    i_w = np.array([i_w[0], i_w[1], 0.0]) / np.linalg.norm(i_w[:2])
    k_w = np.array([0.0, 0.0, -1.0])
    r_wp = np.column_stack([i_w, np.cross(k_w, i_w), k_w])
    position = ref.center_world_m + r_wp @ p_cam
    m_wc = r_wp @ m_cp.T @ _S                           # world <- P <- paper camera <- OpenCV camera
    u, _, vt = np.linalg.svd(m_wc)
    R = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt

    residuals = []
    for lamp in lamps:
        pts = lamp.edge_points_px if lamp.edge_points_px is not None else sample_conic_points(lamp.conic_px,
                                                                                              n_conic_points)
        q = lamp_conic_px(R, position, f_hat, camera.cx, camera.cy, camera.fy_over_fx, lamp.center_world_m,
                          lamp.radius_m)
        dist = np.abs(sampson_distance(q, pts))
        residuals.append(LampResidual(lamp.lamp_id, float(np.sqrt(np.mean(dist ** 2))), float(dist.max()),
                                      len(pts), "edge_points" if lamp.edge_points_px is not None else "conic"))
    return PoseResult(status=STATUS_OK, solver="paper", position_m=position, R_world_from_camera=R,
                      euler=euler_from_rotation(R), focal_px=f_hat, focal_source=source,
                      lamp_residuals=residuals,
                      lamp_distance_error_m=float(abs(np.linalg.norm(c2 - c1) - D)),
                      normal_angle_rad=float(np.arccos(np.clip(n1 @ n2, -1.0, 1.0))),
                      lamps_used=(ref.lamp_id, other.lamp_id),
                      timing_s={"search": t_search, "total": time.perf_counter() - t_start_s})
