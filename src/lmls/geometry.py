"""SE(3) geometry: rigid transforms, quaternions, action encodings, frame changes.

The only module in lmls that does matrix algebra on poses. Conventions:

- A transform is a (..., 4, 4) float64 array `[[R, t], [0, 0, 0, 1]]` with R in
  SO(3). Names say both frames: `transform_camera_to_world` maps points in the
  camera frame to the world frame (p_w = T p_c); it is also the camera's pose in
  the world.
- A camera pose P_t is `transform_camera_to_world` at frame t. The action between
  frames t and t+1 is the relative transform T_{t,t+1} = P_t^-1 P_{t+1}: the
  motion of the camera expressed in the camera frame at t (paper, supplement
  "Data Collection Details").
- Quaternions carry their component order explicitly: "xyzw" (scalar last:
  scipy, ROS, the authors' recordings) or "wxyz" (scalar first: MuJoCo).
- Action encodings of a relative transform (paper, supplement "Training
  Details"): `translation` (3-d, metres), `matrix` (12-d: the first three rows,
  row-major), and `direction` (the authors' code: the unit translation, with its
  length returned separately as the step size in metres).
- Camera-frame motion to robot-frame motion with the hand-eye transform T_cr
  (paper, supplement "Hardware Setup", eq. 1-2): T_r = T_cr^-1 T_c T_cr.
"""

from __future__ import annotations

import enum
from typing import Literal

import numpy as np

from lmls.errors import GeometryError, UnknownNameError

__all__ = [
    "QUAT_UNIT_TOLERANCE",
    "ActionEncoding",
    "CameraConvention",
    "QuatOrder",
    "action_dim",
    "camera_motion_to_robot_motion",
    "check_se3",
    "check_unit_quaternions",
    "clamp_motion",
    "compose",
    "decode_action",
    "encode_action",
    "from_rotation_vector",
    "identity",
    "interpolate_poses",
    "inverse",
    "is_se3",
    "make_transform",
    "matrix_to_quat",
    "opengl_to_opencv_camera",
    "pose_from_position_quat",
    "pose_to_position_quat",
    "project_to_so3",
    "quat_to_matrix",
    "random_offset",
    "relative_transform",
    "relative_transforms",
    "robot_motion_to_camera_motion",
    "rotation_angle",
    "rotation_distance",
    "rotation_vector",
    "to_opencv_camera",
    "translation_distance",
    "translations",
    "with_translation",
]


def _rotation() -> type:
    """scipy's Rotation, imported on first use (scipy.spatial costs about 0.4 s, which the CLI's help should not)."""
    from scipy.spatial.transform import Rotation

    return Rotation


QuatOrder = Literal["xyzw", "wxyz"]

DEFAULT_ATOL = 1e-5
"""Tolerance for rigidity checks: |R^T R - I|, |det R - 1| and the last row."""


class ActionEncoding(str, enum.Enum):
    """How a relative camera transform is turned into an action vector."""

    TRANSLATION = "translation"
    """3-d translation in metres, camera frame (the paper's translation tasks)."""
    MATRIX = "matrix"
    """12-d: the first three rows of the 4x4 transform (the paper's knob task)."""
    DIRECTION = "direction"
    """3-d unit translation; the step length is kept separately (the authors' code)."""

    @classmethod
    def parse(cls, name: str | ActionEncoding) -> ActionEncoding:
        """The encoding called `name`; raises UnknownNameError listing the valid ones."""
        if isinstance(name, ActionEncoding):
            return name
        try:
            return cls(name)
        except ValueError:
            raise UnknownNameError("action encoding", name, [e.value for e in cls]) from None


_ACTION_DIMS = {ActionEncoding.TRANSLATION: 3, ActionEncoding.MATRIX: 12, ActionEncoding.DIRECTION: 3}


def action_dim(encoding: ActionEncoding | str) -> int:
    """Length of the action vector of `encoding`."""
    return _ACTION_DIMS[ActionEncoding.parse(encoding)]


# --- Construction and validation -------------------------------------------------------------


