"""Look-ahead building blocks: robot point velocities against the Jacobian, the surface-speed
bound, the human velocity estimate, and the predicted separation against brute force."""

import math

import numpy as np
import pytest

from cellguard.core.lookahead import HumanMotion, RobotMotion, bound_min_separation_m, geometric_min_separation_m
from cellguard.core.workspace import HumanSegment


@pytest.fixture(scope="module")
def model():
    from cellguard.core.robot_model import load_robot_model

    return load_robot_model()


@pytest.fixture(scope="module")
def motion(model):
    return RobotMotion(model)


def test_point_velocity_is_the_jacobian_times_qdot(model, motion):
    rng = np.random.default_rng(7)
    chain = model.chain
    for _ in range(20):
        q = rng.uniform(chain.lower_rad, chain.upper_rad) * 0.8
        qd = rng.uniform(-2, 2, chain.n_joints)
        snap = motion.snapshot(q, qd)
        for link in chain.link_names:
            p = rng.uniform(-0.6, 0.6, 3)
            v = chain.jacobian_point(q, link, p) @ qd
            li = chain.link_index(link)
            np.testing.assert_allclose(motion.point_velocity(q, qd, li, p), v, atol=1e-12)
            assert snap.speed(li, *p) == pytest.approx(np.linalg.norm(v), abs=1e-12)
            u = rng.normal(size=3)
            u /= np.linalg.norm(u)
            assert snap.speed_toward(li, *p, *u) == pytest.approx(v @ u, abs=1e-12)


def test_surface_speed_bound_holds_for_sampled_surface_points(model, motion):
    rng = np.random.default_rng(3)
    chain = model.chain
    for _ in range(10):
        q = rng.uniform(chain.lower_rad, chain.upper_rad) * 0.8
        qd = rng.uniform(-2, 2, chain.n_joints)
        bound = motion.max_surface_speed_mps(q, qd)
        poses = chain.link_poses(q)
        worst = 0.0
        for prim in model.primitives:
            a, b = prim.endpoints_in_link()
            li = chain.link_index(prim.link)
            for t in np.linspace(0, 1, 4):
                for d in rng.normal(size=(6, 3)):
                    pl = a + (b - a) * t + prim.radius_m * d / np.linalg.norm(d)
                    pb = poses[li, :3, :3] @ pl + poses[li, :3, 3]
                    worst = max(worst, float(np.linalg.norm(chain.jacobian_point(q, prim.link, pb) @ qd)))
        assert worst <= bound + 1e-12
        assert bound < 1.5 * worst + 0.05, "the bound is not absurdly loose"
    assert motion.max_surface_speed_mps(np.zeros(6), np.zeros(6)) == 0.0


def test_human_motion_estimate_over_a_window():
    hm = HumanMotion(window_s=0.02)
    t0 = 1_000_000_000
    for k in range(20):                       # moving at 1.5 m/s along x, sampled at 500 Hz
        x = 1.5 * k * 0.002
        hm.add(t0 + k * 2_000_000, ["hand"], [[x, 0, 0]], [[x + 0.1, 0, 0]], [0.05])
    est = hm.estimate()
    assert est.speed_mps == pytest.approx(1.5)
    np.testing.assert_allclose(est.va, [[1.5, 0, 0]])
    single = HumanMotion()
    single.add(t0, ["hand"], [[0, 0, 0]], [[0.1, 0, 0]], [0.05])
    assert math.isnan(single.estimate().speed_mps)         # not measurable yet


def test_geometric_prediction_is_below_brute_force_minimum(model, motion):
    from cellguard.core.workspace import Workspace

    ws = Workspace(model)
    q = np.array([0.0, 0.3, 0.2, 0.0, 0.8, 0.0])
    qd = np.array([0.8, -0.4, 0.3, 0.0, 0.5, 1.0])
    hm = HumanMotion()
    hm.add(1, ["forearm", "hand"], [[0.7, 0.3, 0.4], [0.6, 0.2, 0.4]], [[0.6, 0.2, 0.4], [0.55, 0.15, 0.4]],
           [0.05, 0.065])
    est = hm.estimate()
    horizon, v_h = 0.3, 1.6
    snap = motion.snapshot(q, qd)
    pred = geometric_min_separation_m(ws, motion, q, qd, est, horizon_s=horizon, steps=4, mode="grow",
                                      human_speed_mps=v_h, robot_speed_max_mps=snap.max_surface_speed_mps)
    brute = math.inf
    for tau in np.linspace(0, horizon, 121):
        segs = [HumanSegment(n, est.a[i], est.b[i], est.radius_m[i] + v_h * tau) for i, n in enumerate(est.names)]
        brute = min(brute, ws.min_distance(motion.advance(q, qd, tau), segs).distance_m)
    assert pred <= brute + 1e-9
    d0 = ws.min_distance(q, [HumanSegment(n, est.a[i], est.b[i], est.radius_m[i]) for i, n in enumerate(est.names)])
    bound = bound_min_separation_m(d0.distance_m, horizon_s=horizon, human_speed_mps=v_h,
                                   robot_speed_max_mps=snap.max_surface_speed_mps)
    assert bound <= brute + 1e-9
