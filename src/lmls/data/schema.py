"""The features lmls stores per frame, and how it names them in the LeRobot layout.

    observation.images.<camera>  video (H, W, 3): the wrist camera(s), RGB
    observation.camera_pose      float32 (7,): x, y, z, qx, qy, qz, qw — the first camera's
                                 transform_camera_to_world, OpenCV convention, quaternion xyzw
    action                       float32 (12,): T_{t,t+1} = P_t^-1 P_{t+1}, first three rows
                                 (row-major); identity at an episode's last frame
    gripper_label                int64: 1 closed, 0 open, -1 unlabelled
    capture_timestamp            float32: seconds since the episode's first frame, as captured
    <extras>                     float32/int64/bool per-frame features of the source

`timestamp` (frame_index / fps) is what locates a frame in its video; the capture
time of irregularly sampled sources is kept in `capture_timestamp`.
"""

from __future__ import annotations

__all__ = [
    "ACTION_KEY",
    "ACTION_NAMES",
    "CAPTURE_TIME_KEY",
    "EPISODE_GOAL_KEY",
    "EPISODE_INFO_KEY",
    "EPISODE_SUCCESS_KEY",
    "GRIPPER_KEY",
    "IMAGE_PREFIX",
    "LMLS_FORMAT_VERSION",
    "POSE_KEY",
    "POSE_NAMES",
    "camera_key",
    "camera_name",
]

IMAGE_PREFIX = "observation.images."
POSE_KEY = "observation.camera_pose"
POSE_NAMES = ["x", "y", "z", "qx", "qy", "qz", "qw"]
ACTION_KEY = "action"
ACTION_NAMES = ["r00", "r01", "r02", "tx", "r10", "r11", "r12", "ty", "r20", "r21", "r22", "tz"]
GRIPPER_KEY = "gripper_label"
CAPTURE_TIME_KEY = "capture_timestamp"

EPISODE_SUCCESS_KEY = "lmls/success"
EPISODE_GOAL_KEY = "lmls/goal_frame_index"
EPISODE_INFO_KEY = "lmls/info"

LMLS_FORMAT_VERSION = 1
"""Bumped when what lmls stores changes; recorded under info.json's "lmls" section."""


def camera_key(camera: str) -> str:
    """The feature key of a camera: "wrist" -> "observation.images.wrist"."""
    return camera if camera.startswith(IMAGE_PREFIX) else IMAGE_PREFIX + camera


def camera_name(key: str) -> str:
    """The camera of a feature key: "observation.images.wrist" -> "wrist"."""
    return key[len(IMAGE_PREFIX) :] if key.startswith(IMAGE_PREFIX) else key
