"""Calibration targets in images: checkerboard and ChArUco corners, and the board's pose by PnP.

Used by `lmls sfm` (a board fixes the reconstruction's scale) and `lmls
calibrate` (the target's pose in the camera for hand-eye calibration). Board
points are in metres in the board's frame: x along its columns of inner
corners, y along its rows, z out of the board.

A checkerboard whose inner-corner counts sum to an even number looks the same
turned by 180 degrees, so OpenCV may number its corners from either end; use an
odd sum (e.g. 9 x 6) where the orientation matters, or resolve it from context
as `lmls sfm` does.
"""

from __future__ import annotations

import numpy as np

from lmls import geometry

__all__ = ["charuco_points", "checkerboard_points", "is_symmetric_checkerboard", "pose_from_points"]


def is_symmetric_checkerboard(cols: int, rows: int) -> bool:
    """Whether a checkerboard of cols x rows inner corners maps onto itself under a 180-degree turn."""
    return (cols + rows) % 2 == 0


def checkerboard_points(
    image: np.ndarray, cols: int, rows: int, square: float, fast: bool = False
) -> tuple[np.ndarray, np.ndarray] | None:
    """(board points (N, 3) metres, image points (N, 2) pixels) of a checkerboard in an RGB image, or None."""
    import cv2

    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | (cv2.CALIB_CB_FAST_CHECK if fast else 0)
    found, corners = cv2.findChessboardCorners(gray, (cols, rows), flags=flags)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), criteria)
    grid = np.mgrid[:cols, :rows].T.reshape(-1, 2) * square
    return np.c_[grid, np.zeros(len(grid))].astype(np.float64), corners.reshape(-1, 2).astype(np.float64)


def charuco_points(
    image: np.ndarray, cols: int, rows: int, square: float, marker: float, dictionary: str, minimum: int = 6
) -> tuple[np.ndarray, np.ndarray] | None:
    """Like `checkerboard_points` for a ChArUco board of (cols + 1) x (rows + 1) squares; None below `minimum`
    corners. ChArUco corners carry their ids, so the orientation is never ambiguous."""
    import cv2

    board = cv2.aruco.CharucoBoard(
        (cols + 1, rows + 1), square, marker, cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    )
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
    if ids is None or len(ids) < minimum:
        return None
    object_points, image_points = board.matchImagePoints(corners, ids)
    return object_points.reshape(-1, 3).astype(np.float64), image_points.reshape(-1, 2).astype(np.float64)


def pose_from_points(
    object_points: np.ndarray, image_points: np.ndarray, camera_matrix: np.ndarray, distortion: np.ndarray
) -> np.ndarray | None:
    """transform_board_to_camera (4, 4, OpenCV convention, metres) by PnP, or None where it fails."""
    import cv2

    ok, rvec, tvec = cv2.solvePnP(object_points, image_points, camera_matrix, distortion)
    if not ok:
        return None
    return geometry.from_rotation_vector(rvec.reshape(3), tvec.reshape(3))