def identity(batch_shape: tuple[int, ...] = ()) -> np.ndarray:
    """Identity transforms of shape (*batch_shape, 4, 4)."""
    return np.broadcast_to(np.eye(4), (*batch_shape, 4, 4)).copy()


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Builds (..., 4, 4) transforms from (..., 3, 3) rotations and (..., 3) translations."""
    rotation = np.asarray(rotation, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    batch = np.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    out = identity(batch)
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    return out


def _rigidity_errors(transform: np.ndarray, atol: float) -> list[str]:
    """What (if anything) stops `transform` from being a rigid transform."""
    if transform.shape[-2:] != (4, 4):
        return [f"shape {transform.shape} is not (..., 4, 4)"]
    if not np.all(np.isfinite(transform)):
        return ["it has NaN or infinite entries"]
    problems = []
    bottom = transform[..., 3, :]
    if np.abs(bottom - np.array([0.0, 0.0, 0.0, 1.0])).max(initial=0.0) > atol:
        problems.append("its last row is not [0, 0, 0, 1]")
    rotation = transform[..., :3, :3]
    gram = np.swapaxes(rotation, -1, -2) @ rotation
    ortho = np.abs(gram - np.eye(3)).max(initial=0.0)
    if ortho > atol:
        problems.append(f"its rotation is not orthonormal (|R^T R - I| = {ortho:.2g})")
    det = np.linalg.det(rotation) if rotation.size else np.ones(0)
    if np.abs(det - 1.0).max(initial=0.0) > max(atol, 3 * ortho):
        problems.append(f"its rotation has determinant {np.min(det):.4g}, not +1")
    return problems


def is_se3(transform: np.ndarray, atol: float = DEFAULT_ATOL) -> bool:
    """Whether every transform in the (..., 4, 4) array is rigid and finite."""
    return not _rigidity_errors(np.asarray(transform, dtype=np.float64), atol)


def check_se3(transform: np.ndarray, what: str = "transform", atol: float = DEFAULT_ATOL) -> np.ndarray:
    """Returns `transform` as float64 if rigid and finite, else raises GeometryError.

    `what` names the thing in the message, e.g. "pose of frame 12 in poses.csv".
    """
    transform = np.asarray(transform, dtype=np.float64)
    problems = _rigidity_errors(transform, atol)
    if problems:
        raise GeometryError(f"{what} is not a rigid transform: {'; '.join(problems)}")
    return transform


def project_to_so3(matrix: np.ndarray) -> np.ndarray:
    """The rotation nearest (Frobenius norm) to each (..., 3, 3) matrix, via SVD."""
    u, _, vt = np.linalg.svd(np.asarray(matrix, dtype=np.float64))
    det = np.linalg.det(u @ vt)
    fix = np.ones_like(u[..., 0, :])
    fix[..., 2] = np.sign(det) + (det == 0)
    return (u * fix[..., None, :]) @ vt


# --- Group operations ------------------------------------------------------------------------


def translations(transform: np.ndarray) -> np.ndarray:
    """The translation part of transforms: (..., 4, 4) -> (..., 3)."""
    return np.asarray(transform)[..., :3, 3]


def inverse(transform: np.ndarray) -> np.ndarray:
    """T^-1 = [[R^T, -R^T t], [0, 1]] for (..., 4, 4) rigid transforms."""
    transform = np.asarray(transform, dtype=np.float64)
    rot_t = np.swapaxes(transform[..., :3, :3], -1, -2)
    return make_transform(rot_t, -(rot_t @ transform[..., :3, 3:4])[..., 0])


def compose(*transforms: np.ndarray) -> np.ndarray:
    """The product T_1 T_2 ... T_n (broadcast over leading dimensions)."""
    if not transforms:
        return identity()
    out = np.asarray(transforms[0], dtype=np.float64)
    for transform in transforms[1:]:
        out = out @ np.asarray(transform, dtype=np.float64)
    return out


def relative_transform(pose_a: np.ndarray, pose_b: np.ndarray) -> np.ndarray:
    """T_ab = P_a^-1 P_b: the motion from pose a to pose b in the frame of pose a."""
    return inverse(pose_a) @ np.asarray(pose_b, dtype=np.float64)


def relative_transforms(poses: np.ndarray, stride: int = 1) -> np.ndarray:
    """T_{t,t+stride} = P_t^-1 P_{t+stride} for a (T, 4, 4) trajectory: (T - stride, 4, 4)."""
    poses = np.asarray(poses, dtype=np.float64)
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    return relative_transform(poses[:-stride], poses[stride:])


def rotation_angle(transform: np.ndarray) -> np.ndarray:
    """Rotation angle in radians of each (..., 4, 4) transform (or (..., 3, 3) rotation)."""
    transform = np.asarray(transform, dtype=np.float64)
    rotation = transform[..., :3, :3]
    cos = (np.trace(rotation, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def rotation_vector(transform: np.ndarray) -> np.ndarray:
    """Axis-angle vector (..., 3) of each (..., 4, 4) transform's rotation: unit axis times angle (radians)."""
    rotation = np.asarray(transform, dtype=np.float64)[..., :3, :3]
    flat = _rotation().from_matrix(rotation.reshape(-1, 3, 3)).as_rotvec()
    return flat.reshape(*rotation.shape[:-2], 3)


