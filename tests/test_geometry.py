"""Property tests of lmls.geometry: group axioms, round trips, frame changes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from lmls import geometry as g
from lmls.errors import GeometryError, UnknownNameError

settings.register_profile("lmls", max_examples=60, deadline=None)
settings.load_profile("lmls")

finite = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
quat_components = arrays(np.float64, 4, elements=st.floats(-1, 1, allow_nan=False)).filter(
    lambda q: np.linalg.norm(q) > 0.1
)


@st.composite
def transforms(draw: st.DrawFn) -> np.ndarray:
    quat = draw(quat_components)
    translation = draw(arrays(np.float64, 3, elements=finite))
    return g.make_transform(g.quat_to_matrix(quat, "xyzw"), translation)


def test_identity_and_make_transform_are_rigid() -> None:
    assert g.is_se3(g.identity())
    assert g.identity((5, 2)).shape == (5, 2, 4, 4)
    assert g.is_se3(g.make_transform(np.eye(3), [1.0, 2.0, 3.0]))


@given(transforms())
def test_random_transforms_pass_validation(t: np.ndarray) -> None:
    assert g.check_se3(t).dtype == np.float64


@given(transforms())
def test_inverse_is_two_sided(t: np.ndarray) -> None:
    np.testing.assert_allclose(t @ g.inverse(t), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(g.inverse(t) @ t, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(g.inverse(g.inverse(t)), t, atol=1e-9)


@given(transforms(), transforms(), transforms())
def test_composition_is_associative_and_inverse_reverses_order(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> None:
    np.testing.assert_allclose(g.compose(g.compose(a, b), c), g.compose(a, g.compose(b, c)), atol=1e-8)
    np.testing.assert_allclose(g.inverse(a @ b), g.inverse(b) @ g.inverse(a), atol=1e-8)
    assert g.is_se3(g.compose(a, b, c), atol=1e-8)


@given(st.lists(transforms(), min_size=2, max_size=6))
def test_relative_transforms_chain_back_to_the_trajectory(steps: list[np.ndarray]) -> None:
    poses = np.stack([np.linalg.multi_dot([np.eye(4), *steps[: k + 1]]) for k in range(len(steps))])
    rel = g.relative_transforms(poses)
    assert rel.shape == (len(steps) - 1, 4, 4)
    rebuilt = poses[0]
    for k in range(len(rel)):
        rebuilt = rebuilt @ rel[k]
        np.testing.assert_allclose(rebuilt, poses[k + 1], atol=1e-6)
    # A stride-2 action is the composition of the two stride-1 actions it spans.
    if len(poses) >= 3:
        np.testing.assert_allclose(g.relative_transforms(poses, stride=2)[0], rel[0] @ rel[1], atol=1e-6)


@given(quat_components)
def test_quaternion_orders_round_trip(q: np.ndarray) -> None:
    q = q / np.linalg.norm(q)
    rot = g.quat_to_matrix(q, "xyzw")
    assert g.is_se3(g.make_transform(rot, np.zeros(3)))
    back = g.matrix_to_quat(rot, "xyzw")
    assert back[3] >= 0
    assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-9  # q and -q are one rotation
    wxyz = np.roll(q, 1)
    np.testing.assert_allclose(g.quat_to_matrix(wxyz, "wxyz"), rot, atol=1e-12)
    np.testing.assert_allclose(g.matrix_to_quat(rot, "wxyz"), np.roll(back, 1), atol=1e-12)


def test_quaternion_orders_are_not_interchangeable() -> None:
    # 90 degrees about z: xyzw = (0, 0, s, s), wxyz = (s, 0, 0, s) read as xyzw is about x.
    s = np.sqrt(0.5)
    about_z = g.quat_to_matrix([0, 0, s, s], "xyzw")
    np.testing.assert_allclose(about_z @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(g.quat_to_matrix([s, 0, 0, s], "wxyz"), about_z, atol=1e-12)
    assert not np.allclose(g.quat_to_matrix([s, 0, 0, s], "xyzw"), about_z)


@given(transforms())
def test_position_quat_round_trip(t: np.ndarray) -> None:
    for order in ("xyzw", "wxyz"):
        p, q = g.pose_to_position_quat(t, order)
        np.testing.assert_allclose(g.pose_from_position_quat(p, q, order), t, atol=1e-9)


@given(transforms())
def test_matrix_and_translation_encodings_round_trip(t: np.ndarray) -> None:
    a = g.encode_action(t, "matrix")
    assert a.shape == (12,)
    np.testing.assert_allclose(a.reshape(3, 4), t[:3], atol=0)
    np.testing.assert_allclose(g.decode_action(a, "matrix"), t, atol=1e-9)
    pure = g.make_transform(np.eye(3), t[:3, 3])
    np.testing.assert_allclose(g.decode_action(g.encode_action(t, "translation"), "translation"), pure)


@given(transforms())
def test_direction_encoding_keeps_direction_and_takes_step_size(t: np.ndarray) -> None:
    unit = g.encode_action(t, g.ActionEncoding.DIRECTION)
    length = np.linalg.norm(t[:3, 3])
    if length > 1e-6:
        np.testing.assert_allclose(np.linalg.norm(unit), 1.0, atol=1e-12)
        decoded = g.decode_action(unit, "direction", step_size=length)
        np.testing.assert_allclose(decoded[:3, 3], t[:3, 3], atol=1e-9)
        four_cm = g.decode_action(unit, "direction", step_size=0.04)
        np.testing.assert_allclose(np.linalg.norm(four_cm[:3, 3]), 0.04, atol=1e-12)
        np.testing.assert_allclose(four_cm[:3, :3], np.eye(3))


def test_direction_of_zero_motion_is_zero() -> None:
    assert np.all(g.encode_action(g.identity(), "direction") == 0)
    np.testing.assert_allclose(g.decode_action(np.zeros(3), "direction", step_size=0.04), np.eye(4))
    with pytest.raises(GeometryError, match="step_size"):
        g.decode_action(np.ones(3), "direction")


def test_encodings_batch_over_leading_dimensions() -> None:
    rng = np.random.default_rng(0)
    t = g.make_transform(g.quat_to_matrix(rng.normal(size=(5, 7, 4)), "xyzw"), rng.normal(size=(5, 7, 3)))
    for enc in g.ActionEncoding:
        a = g.encode_action(t, enc)
        assert a.shape == (5, 7, g.action_dim(enc))
        assert g.decode_action(a, enc, step_size=np.full((5, 7), 0.04)).shape == (5, 7, 4, 4)


@given(transforms())
def test_matrix_decoding_projects_noisy_rotations_onto_so3(t: np.ndarray) -> None:
    noisy = g.encode_action(t, "matrix") + np.random.default_rng(1).normal(scale=1e-3, size=12)
    decoded = g.decode_action(noisy, "matrix")
    assert g.is_se3(decoded, atol=1e-9)
    np.testing.assert_allclose(decoded[:3, :3], t[:3, :3], atol=1e-2)


@given(transforms(), transforms(), transforms())
def test_camera_to_robot_frame_change_is_consistent(
    robot_pose_0: np.ndarray, robot_motion: np.ndarray, t_cr: np.ndarray
) -> None:
    # The camera rides on the flange: camera pose = flange pose @ T_rc, with T_rc = T_cr^-1.
    robot_pose_1 = robot_pose_0 @ robot_motion
    t_rc = g.inverse(t_cr)
    camera_motion = g.relative_transform(robot_pose_0 @ t_rc, robot_pose_1 @ t_rc)
    np.testing.assert_allclose(g.camera_motion_to_robot_motion(camera_motion, t_cr), robot_motion, atol=1e-6)
    np.testing.assert_allclose(g.robot_motion_to_camera_motion(robot_motion, t_cr), camera_motion, atol=1e-6)


@given(transforms(), transforms())
def test_frame_change_is_a_group_homomorphism(a: np.ndarray, b: np.ndarray) -> None:
    t_cr = g.make_transform(g.quat_to_matrix([0.1, 0.2, 0.3, 0.9], "xyzw"), [0.05, -0.02, 0.1])
    lhs = g.camera_motion_to_robot_motion(a @ b, t_cr)
    rhs = g.camera_motion_to_robot_motion(a, t_cr) @ g.camera_motion_to_robot_motion(b, t_cr)
    np.testing.assert_allclose(lhs, rhs, atol=1e-6)


@given(transforms())
def test_opengl_opencv_camera_conversion_is_an_involution(t: np.ndarray) -> None:
    cv = g.opengl_to_opencv_camera(t)
    assert g.is_se3(cv)
    np.testing.assert_allclose(g.opengl_to_opencv_camera(cv), t, atol=1e-12)
    # OpenGL looks along -z; OpenCV along +z: the viewing direction in the world is the same.
    np.testing.assert_allclose(cv[:3, 2], -t[:3, 2], atol=1e-12)


@pytest.mark.parametrize(
    ("matrix", "message"),
    [
        (np.full((4, 4), np.nan), "NaN"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), "not orthonormal"),
        (np.diag([-1.0, 1.0, 1.0, 1.0]), "determinant"),
        (np.vstack([np.eye(4)[:3], [[0, 0, 1, 1]]]), "last row"),
        (np.eye(3), "shape"),
    ],
)
def test_check_se3_names_the_problem(matrix: np.ndarray, message: str) -> None:
    assert not g.is_se3(matrix)
    with pytest.raises(GeometryError, match=message):
        g.check_se3(matrix, what="pose of frame 3 in poses.csv")
    with pytest.raises(GeometryError, match=r"poses\.csv"):
        g.check_se3(matrix, what="pose of frame 3 in poses.csv")


def test_bad_names_and_quaternions_are_rejected() -> None:
    with pytest.raises(UnknownNameError, match="available: translation, matrix, direction"):
        g.ActionEncoding.parse("euler")
    with pytest.raises(UnknownNameError, match="xyzw"):
        g.quat_to_matrix([0, 0, 0, 1], "ijkw")  # type: ignore[arg-type]
    with pytest.raises(GeometryError, match="zero"):
        g.quat_to_matrix([0, 0, 0, 0], "xyzw")
    with pytest.raises(GeometryError, match="NaN"):
        g.pose_from_position_quat([np.nan, 0, 0], [0, 0, 0, 1], "xyzw")
    with pytest.raises(GeometryError, match="12 components"):
        g.decode_action(np.zeros(3), "matrix")


# --- Similarity transforms -------------------------------------------------------------------

point_sets = arrays(np.float64, (6, 3), elements=finite).filter(
    lambda p: np.linalg.svd(p - p.mean(0), compute_uv=False)[1] > 0.5
)


@given(point_sets, transforms(), st.floats(0.1, 10.0))
def test_similarity_alignment_recovers_a_similarity(points: np.ndarray, t: np.ndarray, scale: float) -> None:
    moved = (t[:3, :3] @ (scale * points).T).T + t[:3, 3]
    fitted_scale, fitted = g.compute_similarity_alignment(points, moved)
    assert fitted_scale == pytest.approx(scale, rel=1e-6)
    np.testing.assert_allclose(fitted, t, atol=1e-6 * max(1.0, scale * np.abs(points).max()))
    rigid_scale, rigid = g.compute_similarity_alignment(points, moved / scale, use_scale=False)
    assert rigid_scale == 1.0
    assert g.is_se3(rigid)
    np.testing.assert_allclose(rigid[:3, :3], t[:3, :3], atol=1e-6)


@given(transforms(), transforms(), transforms(), st.floats(0.1, 10.0))
def test_similarity_scales_relative_motion(a: np.ndarray, b: np.ndarray, t: np.ndarray, scale: float) -> None:
    moved = g.apply_similarity(np.stack([a, b]), scale, t)
    assert g.is_se3(moved)
    np.testing.assert_allclose(moved[:, :3, 3], (t[:3, :3] @ (scale * np.stack([a, b])[:, :3, 3]).T).T + t[:3, 3])
    expected = g.scale_translations(g.relative_transform(a, b), scale)
    np.testing.assert_allclose(g.relative_transform(moved[0], moved[1]), expected, atol=1e-8 * max(1.0, scale * 30))


def test_similarity_alignment_rejects_degenerate_points() -> None:
    with pytest.raises(GeometryError, match="N >= 3"):
        g.compute_similarity_alignment(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(GeometryError, match="on a line"):
        g.compute_similarity_alignment(line, line)
