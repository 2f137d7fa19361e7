"""NAVSIM v1.1 comfort (``pdm_comfort_metrics.ego_is_comfortable``) with Savitzky-Golay filters in torch.

A Savitzky-Golay filter with scipy's default ``mode="interp"`` is linear in its input, so over a fixed
number of states it is one (T, T) matrix: a band of convolution coefficients in the interior and, for
the first and last ``window // 2`` outputs, the polynomial fitted to the first / last window evaluated at
each position. ``savgol_matrix`` builds that matrix once (cached); the filter is then ``y @ A.T``, and
the comfort checks run all six filters as two matrix products.
``tests/metrics/test_comfort.py`` checks it against ``scipy.signal.savgol_filter``.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

# NAVSIM v1.1 bounds; every check is strict, at every state.
MAX_ABS_MAG_JERK = 8.37
MAX_ABS_LAT_ACCEL = 4.89
MAX_LON_ACCEL = 2.40
MIN_LON_ACCEL = -4.05
MAX_ABS_YAW_ACCEL = 1.93
MAX_ABS_LON_JERK = 4.13
MAX_ABS_YAW_RATE = 0.95

COMFORT_CHECKS = ("lon_accel", "lat_accel", "jerk", "lon_jerk", "yaw_accel", "yaw_rate")


def _fit_weights(window: int, polyorder: int, deriv: int, delta: float, pos: float) -> np.ndarray:
    """Weights over a window of samples giving the deriv-th derivative of their least-squares polynomial
    of order polyorder, evaluated at position pos (0 = first sample of the window)."""
    z = np.arange(window, dtype=np.float64) - pos
    vander = z[:, None] ** np.arange(polyorder + 1)[None, :]  # (window, polyorder + 1)
    coeffs = np.linalg.pinv(vander)  # (polyorder + 1, window): monomial coefficients at z = 0
    if deriv > polyorder:
        return np.zeros(window)
    return math.factorial(deriv) * coeffs[deriv] / delta**deriv


@lru_cache(maxsize=64)
def savgol_matrix(n: int, window: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """(n, n) matrix A with ``A @ y == scipy.signal.savgol_filter(y, window, polyorder, deriv, delta)``.

    The window is clipped to n, as NAVSIM does with ``min(window_length, n_time)``.
    """
    window = min(window, n)
    if polyorder >= window:
        raise ValueError(f"savgol: polyorder {polyorder} must be smaller than the window {window}")
    half = window // 2
    # scipy convolves with the kernel centred at (window - 1) / 2 (between two samples for even windows).
    centre = (window - 1) / 2
    start_offset = (window - 1) // 2
    interior = _fit_weights(window, polyorder, deriv, delta, centre)
    a = np.zeros((n, n))
    for i in range(n):
        if i < half:
            a[i, :window] = _fit_weights(window, polyorder, deriv, delta, float(i))
        elif i >= n - half:
            a[i, n - window :] = _fit_weights(window, polyorder, deriv, delta, float(i - (n - window)))
        else:
            s = i - start_offset
            a[i, s : s + window] = interior
    return a


def savgol(y: Tensor, window: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> Tensor:
    """Savitzky-Golay filter along the last axis (scipy ``mode="interp"``). y (..., T) -> (..., T)."""
    a = torch.as_tensor(savgol_matrix(y.shape[-1], window, polyorder, deriv, float(delta)), dtype=y.dtype)
    return y @ a.to(y.device).T


def _unwrap(heading: Tensor) -> Tensor:
    """np.unwrap along the last axis."""
    step = torch.diff(heading, dim=-1)
    step = torch.remainder(step + torch.pi, 2 * torch.pi) - torch.pi
    return torch.cat([heading[..., :1], heading[..., :1] + torch.cumsum(step, dim=-1)], dim=-1)


@lru_cache(maxsize=16)
def _comfort_filters(n: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(n, 2n) [smooth | jerk] filters for accelerations and (n, 2n) [yaw rate | yaw accel] for headings,
    transposed for ``signal @ filters``. The jerk filter is the SG derivative (window n) composed with
    the window-8 pre-smoothing, multiplied out in float64."""
    smooth = savgol_matrix(n, n, 2)
    jerk = savgol_matrix(n, n, 2, deriv=1, delta=dt) @ savgol_matrix(n, 8, 2)
    yaw = (savgol_matrix(n, 5, 2, deriv=1, delta=dt), savgol_matrix(n, 5, 3, deriv=2, delta=dt))
    return np.concatenate([smooth, jerk]).T, np.concatenate(yaw).T


def _comfort_signals(a_lon: Tensor, a_lat: Tensor, heading: Tensor, dt: float) -> tuple[Tensor, ...]:
    """The six filtered signals, (..., T) each, in the order of ``COMFORT_CHECKS``: two matrix products."""
    n = a_lon.shape[-1]
    accel, yaw = (torch.as_tensor(f, dtype=a_lon.dtype, device=a_lon.device) for f in _comfort_filters(n, dt))
    # NAVSIM smooths accelerations with window = n_time; jerk is the SG derivative (window n_time) of the
    # acceleration pre-smoothed with NAVSIM's default window 8.
    mag = torch.hypot(a_lon, a_lat)
    filtered = torch.stack([a_lon, a_lat, mag]) @ accel  # (3, ..., 2T); a_lat's jerk and mag's smooth unused
    lon, lon_jerk = filtered[0, ..., :n], filtered[0, ..., n:]
    lat, jerk = filtered[1, ..., :n], filtered[2, ..., n:]
    # Yaw: NAVSIM does not forward the window here, so its default 5 applies (poly order 3 for yaw accel).
    yaw_rate, yaw_accel = (_unwrap(heading) @ yaw).split(n, dim=-1)
    return lon, lat, jerk, lon_jerk, yaw_accel, yaw_rate


def _check_bounds(lon, lat, jerk, lon_jerk, yaw_accel, yaw_rate) -> list[Tensor]:
    """Per-state bounds of the six signals -> six bool (..., T)."""
    return [
        (lon > MIN_LON_ACCEL) & (lon < MAX_LON_ACCEL),
        lat.abs() < MAX_ABS_LAT_ACCEL,
        jerk.abs() < MAX_ABS_MAG_JERK,
        lon_jerk.abs() < MAX_ABS_LON_JERK,
        yaw_accel.abs() < MAX_ABS_YAW_ACCEL,
        yaw_rate.abs() < MAX_ABS_YAW_RATE,
    ]


def comfort_checks(a_lon: Tensor, a_lat: Tensor, heading: Tensor, dt: float) -> Tensor:
    """The six NAVSIM comfort checks, each over all states.

    a_lon, a_lat (..., T) body-frame accelerations in m/s^2, heading (..., T) rad, dt the state interval
    -> bool (..., 6) in the order of ``COMFORT_CHECKS``.
    """
    checks = _check_bounds(*_comfort_signals(a_lon, a_lat, heading, dt))
    return torch.stack([c.all(dim=-1) for c in checks], dim=-1)


def comfort_score(a_lon: Tensor, a_lat: Tensor, heading: Tensor, dt: float) -> Tensor:
    """1.0 where all six checks hold at every state, else 0.0. Shapes as ``comfort_checks`` -> (...)."""
    checks = _check_bounds(*_comfort_signals(a_lon, a_lat, heading, dt))
    ok = checks[0]
    for c in checks[1:]:
        ok &= c
    return ok.all(dim=-1).to(a_lon.dtype)
