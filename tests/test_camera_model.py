"""A real lens and a vehicle that tilts: the calibration file, the distortion both ends share,
and the 6-DOF pose on frames of a pitched and rolled vehicle."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.config import ConfigError, default_config
from common.optics import (
    CalibrationError,
    Intrinsics,
    calibrated_fov_deg,
    camera_pose,
    load_calibration,
    state_from_camera_pose,
)
from services.simplant.camera import UnderwaterCamera, random_poses_in_view
from services.vision.estimator import PoseEstimate, PoseEstimator
from tests._camera_support import DIST, K, write_calibration


def test_distortion_is_opencvs_and_undistortion_inverts_it(tmp_path: Path) -> None:
    intr = load_calibration(write_calibration(tmp_path / "c.yaml"), 640, 480)
    assert intr.distorted and intr.fx == 470.0 and intr.cy == 236.0
    pts = np.random.default_rng(0).uniform([0, 0], [640, 480], (400, 2))
    norm = (pts - [intr.cx, intr.cy]) / [intr.fx, intr.fy]
    obj = np.column_stack((norm, np.ones(len(norm))))
    cv_px, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, DIST)
    assert np.abs(intr.distort(pts) - cv_px.reshape(-1, 2)).max() < 1e-9
    assert np.abs(intr.undistort(intr.distort(pts)) - pts).max() < 1e-6
    # barrel distortion squeezes a wider field into the image than K alone shows
    a, b = calibrated_fov_deg(intr)
    assert a > 2 * math.degrees(math.atan(320 / 470.0)) and 50 < b < 90


def test_a_bad_calibration_file_is_refused_naming_the_file_and_the_key(tmp_path: Path) -> None:
    for name, kwargs, match in (
        ("size.yaml", {"size": (1280, 720)}, "calibrated at 1280x720"),
        ("prism.yaml", {"dist": np.zeros((1, 12))}, "12 distortion coefficients"),
        ("nan.yaml", {"K": np.full((3, 3), np.nan)}, "finite"),
        ("skew.yaml", {"K": np.array([[470.0, 3.0, 320], [0, 470, 240], [0, 0, 1]])}, "fx, 0, cx"),
    ):
        path = write_calibration(tmp_path / name, **kwargs)
        with pytest.raises(CalibrationError, match=match):
            load_calibration(path, 640, 480)
        with pytest.raises(ConfigError, match=r"camera\.calibration_file"):
            default_config(camera__calibration_file=str(path), camera__a_deg=40.0)
    (tmp_path / "junk.yaml").write_text("not: [a calibration")
    with pytest.raises(ConfigError, match="calibration"):
        default_config(camera__calibration_file=str(tmp_path / "junk.yaml"))
    with pytest.raises(ConfigError, match="not found"):
        default_config(camera__calibration_file=str(tmp_path / "missing.yaml"))


def test_angles_of_view_beyond_what_the_calibrated_lens_sees_are_refused(tmp_path: Path) -> None:
    narrow = write_calibration(
        tmp_path / "narrow.yaml", K=np.array([[560.0, 0, 320], [0, 560, 240], [0, 0, 1]]),
        dist=np.zeros((1, 5)),
    )  # fmt: skip
    a, b = calibrated_fov_deg(load_calibration(narrow, 640, 480))
    with pytest.raises(ConfigError, match=r"'camera.a_deg' = 70 deg.*sees only"):
        default_config(camera__calibration_file=str(narrow))
    cfg = default_config(
        camera__calibration_file=str(narrow), camera__a_deg=a - 0.1, camera__b_deg=b - 0.1
    )
    assert Intrinsics.from_config(cfg).fx == 560.0


def test_renderer_and_estimator_share_the_lens(tmp_path: Path) -> None:
    cfg = default_config(camera__calibration_file=str(write_calibration(tmp_path / "c.yaml")))
    cam = UnderwaterCamera(cfg, 1)
    est = PoseEstimator(cfg)
    # the negative control: the same frames read as if the lens were an ideal pinhole
    pinhole = PoseEstimator(cfg)
    pinhole.intrinsics = dataclasses.replace(cam.intrinsics, dist=())
    errors, corner_err, pinhole_errors = [], [], []
    for k, x in enumerate(random_poses_in_view(cam, 30, 0.5, 1.5, seed=3)):
        image = cam.render(x, k)
        result = est.estimate(image)
        assert isinstance(result, PoseEstimate), result
        errors.append(float(np.linalg.norm(result.x[:3] - np.asarray(x[:3]))))
        # the corners the estimator found, through the lens, are where the renderer drew them
        drawn, _ = cam.marker_corners_px(x)
        found = cam.intrinsics.distort(np.asarray(result.corners_px))
        corner_err.append(float(np.abs(found - drawn).max()))
        bad = pinhole.estimate(image)
        if isinstance(bad, PoseEstimate):
            pinhole_errors.append(float(np.linalg.norm(bad.x[:3] - np.asarray(x[:3]))))
    print(
        f"through the lens: median {1e3 * np.median(errors):.2f} mm, p95"
        f" {1e3 * np.percentile(errors, 95):.2f} mm, corners {np.median(corner_err):.2f} px;"
        f" as a pinhole: {len(pinhole_errors)}/30 accepted, median"
        f" {1e3 * np.median(pinhole_errors) if pinhole_errors else float('nan'):.1f} mm"
    )
    assert np.median(errors) < 0.003 and np.percentile(errors, 95) < 0.015
    assert np.median(corner_err) < 0.5
    assert len(pinhole_errors) < 15 or np.median(pinhole_errors) > 10 * np.median(errors)


def test_the_camera_pose_carries_roll_and_pitch_and_the_state_keeps_the_yaw() -> None:
    x = [-0.8, 0.1, 0.05, 0.2]
    R_level, _ = camera_pose(x)
    R, t = camera_pose(x, attitude=(0.1, -0.15))
    assert not np.allclose(R, R_level)
    assert np.allclose(t, -R @ np.array(x[:3]))  # the optical centre does not move
    state, tilt = state_from_camera_pose(R, t)
    assert np.allclose(state, x, atol=1e-12)  # yaw = psi whatever the roll and pitch
    assert math.isclose(tilt, math.acos(math.cos(0.1) * math.cos(0.15)), rel_tol=1e-9)
    # pitch nose up: the target (ahead, level) moves down in the image
    cfg = default_config()
    cam = UnderwaterCamera(cfg, 1)
    up, _ = cam.marker_corners_px([-0.8, 0.0, 0.0, 0.0], attitude=(0.0, 0.1))
    level, _ = cam.marker_corners_px([-0.8, 0.0, 0.0, 0.0])
    assert up[:, 1].mean() > level[:, 1].mean() + 30


def test_the_6dof_pose_reads_a_pitched_and_rolled_vehicle_the_4dof_fit_cannot() -> None:
    cfg = default_config()
    cam = UnderwaterCamera(cfg, 2)
    six = PoseEstimator(default_config(vision__pose="6dof"))
    four = PoseEstimator(cfg)
    rng = np.random.default_rng(11)
    e6, e4, yaw6 = [], [], []
    for k, x in enumerate(random_poses_in_view(cam, 40, 0.6, 1.4, seed=5)):
        att = (float(rng.uniform(-0.08, 0.08)), float(rng.uniform(-0.12, 0.12)))
        if not cam.sees_whole_target(x, 6.0, attitude=att):
            continue
        image = cam.render(x, k, attitude=att)
        r6, r4 = six.estimate(image), four.estimate(image)
        if isinstance(r6, PoseEstimate):
            e6.append(float(np.linalg.norm(r6.x[:3] - np.asarray(x[:3]))))
            yaw6.append(abs(math.remainder(float(r6.x[3]) - x[3], 2 * math.pi)))
        if isinstance(r4, PoseEstimate):
            e4.append(float(np.linalg.norm(r4.x[:3] - np.asarray(x[:3]))))
    print(
        f"6-DOF on tilted frames: n={len(e6)}, position median {1e3 * np.median(e6):.1f} mm,"
        f" yaw median {math.degrees(float(np.median(yaw6))):.2f} deg; 4-DOF fit: n={len(e4)},"
        f" median {1e3 * np.median(e4) if e4 else float('nan'):.1f} mm"
    )
    assert len(e6) >= 25
    assert np.median(e6) < 0.01 and math.degrees(float(np.median(yaw6))) < 1.0
    assert not e4 or np.median(e4) > 2 * np.median(e6)
