"""The Kalman core: sequential scalar updates equal the batch update; gating; NIS statistics."""

import numpy as np
import pytest
from scipy.stats import chi2

from replay import kalman


def _random_pd(rng, n):
    a = rng.normal(size=(n, n))
    return a @ a.T + n * np.eye(n)


def test_sequential_joseph_equals_the_batch_update():
    rng = np.random.default_rng(51)
    n, m = 8, 3
    x, p = rng.normal(size=n), _random_pd(rng, n)
    h, z, r = rng.normal(size=(m, n)), rng.normal(size=m), rng.uniform(0.5, 2.0, m)
    x1, p1, res = kalman.update(x, p, h, z, r)
    s = h @ p @ h.T + np.diag(r)
    k = p @ h.T @ np.linalg.inv(s)
    np.testing.assert_allclose(x1, x + k @ (z - h @ x), atol=1e-10)
    np.testing.assert_allclose(p1, (np.eye(n) - k @ h) @ p, atol=1e-10)
    assert res.accepted and res.nis == pytest.approx((z - h @ x) @ np.linalg.solve(s, z - h @ x))
    assert np.all(np.linalg.eigvalsh(p1) > 0) and np.allclose(p1, p1.T)
    # the scalar path agrees with the general one
    x2, p2, r2 = kalman.update(x, p, h[:1], z[:1], r[:1])
    s0 = h[0] @ p @ h[0] + r[0]
    k0 = p @ h[0] / s0
    np.testing.assert_allclose(x2, x + k0 * (z[0] - h[0] @ x), atol=1e-12)
    np.testing.assert_allclose(p2, p - np.outer(k0, h[0] @ p), atol=1e-10)
    assert r2.nis == pytest.approx((z[0] - h[0] @ x) ** 2 / s0)


def test_gate_rejects_and_leaves_the_state_alone():
    x, p = np.zeros(2), np.eye(2)
    h = np.eye(2)
    x1, p1, res = kalman.update(x, p, h, np.array([100.0, 0.0]), np.ones(2), gate=13.8)
    assert not res.accepted and res.nis > 1000
    assert x1 is x and p1 is p
    # the gate uses its own R: an inflated update R does not hide a spike
    _, _, res = kalman.update(
        x, p, h, np.array([10.0, 0.0]), np.full(2, 400.0), gate=13.8, r_gate_diag=np.ones(2)
    )
    assert not res.accepted


def test_nis_of_a_consistent_filter_is_chi_square():
    """A random walk observed in white noise: NIS has mean m and the gate's false-alarm rate."""
    rng = np.random.default_rng(52)
    q, r, n_steps = 0.01, 1.0, 20_000
    truth = np.cumsum(rng.normal(0, np.sqrt(q), n_steps))
    z = truth + rng.normal(0, np.sqrt(r), n_steps)
    x, p = np.zeros(1), np.eye(1) * 10.0
    nis = []
    for k in range(n_steps):
        x, p = kalman.predict(x, p, np.eye(1), np.eye(1) * q)
        x, p, res = kalman.update(x, p, np.eye(1), z[k : k + 1], np.array([r]))
        nis.append(res.nis)
    nis = np.array(nis[100:])
    assert nis.mean() == pytest.approx(1.0, abs=5 * np.sqrt(2 / nis.size))  # white innovations
    assert np.mean(nis > chi2.ppf(0.99, 1)) == pytest.approx(0.01, abs=0.004)


def test_euler_angle_errors_from_quaternions():
    from replay.metrics import euler_angle_errors
    from replay.rotation import quat_from_euler

    ref = quat_from_euler(np.array([0.1]), np.array([-0.2]), np.array([3.1]))
    est = quat_from_euler(np.array([0.1 + 1e-3]), np.array([-0.2 - 2e-3]), np.array([-3.1]))
    err = euler_angle_errors(est, ref)[0]
    np.testing.assert_allclose(err, [1e-3, -2e-3, 2 * np.pi - 6.2], atol=1e-9)  # yaw wrapped


def test_the_filter_equals_batch_least_squares_on_a_linear_gaussian_problem():
    """A constant 4-state vector seen through random sparse rows: the sequential gated filter
    (no process noise) ends at the batch weighted least-squares solution with the prior as
    pseudo-measurements, and its P at the inverse information matrix."""
    rng = np.random.default_rng(53)
    n, k = 4, 60
    x_true = rng.normal(size=n)
    p0 = np.diag(rng.uniform(1.0, 4.0, n))
    x0 = x_true + rng.normal(size=n) * np.sqrt(np.diag(p0))
    x, p = x0.copy(), p0.copy()
    rows, zs, rs = [], [], []
    for _ in range(k):
        m = int(rng.integers(1, 4))
        h = np.zeros((m, n))
        for i in range(m):
            cols = rng.choice(n, size=2, replace=False)
            h[i, cols] = rng.normal(size=2)
        r = rng.uniform(0.1, 1.0, m)
        z = h @ x_true + rng.normal(size=m) * np.sqrt(r)
        x, p = kalman.predict(x, p, np.eye(n), np.zeros((n, n)))
        x, p, res = kalman.update(x, p, h, z, r, gate=chi2.ppf(1 - 1e-12, m))
        assert res.accepted
        rows.append(h), zs.append(z), rs.append(r)
    h_all, z_all, r_all = np.vstack(rows), np.concatenate(zs), np.concatenate(rs)
    info = np.linalg.inv(p0) + h_all.T @ (h_all / r_all[:, None])
    x_ls = np.linalg.solve(info, np.linalg.inv(p0) @ x0 + h_all.T @ (z_all / r_all))
    np.testing.assert_allclose(x, x_ls, atol=1e-10)
    np.testing.assert_allclose(p, np.linalg.inv(info), atol=1e-12)


def test_predict_uses_the_decaying_rows_only_when_told():
    rng = np.random.default_rng(54)
    n = 6
    p = _random_pd(rng, n)
    phi = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    phi[3:, :] = 0.0
    phi[3:, 3:] = np.diag(rng.uniform(0.5, 1.0, 3))
    qd = np.diag(rng.uniform(0.0, 0.1, n))
    assert kalman.diagonal_below(phi, 3) and not kalman.diagonal_below(phi, 2)
    out = np.empty((n, n))
    kalman.predict_into(p, phi, qd, 3, out, np.full((3, n), np.nan))  # its workspace dirty
    np.testing.assert_allclose(out, phi @ p @ phi.T + qd, atol=1e-12)


def test_check_covariance_names_the_first_bad_state():
    p = np.eye(4)
    assert kalman.check_covariance(p) == (kalman.COV_OK, -1)
    p[2, 2] = -1e-3
    assert kalman.check_covariance(p) == (kalman.COV_NOT_POSITIVE, 2)
    p[2, 2], p[1, 3] = 1.0, np.nan
    assert kalman.check_covariance(p) == (kalman.COV_NOT_FINITE, 1)