def from_rotation_vector(rotvec: np.ndarray, translation: np.ndarray | None = None) -> np.ndarray:
    """The (..., 4, 4) transform rotating by axis-angle `rotvec` (radians) and translating by `translation`."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    rotation = _rotation().from_rotvec(rotvec.reshape(-1, 3)).as_matrix().reshape(*rotvec.shape[:-1], 3, 3)
    shift = np.zeros(rotvec.shape) if translation is None else np.asarray(translation, dtype=np.float64)
    return make_transform(rotation, shift)


def random_offset(rng: np.random.Generator, translation: float, rotation: float) -> np.ndarray:
    """A (4, 4) transform translating by `translation` metres along a direction uniform on the sphere and rotating
    by `rotation` radians about an axis drawn the same way (independently)."""
    direction, axis = rng.normal(size=(2, 3))
    direction /= np.linalg.norm(direction)
    axis /= np.linalg.norm(axis)
    return from_rotation_vector(axis * rotation, direction * translation)


def clamp_motion(motion: np.ndarray, max_translation: float, max_rotation: float) -> np.ndarray:
    """A relative motion (4, 4) shortened to at most `max_translation` metres and `max_rotation`
    radians: the translation is scaled along its direction and the rotation about its axis."""
    motion = np.asarray(motion, dtype=np.float64)
    translation = motion[:3, 3]
    length = float(np.linalg.norm(translation))
    if length > max_translation:
        translation = translation * (max_translation / length)
    rotvec = rotation_vector(motion)
    angle = float(np.linalg.norm(rotvec))
    if angle > max_rotation:
        rotvec = rotvec * (max_rotation / angle)
    return from_rotation_vector(rotvec, translation)


def translation_distance(pose_a: np.ndarray, pose_b: np.ndarray) -> np.ndarray:
    """Distance in metres between the origins of two (..., 4, 4) poses."""
    return np.linalg.norm(np.asarray(pose_a)[..., :3, 3] - np.asarray(pose_b)[..., :3, 3], axis=-1)


def rotation_distance(pose_a: np.ndarray, pose_b: np.ndarray) -> np.ndarray:
    """Angle in radians of the rotation between two (..., 4, 4) poses."""
    return rotation_angle(relative_transform(pose_a, pose_b))


def with_translation(pose: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """`pose` (4, 4) with its translation replaced by `translation` (3,), its rotation kept."""
    return make_transform(np.asarray(pose, dtype=np.float64)[:3, :3], translation)


# --- Frame changes ---------------------------------------------------------------------------


def camera_motion_to_robot_motion(motion_camera: np.ndarray, transform_robot_to_camera: np.ndarray) -> np.ndarray:
    """T_r = T_cr^-1 T_c T_cr (paper, supplement eq. 2).

    `motion_camera` is the camera's relative motion T_{c0 c1} (camera frame);
    `transform_robot_to_camera` is the hand-eye transform T_cr: it maps points in
    the robot's end-effector (flange) frame to the camera frame, i.e. it is the
    flange's pose seen from the camera. The result is the flange's relative
    motion T_{r0 r1} in the flange frame.
    """
    t_cr = np.asarray(transform_robot_to_camera, dtype=np.float64)
    return inverse(t_cr) @ np.asarray(motion_camera, dtype=np.float64) @ t_cr


def robot_motion_to_camera_motion(motion_robot: np.ndarray, transform_robot_to_camera: np.ndarray) -> np.ndarray:
    """The inverse frame change: T_c = T_cr T_r T_cr^-1."""
    t_cr = np.asarray(transform_robot_to_camera, dtype=np.float64)
    return t_cr @ np.asarray(motion_robot, dtype=np.float64) @ inverse(t_cr)


def opengl_to_opencv_camera(pose: np.ndarray) -> np.ndarray:
    """Re-expresses (..., 4, 4) camera poses from the OpenGL/MuJoCo camera convention
    (x right, y up, looking along -z) in the OpenCV/COLMAP one (x right, y down,
    looking along +z): P_cv = P_gl diag(1, -1, -1, 1). The map is its own inverse.
    """
    return np.asarray(pose, dtype=np.float64) @ np.diag([1.0, -1.0, -1.0, 1.0])


class CameraConvention(str, enum.Enum):
    """Axis convention of a camera pose."""

    OPENCV = "opencv"
    """x right, y down, looking along +z (OpenCV, COLMAP, lmls datasets)."""
    OPENGL = "opengl"
    """x right, y up, looking along -z (OpenGL, MuJoCo, ARKit, RealSense T265)."""


def to_opencv_camera(pose: np.ndarray, convention: CameraConvention | str) -> np.ndarray:
    """Camera poses in `convention` re-expressed in the OpenCV convention."""
    if CameraConvention(convention) is CameraConvention.OPENGL:
        return opengl_to_opencv_camera(pose)
    return np.asarray(pose, dtype=np.float64)


def interpolate_poses(times: np.ndarray, poses: np.ndarray, query_times: np.ndarray) -> np.ndarray:
    """Poses at `query_times` from (N, 4, 4) `poses` sampled at increasing `times`:
    positions linearly, rotations by spherical linear interpolation. Queries outside
    [times[0], times[-1]] are clamped to the end poses."""
    from scipy.spatial.transform import Slerp

    times = np.asarray(times, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    if len(times) != len(poses) or len(times) < 2 or np.any(np.diff(times) <= 0):
        raise GeometryError("interpolation needs >= 2 poses at strictly increasing times")
    query = np.clip(np.asarray(query_times, dtype=np.float64), times[0], times[-1])
    position = np.stack([np.interp(query, times, poses[:, k, 3]) for k in range(3)], axis=-1)
    rotation = Slerp(times, _rotation().from_matrix(poses[:, :3, :3]))(query).as_matrix()
    return make_transform(rotation, position)


# --- Quaternions -----------------------------------------------------------------------------


def _check_order(order: str) -> None:
    if order not in ("xyzw", "wxyz"):
        raise UnknownNameError("quaternion order", order, ["xyzw", "wxyz"])


QUAT_UNIT_TOLERANCE = 0.01
"""How far a recorded quaternion's norm may be from 1 to be normalised rather than refused (1%: rounding of a
unit quaternion printed to 3 digits; a norm further off says the columns are not a quaternion)."""


def check_unit_quaternions(
    quat: np.ndarray, what: str | None = "quaternion", first: int = 1, tolerance: float = QUAT_UNIT_TOLERANCE
) -> None:
    """Raises GeometryError naming the first of the (N, 4) quaternions whose norm is off 1 by more than
    `tolerance` ("`what` k", counting from `first`; no name when `what` is None) and its norm."""
    norms = np.linalg.norm(np.asarray(quat, dtype=np.float64).reshape(-1, 4), axis=-1)
    bad = np.flatnonzero(~(np.abs(norms - 1.0) <= tolerance))  # NaN counts as bad
    if bad.size:
        where = "" if what is None else f"{what} {int(bad[0]) + first}: its "
        more = f" ({bad.size} such rows)" if bad.size > 1 else ""
        raise GeometryError(
            f"{where}quaternion has norm {norms[bad[0]]:.4g}, not 1 within {tolerance:g}{more}; a rotation needs a "
            "unit quaternion"
        )


def quat_to_matrix(quat: np.ndarray, order: QuatOrder) -> np.ndarray:
    """(..., 4) unit quaternions in the stated component order -> (..., 3, 3) rotations.

    Quaternions are normalised first; a zero or non-finite quaternion raises GeometryError.
    """
    _check_order(order)
    quat = np.asarray(quat, dtype=np.float64)
    if quat.shape[-1] != 4:
        raise GeometryError(f"a quaternion has 4 components, got shape {quat.shape}")
    norm = np.linalg.norm(quat, axis=-1, keepdims=True)
    if not np.all(np.isfinite(quat)) or np.any(norm < 1e-8):
        raise GeometryError("quaternion is zero or has NaN/infinite components")
    xyzw = quat if order == "xyzw" else np.roll(quat, -1, axis=-1)
    flat = (xyzw / norm).reshape(-1, 4)
    return _rotation().from_quat(flat).as_matrix().reshape(*quat.shape[:-1], 3, 3)


def matrix_to_quat(rotation: np.ndarray, order: QuatOrder) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions with non-negative scalar part."""
    _check_order(order)
    rotation = np.asarray(rotation, dtype=np.float64)
    flat = _rotation().from_matrix(rotation.reshape(-1, 3, 3)).as_quat()  # xyzw
    flat = np.where(flat[:, 3:4] < 0, -flat, flat)
    if order == "wxyz":
        flat = np.roll(flat, 1, axis=-1)
    return flat.reshape(*rotation.shape[:-2], 4)


