"""SE(3)/SE(2) identities and round trips over random poses, rotation validation, jnp twins == numpy."""

from __future__ import annotations

import numpy as np
import pytest

from deepmel_jax import geometry


def random_se3(rng, n):
    """n random rigid transforms: rotation from a QR-decomposed Gaussian (det fixed to +1), translation in +-10 m."""
    Q, R = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    Q = Q * np.sign(np.diagonal(R, axis1=-2, axis2=-1))[:, None, :]
    Q[np.linalg.det(Q) < 0, :, 0] *= -1
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = Q
    T[:, :3, 3] = rng.uniform(-10, 10, (n, 3))
    T[:, 3, 3] = 1.0
    return T


def random_xytheta(rng, n):
    return np.stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-np.pi, np.pi, n)], axis=-1)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def test_the_tests_random_se3_are_rigid_transforms(rng):
    T = random_se3(rng, 64)
    assert geometry.is_se3(T).all()
    assert np.allclose(geometry.rotation_error(T[:, :3, :3]), 0, atol=1e-12)


def test_invert_is_an_inverse_both_sides(rng):
    T = random_se3(rng, 64)
    Ti = geometry.invert(T)
    I = np.broadcast_to(np.eye(4), T.shape)
    assert np.allclose(geometry.compose(T, Ti), I, atol=1e-12)
    assert np.allclose(geometry.compose(Ti, T), I, atol=1e-12)
    assert np.allclose(Ti, np.linalg.inv(T), atol=1e-12)
    assert np.allclose(geometry.invert(Ti), T, atol=1e-12)
    assert np.allclose(geometry.invert(T[0]), np.linalg.inv(T[0]), atol=1e-12)  # unbatched


def test_compose_is_associative_and_inverts_in_reverse_order(rng):
    A, B, C = random_se3(rng, 32), random_se3(rng, 32), random_se3(rng, 32)
    assert np.allclose(geometry.compose(geometry.compose(A, B), C), geometry.compose(A, geometry.compose(B, C)))
    assert np.allclose(
        geometry.invert(geometry.compose(A, B)), geometry.compose(geometry.invert(B), geometry.invert(A))
    )


def test_compose_maps_points_in_the_T_b_a_convention(rng):
    # T_c_a = T_c_b @ T_b_a maps a point in frame a to frame c
    T_b_a, T_c_b = random_se3(rng, 1)[0], random_se3(rng, 1)[0]
    p_a = np.array([1.0, -2.0, 0.5, 1.0])
    assert np.allclose(geometry.compose(T_c_b, T_b_a) @ p_a, T_c_b @ (T_b_a @ p_a))


def test_xytheta_se3_round_trip(rng):
    xi = random_xytheta(rng, 100)
    T = geometry.xytheta_to_se3(xi)
    assert T.shape == (100, 4, 4)
    assert geometry.is_se3(T).all()
    back = geometry.se3_to_xytheta(T)
    assert np.allclose(back[:, :2], xi[:, :2])
    assert np.allclose(geometry.wrap_angle(back[:, 2] - xi[:, 2]), 0, atol=1e-12)
    # and SE(3) -> planar -> SE(3) is exact for planar transforms
    assert np.allclose(geometry.xytheta_to_se3(back), T)


def test_se3_to_xytheta_reads_the_documented_entries(rng):
    T = random_se3(rng, 10)
    xi = geometry.se3_to_xytheta(T)
    assert np.allclose(xi[:, 0], T[:, 0, 3])
    assert np.allclose(xi[:, 1], T[:, 1, 3])
    assert np.allclose(xi[:, 2], np.arctan2(T[:, 1, 0], T[:, 0, 0]))


def test_wrap_angle_lands_in_minus_pi_to_pi_on_the_same_point_of_the_circle():
    th = np.linspace(-20, 20, 1001)
    w = geometry.wrap_angle(th)
    assert (w >= -np.pi).all() and (w < np.pi).all()
    assert np.allclose(np.cos(w), np.cos(th)) and np.allclose(np.sin(w), np.sin(th))
    assert geometry.wrap_angle(np.pi) == pytest.approx(-np.pi)


