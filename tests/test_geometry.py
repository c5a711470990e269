import numpy as np
import pytest

from lfm3d import geometry as g


def test_look_at_projects_target_to_principal_point_and_up_is_image_up():
    K = g.intrinsics(100, 100, 64, 48)
    T = g.look_at([1.0, 0, 0], [0, 0, 0], [0, 0, 1])
    uv, z = g.project(K, T, np.array([[0.0, 0, 0], [0, 0, 0.1]]))
    assert np.allclose(uv[0], [64, 48]) and np.isclose(z[0], 1.0)
    # a point above the target appears above it (smaller v) in an upright camera
    assert uv[1, 1] < 48 and np.isclose(uv[1, 0], 64)
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))


def test_hand_computed_projection():
    K = g.intrinsics(200, 150, 10, 20)
    T = np.eye(4)
    T[:3, 3] = [0.5, 0, 2]
    uv, z = g.project(K, T, np.array([[0.5, 1.0, 2.0]]))
    # camera point (1, 1, 4): u = 200*1/4 + 10, v = 150*1/4 + 20
    assert np.allclose(uv, [[60.0, 57.5]]) and np.isclose(z[0], 4.0)


def test_unproject_inverts_project():
    rng = np.random.default_rng(0)
    K = g.intrinsics(300, 280, 120, 90)
    T = g.look_at([0.3, -0.8, 0.5], [0, 0, 0], [0, 0, 1], roll_deg=25)
    X = rng.uniform(-0.1, 0.1, size=(50, 3))
    uv, z = g.project(K, T, X)
    assert np.allclose(g.unproject(K, T, uv, z), X)


def test_optical_axis_angle_and_relative_pose():
    T0 = g.look_at([1, 0, 0], [0, 0, 0], [0, 0, 1])
    T1 = g.look_at([0, 1, 0], [0, 0, 0], [0, 0, 1], roll_deg=10)
    assert np.isclose(g.optical_axis_angle(T0, T1), 90.0)
    R = g.relative_pose(T0, T1)[:3, :3]
    assert np.isclose(g.rotation_error_deg(np.eye(3), R), np.degrees(np.arccos((np.trace(R) - 1) / 2)))
    assert g.rotation_error_deg(R, R) == pytest.approx(0.0, abs=1e-6)
    assert g.rotation_error_deg(R, None) == 180.0
    assert g.rotation_error_deg(R, np.full((3, 3), np.nan)) == 180.0


def test_unproject_depth_marks_background_nan():
    K = g.intrinsics(50, 50, 2, 2)
    depth = np.zeros((5, 5), np.float32)
    depth[2, 2] = 1.0
    X = g.unproject_depth(K, np.eye(4), depth)
    assert np.allclose(X[2, 2], [0, 0, 1]) and np.isnan(X[0, 0]).all()
