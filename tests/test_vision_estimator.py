"""The pose estimator recovers rendered poses, refuses bad frames with a reason, resolves
the planar yaw-flip ambiguity with the predicted state, and its covariance is the one of
cv2.projectPoints' Jacobian."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from common.config import ConfigError, default_config
from common.optics import wrap_angle
from services.simplant.camera import UnderwaterCamera, random_poses_in_view
from services.vision.estimator import NoEstimate, PoseEstimate, PoseEstimator, Reason

CFG = default_config()


@pytest.fixture(scope="module")
def camera() -> UnderwaterCamera:
    return UnderwaterCamera(CFG, seed=7)


@pytest.fixture(scope="module")
def estimator() -> PoseEstimator:
    return PoseEstimator(CFG)


def test_rendered_pose_is_recovered_within_tolerance(
    camera: UnderwaterCamera, estimator: PoseEstimator
) -> None:
    poses = random_poses_in_view(camera, 25, 0.4, 1.5, seed=11)
    pos_err, yaw_err = [], []
    for k, x in enumerate(poses):
        est = estimator.estimate(camera.render(x, k))
        assert isinstance(est, PoseEstimate), (x, est)
        pos_err.append(float(np.linalg.norm(est.x[:3] - np.asarray(x[:3]))))
        yaw_err.append(abs(wrap_angle(est.state[3] - x[3])))
        assert -math.pi / 2 < est.state[3] < math.pi / 2
        assert est.n_corners == 4 and est.reproj_px < CFG.vision.max_reproj_px
        assert est.range_m == pytest.approx(float(np.linalg.norm(x[:3])), abs=0.03)
    assert max(pos_err) < 0.02 and np.median(pos_err) < 0.005
    assert math.degrees(max(yaw_err)) < 1.0


def test_reference_initial_state_is_seen_and_estimated(
    camera: UnderwaterCamera, estimator: PoseEstimator
) -> None:
    x_in = CFG.scenario.x_in
    est = estimator.estimate(camera.render(x_in, 0))
    assert isinstance(est, PoseEstimate)
    assert np.allclose(est.x, x_in, atol=0.01)


def test_empty_corrupt_and_wrong_frames_are_refused_with_their_reason(
    camera: UnderwaterCamera, estimator: PoseEstimator
) -> None:
    good = camera.render([-0.8, 0.0, 0.0, 0.0], 0)
    rng = np.random.default_rng(0)
    cases: list[tuple[object, Reason]] = [
        (None, Reason.NO_FRAME),
        ([[1, 2], [3, 4]], Reason.WRONG_TYPE),
        (good.astype(np.float32), Reason.WRONG_DTYPE),
        (good[:240], Reason.WRONG_SIZE),
        (cv2.resize(good, (320, 240)), Reason.WRONG_SIZE),
        (np.zeros((480, 640, 2), np.uint8), Reason.WRONG_SIZE),
        (np.zeros((480, 640, 3), np.uint8), Reason.BLANK_FRAME),
        (np.full((480, 640), 128, np.uint8), Reason.BLANK_FRAME),
        (rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), Reason.NO_TARGET),
        (camera.render([-0.8, 0.0, 0.0, 0.9], 1), Reason.NO_TARGET),  # looking away
    ]
    for frame, reason in cases:
        result = estimator.estimate(frame)
        assert isinstance(result, NoEstimate), reason
        assert result.reason is reason, (reason, result)
        assert result.detail


def test_occluded_target_is_refused_as_partial(
    camera: UnderwaterCamera, estimator: PoseEstimator
) -> None:
    x = [-0.8, 0.0, 0.0, 0.0]
    frame = camera.render(x, 0)
    uv, _ = camera.marker_corners_px(x)
    (u0, v0), (u1, v1) = uv.min(axis=0), uv.max(axis=0)
    cu, cv_ = 0.5 * (u0 + u1), 0.5 * (v0 + v1)
    # A grey object over the middle of the marker, the border left intact.
    occluded = frame.copy()
    s = 0.3 * (u1 - u0)
    occluded[int(cv_ - s) : int(cv_ + s), int(cu - s) : int(cu + s)] = (90, 110, 100)
    result = estimator.estimate(occluded)
    assert isinstance(result, NoEstimate) and result.reason is Reason.PARTIAL_TARGET


def test_target_cut_by_the_image_border_is_refused_as_partial(
    camera: UnderwaterCamera, estimator: PoseEstimator
) -> None:
    # Turned so that the marker straddles the left image border.
    x = [-0.6, 0.0, 0.0, -0.52]
    assert not camera.sees_whole_target(x)
    result = estimator.estimate(camera.render(x, 0), predicted=x)
    assert isinstance(result, NoEstimate) and result.reason is Reason.PARTIAL_TARGET


def _flip_case(
    est: PoseEstimator, x: list[float], noise_px: float = 0.0
) -> tuple[np.ndarray, list]:
    """Corners of x (with Gaussian noise, px) and the two 4-DOF refined IPPE candidates."""
    from common.optics import project_points

    corners, _ = project_points(x, est.layout.corners_G(), est.intrinsics)
    corners = corners + np.random.default_rng(5).normal(0.0, noise_px, corners.shape)
    return corners, est._candidates(corners)


def test_yaw_flip_is_resolved_with_the_predicted_state() -> None:
    # A small, far, oblique target: the two planar solutions differ in yaw. Forcing the
    # ratio test to call every pair ambiguous exercises the prediction path.
    cfg = default_config(vision__ambiguity_ratio=1e-9)
    est = PoseEstimator(cfg)
    x = [-2.2, 0.6, 0.1, 0.2]
    corners, cands = _flip_case(est, x, noise_px=0.1)
    assert len(cands) == 2
    good, flipped = cands[0].state, cands[1].state
    assert abs(wrap_angle(flipped[3] - x[3])) > math.radians(3.0)
    assert np.allclose(good, x, atol=0.05)
    without = est._pose(corners, None, False)
    assert isinstance(without, NoEstimate) and without.reason is Reason.AMBIGUOUS
    near_truth = np.asarray(x) + np.array([0.05, -0.05, 0.02, 0.03])
    chosen = est._pose(corners, near_truth, False)
    assert isinstance(chosen, PoseEstimate) and chosen.used_prediction
    assert np.allclose(chosen.x, good, atol=1e-9)
    near_flip = flipped + np.array([0.02, 0.02, 0.0, -0.02])
    other = est._pose(corners, near_flip, False)
    assert isinstance(other, PoseEstimate) and other.used_prediction
    assert np.allclose(other.x, flipped, atol=1e-9)


def test_clear_solution_needs_no_prediction(estimator: PoseEstimator) -> None:
    x = [-1.2, 0.45, 0.1, 0.401]
    corners, _cands = _flip_case(estimator, x)
    result = estimator._pose(corners, None, False)
    assert isinstance(result, PoseEstimate) and not result.used_prediction
    assert result.ambiguity_ratio < CFG.vision.ambiguity_ratio
    assert np.allclose(result.x, x, atol=1e-6)


def test_covariance_is_that_of_the_projectpoints_jacobian_and_grows_with_range(
    estimator: PoseEstimator,
) -> None:
    traces = []
    for d in (0.5, 1.0, 2.0):
        x = [-d, 0.1, 0.05, 0.1]
        corners, cands = _flip_case(estimator, x)
        fast = estimator._covariance_fast(cands[0], corners)
        ref = estimator._covariance(cands[0], corners)  # cv2.projectPoints' Jacobian
        assert np.allclose(fast, ref, rtol=1e-4, atol=1e-14)
        assert np.all(np.linalg.eigvalsh(fast) > 0)
        traces.append(np.trace(fast[:3, :3]))
    assert traces[0] < traces[1] < traces[2]


def test_roi_search_uses_the_prediction_and_falls_back_to_the_full_frame(
    camera: UnderwaterCamera, estimator: PoseEstimator
) -> None:
    x = [-1.0, 0.2, 0.05, 0.15]
    frame = camera.render(x, 3)
    hit = estimator.estimate(frame, predicted=np.asarray(x) + np.array([0.03, -0.03, 0.01, 0.02]))
    assert isinstance(hit, PoseEstimate) and hit.roi_used
    miss = estimator.estimate(frame, predicted=[-1.0, -0.4, 0.3, -0.3])
    assert isinstance(miss, PoseEstimate) and not miss.roi_used
    assert np.allclose(hit.x, miss.x, atol=0.01)


def test_estimates_beyond_the_configured_range_are_rejected(camera: UnderwaterCamera) -> None:
    est = PoseEstimator(default_config(vision__max_range_m=0.9))
    result = est.estimate(camera.render([-1.2, 0.0, 0.0, 0.0], 0))
    assert isinstance(result, NoEstimate) and result.reason is Reason.OUT_OF_RANGE


class _FindsNothing:
    """A detector stand-in that finds no marker, counting its calls."""

    def __init__(self) -> None:
        self.calls = 0

    def detectMarkers(self, img: np.ndarray) -> tuple[tuple[()], None, tuple[()]]:
        self.calls += 1
        return (), None, ()


def test_the_one_window_detection_gives_the_poses_of_the_three_windows(
    camera: UnderwaterCamera, estimator: PoseEstimator
) -> None:
    """vision.fast_threshold_window_px: the marker found with one threshold window is
    refined from the coarse corners of that window, which may differ from the three's by
    a pixel: the estimates agree within their own standard deviation (200 poses: 126
    identical, the largest difference 1.05 sigma) and are as close to the truth."""
    assert CFG.vision.fast_threshold_window_px > 0 and estimator._fast_detector is not None
    three = PoseEstimator(default_config(vision__fast_threshold_window_px=0))
    assert three._fast_detector is None
    poses = random_poses_in_view(camera, 40, 0.4, 1.5, seed=5)
    err_fast, err_three, identical = [], [], 0
    for k, x in enumerate(poses):
        frame = camera.render(x, k)
        fast, full = estimator.estimate(frame, x), three.estimate(frame, x)
        assert isinstance(fast, PoseEstimate) and isinstance(full, PoseEstimate), (x, fast, full)
        sigma = np.sqrt(np.diag(np.asarray(full.cov)))
        assert np.all(np.abs(np.asarray(fast.state) - full.state) <= 2.0 * sigma), (x, fast, full)
        identical += bool(np.array_equal(fast.state, full.state))
        err_fast.append(float(np.linalg.norm(fast.x[:3] - np.asarray(x[:3]))))
        err_three.append(float(np.linalg.norm(full.x[:3] - np.asarray(x[:3]))))
    assert identical >= len(poses) // 3
    assert np.median(err_fast) <= 1.2 * np.median(err_three) + 1e-4


def test_where_one_window_finds_no_marker_the_three_windows_still_do(
    camera: UnderwaterCamera,
) -> None:
    est = PoseEstimator(CFG)
    stub = _FindsNothing()
    est._fast_detector = stub
    x = [-0.8, 0.05, 0.02, 0.1]
    found = est.estimate(camera.render(x, 4), x)
    assert stub.calls >= 1
    assert isinstance(found, PoseEstimate) and np.allclose(found.x, x, atol=0.01)
    # a frame without the target: one window, then the three, then the opening: no_target
    calls = stub.calls
    water = est.estimate(camera.render(x, 5, target_visible=False), x)
    assert isinstance(water, NoEstimate) and water.reason == Reason.NO_TARGET
    assert stub.calls > calls


def test_a_threshold_window_below_opencvs_smallest_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"vision\.fast_threshold_window_px"):
        default_config(vision__fast_threshold_window_px=2)
