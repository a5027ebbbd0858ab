import numpy as np

from experiments.pose_errors import explained, match_truth, pose_errors
from vision.transforms import exp_so3, make_T


def test_match_truth_picks_the_nearest_time_of_unsorted_truth():
    truth_t = np.array([30, 10, 20, 40])
    assert match_truth(np.array([11, 26, 39, 5, 100]), truth_t).tolist() == [1, 0, 3, 1, 3]


def test_pose_errors_recover_a_rotation_about_the_camera_x_axis_and_a_shift():
    rng = np.random.default_rng(3)
    T_true = np.stack([make_T(exp_so3(rng.normal(size=3)), rng.normal(size=3)) for _ in range(5)])
    d = np.radians(0.03)
    T_est = T_true.copy()
    T_est[:, :3, :3] = T_true[:, :3, :3] @ exp_so3(np.array([d, 0.0, 0.0]))  # turned about its own x
    T_est[:, :3, 3] += [0.001, 0.0, -0.002]
    rot, dc = pose_errors(T_est, T_true)
    np.testing.assert_allclose(rot, np.tile([d, 0.0, 0.0], (5, 1)), atol=1e-12)
    np.testing.assert_allclose(dc, np.tile([0.001, 0.0, -0.002], (5, 1)), atol=1e-12)


def test_explained_is_one_for_a_linear_signal_and_small_for_noise():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, 2))
    assert explained(2 * X[:, 0] - X[:, 1] + 0.5, X) > 1 - 1e-12
    assert explained(rng.normal(size=200), X) < 0.1
