"""The camera model: projection matches OpenCV, undistortion inverts it to far below 0.01 px."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from vio_backend.core.camera import CameraModel
from vio_backend.core.config import Config

EQUIDISTANT = (0.02, -0.01, 0.003, -0.0005)


def euroc_camera() -> CameraModel:
    return CameraModel.from_config(Config())


def image_grid(camera: CameraModel, n: int = 60) -> np.ndarray:
    """Pixels covering the whole image, corners and borders included."""
    u, v = np.meshgrid(np.linspace(0, camera.width - 1, n), np.linspace(0, camera.height - 1, n))
    return np.stack([u.ravel(), v.ravel()], axis=1)


def test_from_config_reads_euroc_calibration() -> None:
    camera = euroc_camera()
    assert camera.distortion_model == "radtan"
    assert camera.resolution == (752, 480)
    np.testing.assert_allclose(camera.K[0], [458.654, 0.0, 367.215])


@pytest.mark.parametrize("model, coefficients", [
    ("radtan", None), ("equidistant", EQUIDISTANT), ("none", (0, 0, 0, 0))])
def test_round_trip_over_whole_image(model: str, coefficients: tuple | None) -> None:
    base = euroc_camera()
    camera = CameraModel(base.K, model, base.coefficients if coefficients is None
                         else coefficients, base.resolution)
    uv = image_grid(camera)
    xy = camera.undistort(uv)
    depth = np.linspace(0.5, 20.0, len(xy))[:, None]
    reprojected, valid = camera.project(np.hstack([xy, np.ones((len(xy), 1))]) * depth)
    assert valid.all()
    # Normalized error expressed in pixels (times the focal length): < 0.01 px.
    assert np.abs(reprojected - uv).max() < 1e-6
    xy_again = camera.undistort(reprojected)
    assert (np.abs(xy_again - xy) * camera.K[0, 0]).max() < 0.01


def test_projection_matches_opencv() -> None:
    camera = euroc_camera()
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-1, 1, (200, 2)), np.ones(200)]) * rng.uniform(
        1, 10, (200, 1))
    uv, _ = camera.project(points)
    expected, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), camera.K,
                                    camera.coefficients)
    np.testing.assert_allclose(uv, expected.reshape(-1, 2), atol=1e-9)

    fisheye = CameraModel(camera.K, "equidistant", EQUIDISTANT, camera.resolution)
    uv, _ = fisheye.project(points)
    expected, _ = cv2.fisheye.projectPoints(points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                            fisheye.K, fisheye.coefficients)
    np.testing.assert_allclose(uv, expected.reshape(-1, 2), atol=1e-9)


def test_validity_mask() -> None:
    camera = euroc_camera()
    points = np.array([
        [0.0, 0.0, 5.0],     # centre: valid
        [0.0, 0.0, 0.05],    # too close
        [0.0, 0.0, -5.0],    # behind
        [10.0, 0.0, 1.0],    # far outside the field of view (the polynomial would fold it)
        [1.2, 0.0, 1.0],     # just outside the image on the right (u = 777)
    ])
    _, valid = camera.project(points)
    assert valid.tolist() == [True, False, False, False, False]


def test_radtan_fold_back_is_masked() -> None:
    """With k2 = 0 the radtan polynomial turns back at r² = -1/(3 k1): points beyond it
    land inside the image although they are far outside the field of view."""
    base = euroc_camera()
    camera = CameraModel(base.K, "radtan", (-0.3, 0.0, 0.0, 0.0), base.resolution)
    far = np.array([[1.6, 0.0, 1.0]])  # beyond r = 1.054; r_d = 1.6 (1 - 0.3 * 2.56) = 0.37
    u = 1.6 * (1 - 0.3 * 1.6**2) * base.K[0, 0] + base.K[0, 2]
    assert camera.in_image(np.array([[u, base.K[1, 2]]])).all()
    assert not camera.project(far)[1].any()


def test_empty_input() -> None:
    camera = euroc_camera()
    assert camera.undistort(np.zeros((0, 2))).shape == (0, 2)
    uv, valid = camera.project(np.zeros((0, 3)))
    assert uv.shape == (0, 2) and valid.shape == (0,)


def test_unknown_model_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown distortion model"):
        CameraModel(np.eye(3), "kannala", np.zeros(4), (10, 10))