def pose_from_position_quat(position: np.ndarray, quat: np.ndarray, order: QuatOrder) -> np.ndarray:
    """(..., 3) positions and (..., 4) quaternions -> (..., 4, 4) poses."""
    position = np.asarray(position, dtype=np.float64)
    if position.shape[-1] != 3:
        raise GeometryError(f"a position has 3 components, got shape {position.shape}")
    if not np.all(np.isfinite(position)):
        raise GeometryError("position has NaN or infinite components")
    return make_transform(quat_to_matrix(quat, order), position)


def pose_to_position_quat(pose: np.ndarray, order: QuatOrder) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4, 4) poses -> ((..., 3) positions, (..., 4) quaternions in `order`)."""
    pose = np.asarray(pose, dtype=np.float64)
    return pose[..., :3, 3].copy(), matrix_to_quat(pose[..., :3, :3], order)


# --- Action encodings ------------------------------------------------------------------------

_MIN_STEP = 1e-9
"""Translations shorter than this (metres) have no direction: they encode as zero."""


def encode_action(motion: np.ndarray, encoding: ActionEncoding | str) -> np.ndarray:
    """Relative transforms (..., 4, 4) -> action vectors (..., action_dim(encoding)).

    `direction` returns unit vectors (zero for a motion shorter than 1e-9 m); get the
    step lengths with `np.linalg.norm(motion[..., :3, 3], axis=-1)`.
    """
    encoding = ActionEncoding.parse(encoding)
    motion = np.asarray(motion, dtype=np.float64)
    translation = motion[..., :3, 3]
    if encoding is ActionEncoding.TRANSLATION:
        return translation.copy()
    if encoding is ActionEncoding.MATRIX:
        return motion[..., :3, :].reshape(*motion.shape[:-2], 12).copy()
    length = np.linalg.norm(translation, axis=-1, keepdims=True)
    return np.where(length > _MIN_STEP, translation / np.maximum(length, _MIN_STEP), 0.0)


def decode_action(
    action: np.ndarray, encoding: ActionEncoding | str, step_size: float | np.ndarray | None = None
) -> np.ndarray:
    """Action vectors (..., action_dim) -> relative transforms (..., 4, 4).

    `translation`: pure translations. `matrix`: the 3x4 block, its rotation projected
    onto SO(3) (a network's output need not be orthonormal). `direction`: the
    direction normalised and scaled by `step_size` metres (required; the authors'
    robot used 0.04).
    """
    encoding = ActionEncoding.parse(encoding)
    action = np.asarray(action, dtype=np.float64)
    dim = action_dim(encoding)
    if action.shape[-1] != dim:
        raise GeometryError(f"a {encoding.value} action has {dim} components, got shape {action.shape}")
    if not np.all(np.isfinite(action)):
        raise GeometryError(f"{encoding.value} action has NaN or infinite components")
    batch = action.shape[:-1]
    if encoding is ActionEncoding.TRANSLATION:
        return make_transform(np.broadcast_to(np.eye(3), (*batch, 3, 3)), action)
    if encoding is ActionEncoding.MATRIX:
        block = action.reshape(*batch, 3, 4)
        return make_transform(project_to_so3(block[..., :3]), block[..., 3])
    if step_size is None:
        raise GeometryError("decoding a direction action needs step_size (metres per step)")
    length = np.linalg.norm(action, axis=-1, keepdims=True)
    unit = np.where(length > _MIN_STEP, action / np.maximum(length, _MIN_STEP), 0.0)
    step = np.asarray(step_size, dtype=np.float64)[..., None]
    return make_transform(np.broadcast_to(np.eye(3), (*batch, 3, 3)), unit * step)


# --- Similarity transforms: scale-free reconstructions (structure from motion) ---------------

__all__ += ["apply_similarity", "compute_similarity_alignment", "scale_translations"]


def scale_translations(transform: np.ndarray, scale: float | np.ndarray) -> np.ndarray:
    """(..., 4, 4) transforms with their translations multiplied by `scale`, rotations kept.

    A change of length unit, e.g. structure-from-motion units to metres: relative
    transforms of scaled poses are the scaled relative transforms.
    """
    transform = np.asarray(transform, dtype=np.float64)
    scale = np.asarray(scale, dtype=np.float64)
    return make_transform(transform[..., :3, :3], transform[..., :3, 3] * scale[..., None])


def compute_similarity_alignment(
    source_points: np.ndarray, target_points: np.ndarray, use_scale: bool = True
) -> tuple[float, np.ndarray]:
    """Least-squares similarity from (N, 3) `source_points` to (N, 3) `target_points`
    (Umeyama 1991, eq. 40-42): returns (s, transform_source_to_target) minimising
    sum |target - (R s source + t)|^2. With `use_scale=False`, s is 1 (a rigid fit).
    Needs N >= 3 points not all on one line; raises GeometryError otherwise.
    """
    source = np.asarray(source_points, dtype=np.float64)
    target = np.asarray(target_points, dtype=np.float64)
    if source.ndim != 2 or source.shape[1] != 3 or source.shape != target.shape or len(source) < 3:
        raise GeometryError(f"alignment needs two (N, 3) point sets with N >= 3, got {source.shape}, {target.shape}")
    source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
    source_centred, target_centred = source - source_mean, target - target_mean
    covariance = target_centred.T @ source_centred / len(source)  # (3, 3)
    u, singular, vt = np.linalg.svd(covariance)
    if singular[1] < 1e-12 * max(singular[0], 1e-300):
        raise GeometryError("alignment is undetermined: the points lie on a line or coincide")
    sign = np.array([1.0, 1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0])
    rotation = (u * sign) @ vt
    variance = float(np.mean(np.sum(source_centred**2, axis=1)))
    scale = float(np.sum(singular * sign) / variance) if use_scale else 1.0
    return scale, make_transform(rotation, target_mean - scale * rotation @ source_mean)


def apply_similarity(poses: np.ndarray, scale: float, transform_source_to_target: np.ndarray) -> np.ndarray:
    """(..., 4, 4) poses camera->source re-expressed as camera->target after the similarity
    p_target = R s p_source + t: T_source_to_target · scale_translations(P, s)."""
    return np.asarray(transform_source_to_target, dtype=np.float64) @ scale_translations(poses, scale)
