import numpy as np
import pytest

from model import rotations as R

rng = np.random.default_rng(0)


def random_quats(n):
    return R.quat_canonical(R.quat_normalize(rng.normal(size=(n, 4))))


def test_quat_matrix_round_trip():
    q = random_quats(100)
    np.testing.assert_allclose(R.quat_from_matrix(R.matrix_from_quat(q)), q, atol=1e-9)


def test_quat_mul_matches_matrix_product_and_apply():
    a, b = random_quats(50), random_quats(50)
    np.testing.assert_allclose(
        R.matrix_from_quat(R.quat_mul(a, b)), R.matrix_from_quat(a) @ R.matrix_from_quat(b), atol=1e-9
    )
    v = rng.normal(size=(50, 3))
    np.testing.assert_allclose(R.quat_apply(a, v), (R.matrix_from_quat(a) @ v[..., None])[..., 0], atol=1e-9)


def test_known_rotation():
    q = R.quat_from_axis_angle(np.array([0, 0, np.pi / 2]))  # 90° about z
    np.testing.assert_allclose(R.quat_apply(q, np.array([1.0, 0, 0])), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(q, [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_euler_round_trip_every_order(order):
    q = random_quats(200)
    e = R.euler_from_quat(q, order)
    np.testing.assert_allclose(R.quat_from_euler(e, order), q, atol=1e-8)


def test_euler_is_intrinsic_in_listed_order():
    a = np.radians([30.0, 20.0, 10.0])
    m = R.matrix_from_euler(a, "ZXY")
    expect = (
        R.matrix_from_euler(np.array([a[0], 0, 0]), "ZXY")
        @ R.matrix_from_euler(np.array([0, a[1], 0]), "ZXY")
        @ R.matrix_from_euler(np.array([0, 0, a[2]]), "ZXY")
    )
    np.testing.assert_allclose(m, expect, atol=1e-12)
    with pytest.raises(ValueError, match="permutation of XYZ"):
        R.matrix_from_euler(a, "XXY")


def test_sixd_and_axis_angle_round_trip():
    q = random_quats(100)
    m = R.matrix_from_quat(q)
    np.testing.assert_allclose(R.matrix_from_sixd(R.sixd_from_matrix(m)), m, atol=1e-9)
    np.testing.assert_allclose(R.quat_from_axis_angle(R.axis_angle_from_quat(q)), q, atol=1e-9)


def test_slerp_endpoints_and_midpoint():
    a = R.quat_from_axis_angle(np.array([0, 0, 0.0]))
    b = R.quat_from_axis_angle(np.array([0, 0, 1.0]))
    np.testing.assert_allclose(R.quat_slerp(a, b, 0.0), a, atol=1e-12)
    np.testing.assert_allclose(R.quat_slerp(a, b, 1.0), b, atol=1e-12)
    np.testing.assert_allclose(R.quat_slerp(a, b, 0.5), R.quat_from_axis_angle(np.array([0, 0, 0.5])), atol=1e-12)


def test_unwrap_euler_removes_jumps():
    angles = np.linspace(0, 4 * np.pi, 50)
    e = np.stack([angles, np.zeros(50), np.zeros(50)], axis=-1)
    wrapped = R.euler_from_matrix(R.matrix_from_euler(e, "ZXY"), "ZXY")
    un = R.unwrap_euler(wrapped)
    assert np.abs(np.diff(un, axis=0)).max() < 0.3
    np.testing.assert_allclose(R.matrix_from_euler(un, "ZXY"), R.matrix_from_euler(e, "ZXY"), atol=1e-9)


def test_quat_between():
    u, v = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    q = R.quat_between(u, v)
    out = R.quat_apply(q, u / np.linalg.norm(u, axis=-1, keepdims=True))
    np.testing.assert_allclose(out, v / np.linalg.norm(v, axis=-1, keepdims=True), atol=1e-9)


def test_float_twins_agree_with_the_array_functions():
    q, b = random_quats(200), random_quats(200)
    v = rng.normal(size=(200, 3))
    d6 = rng.normal(size=(200, 6))
    m = R.matrix_from_sixd(d6)
    rows = lambda a: [tuple(r) for r in a.tolist()]
    # the float kernels against the batched core, within 1e-9
    close = lambda got, want: np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    close([R.quat_mul_floats(*p) for p in zip(rows(q), rows(b))], R.quat_mul(q, b))
    close([R.quat_apply_floats(*p) for p in zip(rows(q), rows(v))], R.quat_apply(q, v))
    close([R.quat_inv_floats(x) for x in rows(q)], R.quat_inv(q))
    close([R.quat_normalize_floats(x) for x in rows(q * 3.0)], q)
    close([R.matrix_from_quat_floats(x) for x in rows(q)], R.matrix_from_quat(q).reshape(-1, 9))
    close([R.matrix_from_sixd_floats(x) for x in rows(d6)], m.reshape(-1, 9))
    close([R.quat_from_matrix_floats(tuple(x)) for x in m.reshape(-1, 9)], R.quat_from_matrix(m))
    # Shepperd's four branches, and the half turns where w = 0 decides the sign
    for mat in (np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])):
        close(R.quat_from_matrix_floats(tuple(mat.ravel())), R.quat_from_matrix(mat))
    with pytest.raises(ZeroDivisionError):
        R.matrix_from_sixd_floats((0.0, 0.0, 0.0, 1.0, 0.0, 0.0))


def test_left_matrices_multiply_as_quat_mul_and_the_matrix_is_the_rotation():
    q, p = random_quats(300).reshape(5, 60, 4), random_quats(300).reshape(5, 60, 4)
    np.testing.assert_allclose(R.quat_mul_left(R.quat_left_matrix(q), p), R.quat_mul(q, p), rtol=0, atol=1e-12)
    v = rng.normal(size=(5, 60, 3))
    np.testing.assert_allclose(np.einsum("...ij,...j->...i", R.matrix_from_quat(q), v), R.quat_apply(q, v),
                               rtol=0, atol=1e-12)
    qz = np.array([[0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]])  # 90 degrees about z, twice: a half turn
    np.testing.assert_allclose(R.quat_mul_left(R.quat_left_matrix(qz), qz), [[0, 0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(R.axis_angle_from_quat(qz), [[0, 0, np.pi / 2]], atol=1e-12)
