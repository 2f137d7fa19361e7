import numpy as np
import pytest
import torch
from scipy.signal import savgol_coeffs, savgol_filter

from lady.metrics.comfort import COMFORT_CHECKS, comfort_checks, savgol, savgol_matrix


@pytest.mark.parametrize(
    ("window", "polyorder", "deriv"),
    [
        (41, 2, 0),
        (8, 2, 0),
        (41, 2, 1),
        (5, 2, 1),
        (5, 3, 2),
        (7, 2, 0),
    ],  # every filter NAVSIM's comfort uses
)
def test_savgol_matches_scipy(window, polyorder, deriv):
    y = np.random.default_rng(window + deriv).standard_normal((3, 41))
    want = savgol_filter(y, window, polyorder, deriv=deriv, delta=0.1, axis=-1)
    got = savgol(torch.from_numpy(y), window, polyorder, deriv=deriv, delta=0.1).numpy()
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_savgol_interior_rows_are_scipy_coefficients():
    a = savgol_matrix(41, 5, 2, 1, 0.1)
    # scipy's "conv" coefficients are reversed; "dot" coefficients are the row's weights.
    np.testing.assert_allclose(a[20, 18:23], savgol_coeffs(5, 2, deriv=1, delta=0.1, use="dot"), atol=1e-9)


def test_window_is_clipped_to_the_number_of_states():
    y = torch.randn(2, 6, dtype=torch.float64)
    np.testing.assert_allclose(savgol(y, 41, 2).numpy(), savgol_filter(y.numpy(), 6, 2, axis=-1), atol=1e-9)


def _run(a_lon=0.0, a_lat=0.0, yaw_rate=0.0):
    t = torch.arange(41) * 0.1
    full = torch.ones(41)
    return dict(zip(COMFORT_CHECKS, comfort_checks(a_lon * full, a_lat * full, yaw_rate * t, 0.1).tolist()))


def test_comfort_bounds():
    assert all(_run().values())
    assert not _run(a_lon=5.0)["lon_accel"]  # 5 m/s^2 > 2.40
    assert _run(a_lon=2.3)["lon_accel"]
    assert not _run(a_lon=-4.1)["lon_accel"] and _run(a_lon=-4.0)["lon_accel"]
    assert not _run(a_lat=5.0)["lat_accel"]
    assert not _run(yaw_rate=1.0)["yaw_rate"] and _run(yaw_rate=0.9)["yaw_rate"]
    # A 1 m/s^2 step in acceleration is smoothed by the filters and passes every check.
    step = torch.cat([torch.zeros(20), torch.full((21,), 1.0)])
    assert comfort_checks(step, torch.zeros(41), torch.zeros(41), 0.1).tolist() == [True] * 6
    # A sustained 5 m/s^3 longitudinal jerk fails the jerk checks (and the acceleration bound).
    t = torch.arange(41) * 0.1
    jerk = dict(
        zip(COMFORT_CHECKS, comfort_checks((t - 2) * 5.0, torch.zeros(41), torch.zeros(41), 0.1).tolist())
    )
    assert not jerk["lon_jerk"]  # 5 > 4.13


def test_fused_comfort_filters_equal_the_filter_chain():
    """comfort_checks runs the six filters as two matrix products (the jerk filters multiplied out);
    the signals must equal the plain chain of savgol calls."""
    from lady.metrics.comfort import _comfort_signals, _unwrap

    g = torch.Generator().manual_seed(0)
    a_lon, a_lat = torch.randn(2, 6, 41, generator=g) * 2
    heading = torch.cumsum(torch.randn(6, 41, generator=g) * 0.2, -1)
    n, dt = 41, 0.1
    unwrapped = _unwrap(heading)
    want = (
        savgol(a_lon, n, 2),
        savgol(a_lat, n, 2),
        savgol(savgol(torch.hypot(a_lon, a_lat), 8, 2), n, 2, deriv=1, delta=dt),
        savgol(savgol(a_lon, 8, 2), n, 2, deriv=1, delta=dt),
        savgol(unwrapped, 5, 3, deriv=2, delta=dt),
        savgol(unwrapped, 5, 2, deriv=1, delta=dt),
    )
    for got, ref in zip(_comfort_signals(a_lon, a_lat, heading, dt), want):
        torch.testing.assert_close(got, ref, atol=1e-4, rtol=1e-5)