def test_se2_compose_and_invert_agree_with_se3(rng):
    a, b = random_xytheta(rng, 50), random_xytheta(rng, 50)
    via_se3 = geometry.se3_to_xytheta(geometry.compose(geometry.xytheta_to_se3(a), geometry.xytheta_to_se3(b)))
    got = geometry.se2_compose(a, b)
    assert np.allclose(got[:, :2], via_se3[:, :2])
    assert np.allclose(geometry.wrap_angle(got[:, 2] - via_se3[:, 2]), 0, atol=1e-12)
    inv = geometry.se2_invert(a)
    inv_se3 = geometry.se3_to_xytheta(geometry.invert(geometry.xytheta_to_se3(a)))
    assert np.allclose(inv[:, :2], inv_se3[:, :2])
    assert np.allclose(geometry.wrap_angle(inv[:, 2] - inv_se3[:, 2]), 0, atol=1e-12)
    ident = geometry.se2_compose(a, inv)
    assert np.allclose(ident, 0, atol=1e-12)


def test_rotation_validation_rejects_reflections_and_non_orthonormal(rng):
    R = random_se3(rng, 8)[:, :3, :3]
    assert geometry.is_rotation(R).all()
    reflect = R.copy()
    reflect[:, :, 0] *= -1  # orthonormal but det -1
    assert np.allclose(np.linalg.det(reflect), -1)
    assert not geometry.is_rotation(reflect).any()
    scaled = R * 1.01
    assert not geometry.is_rotation(scaled).any()
    sheared = R.copy()
    sheared[:, 0, 1] += 1e-3
    assert not geometry.is_rotation(sheared).any()
    # within tolerance passes
    assert geometry.is_rotation(R + 1e-8).all()


def test_is_se3_rejects_bad_bottom_row_and_nonfinite(rng):
    T = random_se3(rng, 3)
    bad_bottom = T.copy()
    bad_bottom[:, 3, 0] = 0.5
    assert not geometry.is_se3(bad_bottom).any()
    nan = T.copy()
    nan[:, 0, 3] = np.nan
    assert not geometry.is_se3(nan).any()


def test_make_se3_puts_rot_z_and_the_translation_in_place():
    R = geometry.rot_z(0.3)
    T = geometry.make_se3(R, [1.0, 2.0, 3.0])
    assert np.allclose(geometry.se3_to_xytheta(T), [1.0, 2.0, 0.3])
    assert np.allclose(T[:3, :3], R) and np.allclose(T[:3, 3], [1.0, 2.0, 3.0])
    assert np.allclose(T[3], [0, 0, 0, 1])
    assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)


def test_loss_wrap_angle_equals_numpy(rng):
    import jax.numpy as jnp

    from deepmel_jax.nets import loss

    theta = rng.uniform(-20, 20, 50)
    got = np.asarray(loss.wrap_angle(jnp.asarray(theta, jnp.float32)))
    assert np.allclose(geometry.wrap_angle(got - geometry.wrap_angle(theta)), 0, atol=1e-5)
    assert (got >= -np.pi - 1e-6).all() and (got < np.pi + 1e-6).all()


def test_integrate_steps_matches_se2_composition():
    rng = np.random.default_rng(1)
    steps = np.stack([rng.uniform(0.5, 1.5, 30), rng.normal(0, 0.1, 30), rng.normal(0, 0.2, 30)], 1)
    poses = geometry.integrate_steps(steps)
    pose = np.zeros(3)
    for k in range(len(steps)):
        pose = geometry.se2_compose(pose, geometry.se2_invert(steps[k]))
        np.testing.assert_allclose(poses[k + 1], pose, atol=1e-9)
    np.testing.assert_array_equal(poses[0], 0.0)
