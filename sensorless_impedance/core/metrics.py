"""Metrics of external-torque estimates and of the compliance the impedance controller achieves.

Pure numpy: no ROS, no plotting. Every function takes time series with the samples along axis 0:
a 1-D array is one signal, an ``(N, k)`` array is ``k`` signals (e.g. 7 joints or a 6-D wrench), and
per-column results have shape ``(k,)`` (shape ``()`` for a 1-D input). Shapes that do not fit raise
``ValueError`` naming the argument.

Sign convention: estimates and truths are compared as they are; both follow
:mod:`sensorless_impedance.core.conventions` (``tau_ext`` is the torque the environment applies to
the joints, wrenches are ``[force; torque]`` the environment applies at the TCP, base frame).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: Default thresholds of :func:`detect_holds`: (force [N], torque [Nm]).
HOLD_TOL = (0.2, 0.02)

#: Half-width of the window of the flatness test of :func:`detect_holds` [s].
_FLAT_HALF_WINDOW_S = 0.05


# --------------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------------
def _as_signals(name: str, x) -> np.ndarray:
    """``x`` as a float array of shape (N,) or (N, k) with N >= 1, else ValueError naming
    ``name``."""
    x = np.asarray(x, dtype=float)
    if x.ndim not in (1, 2) or x.shape[0] == 0:
        raise ValueError(f"{name}: expected shape (N,) or (N, k) with N >= 1, got {x.shape}")
    return x


def _check_pair(est, truth) -> tuple[np.ndarray, np.ndarray]:
    est = _as_signals("est", est)
    truth = _as_signals("truth", truth)
    if est.shape != truth.shape:
        raise ValueError(f"est: shape {est.shape} differs from truth's {truth.shape}")
    return est, truth


def _check_time(name: str, t) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"{name}: expected shape (N,), got {t.shape}")
    if t.size > 1 and np.any(np.diff(t) < 0):
        raise ValueError(f"{name}: times must be non-decreasing")
    return t


def _check_rows(name: str, x, n: int, tail: tuple[int, ...]) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.shape != (n, *tail):
        raise ValueError(f"{name}: expected shape {(n, *tail)}, got {x.shape}")
    return x


# --------------------------------------------------------------------------------------------------
# Alignment and errors
# --------------------------------------------------------------------------------------------------
def align_by_stamp(stamp_a, a, stamp_b, b) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows of ``a`` and ``b`` whose stamps are equal.

    Args:
        stamp_a: (Na,) stamps of ``a`` (integer nanoseconds, as :mod:`.series`; compared exactly).
        a: (Na, ...) samples.
        stamp_b: (Nb,) stamps of ``b``.
        b: (Nb, ...) samples.

    Returns:
        ``(stamp, a_rows, b_rows)``: the common stamps sorted ascending (M,), and the rows of ``a``
        and ``b`` at those stamps, (M, ...) each. A stamp repeated in one input is taken once, at
        its first occurrence.
    """
    stamp_a = np.asarray(stamp_a)
    stamp_b = np.asarray(stamp_b)
    a = np.asarray(a)
    b = np.asarray(b)
    if stamp_a.ndim != 1:
        raise ValueError(f"stamp_a: expected shape (N,), got {stamp_a.shape}")
    if stamp_b.ndim != 1:
        raise ValueError(f"stamp_b: expected shape (N,), got {stamp_b.shape}")
    if a.ndim == 0 or a.shape[0] != stamp_a.shape[0]:
        raise ValueError(f"a: expected {stamp_a.shape[0]} rows (one per stamp_a), "
                         f"got shape {a.shape}")
    if b.ndim == 0 or b.shape[0] != stamp_b.shape[0]:
        raise ValueError(f"b: expected {stamp_b.shape[0]} rows (one per stamp_b), "
                         f"got shape {b.shape}")
    common, ia, ib = np.intersect1d(stamp_a, stamp_b, assume_unique=False, return_indices=True)
    return common, a[ia], b[ib]


def rmse(est, truth) -> np.ndarray:
    """Root-mean-square error per column, in the unit of the signals.

    Args:
        est, truth: (N,) or (N, k), same shape.

    Returns:
        (k,) (or () for 1-D input).
    """
    est, truth = _check_pair(est, truth)
    return np.sqrt(np.mean((est - truth) ** 2, axis=0))


def nrmse(est, truth, std_floor: float = 1e-6) -> np.ndarray:
    """RMSE divided by the standard deviation of the truth, per column (dimensionless).

    A column whose truth is (nearly) constant, ``std(truth) <= std_floor`` [unit of the signals],
    has no scale to normalize by: its nRMSE is ``nan``.

    Args:
        est, truth: (N,) or (N, k), same shape.
        std_floor: smallest standard deviation of the truth that is normalized by.

    Returns:
        (k,) (or ()), ``nan`` where the truth is constant.
    """
    err = rmse(est, truth)
    std = np.std(np.asarray(truth, dtype=float), axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(std > std_floor, err / np.where(std > std_floor, std, 1.0), np.nan)


def peak_error(est, truth) -> np.ndarray:
    """Largest absolute error ``max_t |est - truth|`` per column, in the unit of the signals."""
    est, truth = _check_pair(est, truth)
    return np.max(np.abs(est - truth), axis=0)


def delay_ms(est, truth, dt: float, max_lag_s: float = 0.2, subsample: bool = True) -> np.ndarray:
    """Delay of the estimate behind the truth per column [ms], by normalized cross-correlation.

    For each lag ``k`` in ``[-max_lag, +max_lag]`` samples the mean-removed signals are correlated
    over their overlap, ``rho(k) = sum x[t+k] y[t] / sqrt(sum x^2 * sum y^2)`` (x = estimate,
    y = truth, sums over the overlap), computed with one FFT per column. The lag of the largest
    ``rho`` is the delay: positive when the estimate lags the truth (``est(t) = truth(t - d)``
    gives ``+d``). With ``subsample`` a parabola through the peak and its neighbours refines it to a
    fraction of a sample. Samples must be uniform in time (period ``dt``).

    Args:
        est, truth: (N,) or (N, k), same shape, N >= 3.
        dt: sample period [s].
        max_lag_s: largest lag searched [s]; capped to half the record.
        subsample: refine the peak by parabolic interpolation.

    Returns:
        (k,) (or ()) delay [ms]; ``nan`` for a column where either signal is constant.
    """
    est, truth = _check_pair(est, truth)
    if not np.isfinite(dt) or dt <= 0:
        raise ValueError(f"dt: expected a positive sample period [s], got {dt}")
    if not np.isfinite(max_lag_s) or max_lag_s < 0:
        raise ValueError(f"max_lag_s: expected >= 0 [s], got {max_lag_s}")
    one_d = est.ndim == 1
    x = est.reshape(est.shape[0], -1)
    y = truth.reshape(truth.shape[0], -1)
    n = x.shape[0]
    if n < 3:
        raise ValueError(f"est: need at least 3 samples to correlate, got {n}")
    max_lag = int(min(round(max_lag_s / dt), n // 2))
    x = x - x.mean(axis=0)
    y = y - y.mean(axis=0)

    n_fft = 1 << int(np.ceil(np.log2(n + max_lag + 1)))  # no circular wrap within +-max_lag
    corr = np.fft.irfft(np.fft.rfft(x, n_fft, axis=0) * np.conj(np.fft.rfft(y, n_fft, axis=0)),
                        n_fft, axis=0)
    lags = np.arange(-max_lag, max_lag + 1)
    corr = corr[lags % n_fft]  # corr[i] = sum_t x[t + lags[i]] y[t]

    # Energies over each lag's overlap: x[max(k,0) : n+min(k,0)], y[max(-k,0) : n-max(k,0)].
    cx = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x**2, axis=0)])
    cy = np.vstack([np.zeros((1, y.shape[1])), np.cumsum(y**2, axis=0)])
    pos = np.maximum(lags, 0)
    neg = np.maximum(-lags, 0)
    ex = cx[n - neg] - cx[pos]
    ey = cy[n - pos] - cy[neg]
    denom = np.sqrt(ex * ey)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.where(denom > 0, corr / np.where(denom > 0, denom, 1.0), np.nan)

    out = np.full(x.shape[1], np.nan)
    for j in range(x.shape[1]):
        r = rho[:, j]
        if not np.any(np.isfinite(r)) or np.nanmax(np.abs(r)) == 0:
            continue
        i = int(np.nanargmax(r))
        lag = float(lags[i])
        if subsample and 0 < i < len(r) - 1 and np.all(np.isfinite(r[i - 1 : i + 2])):
            curvature = r[i - 1] - 2.0 * r[i] + r[i + 1]
            if curvature < 0:
                lag += float(np.clip(0.5 * (r[i - 1] - r[i + 1]) / curvature, -0.5, 0.5))
        out[j] = lag * dt * 1e3
    return out[0] if one_d else out


def estimate_statistics(est) -> dict[str, np.ndarray]:
    """Statistics of an estimate without ground truth, per column, in the unit of the signal.

    Args:
        est: (N,) or (N, k).

    Returns:
        ``{"rms": (k,), "mean": (k,), "peak": (k,)}`` with ``peak = max_t |est|``.
    """
    est = _as_signals("est", est)
    return {
        "rms": np.sqrt(np.mean(est**2, axis=0)),
        "mean": np.mean(est, axis=0),
        "peak": np.max(np.abs(est), axis=0),
    }


# --------------------------------------------------------------------------------------------------
# Holds of the scripted operator and the compliance during them
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Hold:
    """A flat top of the applied wrench: constant and nonzero for at least ``min_duration``.

    Attributes:
        t_start: first sample of the flat top [s].
        t_end: last sample of the flat top [s].
        wrench: (6,) mean wrench over the flat top, [force [N]; torque [Nm]], base frame.
        kind: ``"push"`` (force only), ``"twist"`` (torque only) or ``"mixed"``.
        t_onset: start of the ramp up to the flat top [s]: the last sample before ``t_start`` where
            the wrench was ~0 (within ``tol``), moved back along the ramp while the load still
            decreases; ``None`` if the wrench was never ~0 before (the record starts loaded).
        t_release: end of the ramp down [s], found likewise after ``t_end``; ``None`` if never ~0.
    """

    t_start: float
    t_end: float
    wrench: np.ndarray
    kind: str
    t_onset: float | None
    t_release: float | None


def _tol6(tol) -> np.ndarray:
    force_tol, torque_tol = (float(v) for v in tol)
    if not (force_tol > 0 and torque_tol > 0):
        raise ValueError(f"tol: expected (force [N], torque [Nm]) > 0, got {tol}")
    return np.array([force_tol] * 3 + [torque_tol] * 3)


def _runs(mask: np.ndarray) -> np.ndarray:
    """(R, 2) [start, stop) index pairs of the runs of True in a 1-D bool array."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return np.column_stack([np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)])


def _kind(wrench: np.ndarray, tol6: np.ndarray) -> str:
    pushes = np.linalg.norm(wrench[:3]) > tol6[0]
    twists = np.linalg.norm(wrench[3:]) > tol6[3]
    return "mixed" if pushes and twists else ("push" if pushes else "twist")


def detect_holds(t, wrench, min_duration: float = 1.5, tol=HOLD_TOL) -> list[Hold]:
    """Flat tops of a scripted wrench profile (ramp up, hold, ramp down).

    A hold is a maximal run of samples that all lie within ``tol`` (per component) of the run's
    median, lasting at least ``min_duration``, whose wrench is nonzero (|force| > force tol or
    |torque| > torque tol). Candidates are the samples that differ by at most ``tol`` from the
    samples 50 ms before and after them; a ramp slower than ``tol`` per 50 ms still cannot make a
    hold, as it drifts out of ``tol`` around its median within ``min_duration``. Ripple larger than
    ``tol`` breaks a flat top: raise ``tol`` for a noisy profile.

    Args:
        t: (N,) sample times [s], non-decreasing, uniform enough for a median period.
        wrench: (N, 6) [force [N]; torque [Nm]].
        min_duration: shortest flat top reported [s].
        tol: (force [N], torque [Nm]) tolerance of "constant" and of "~0".

    Returns:
        The holds in time order.
    """
    t = _check_time("t", t)
    wrench = _check_rows("wrench", wrench, t.shape[0], (6,))
    tol6 = _tol6(tol)
    n = t.shape[0]
    if n < 3:
        return []
    dt = float(np.median(np.diff(t)))
    if dt <= 0:
        raise ValueError("t: median sample period is not positive")
    h = max(1, int(round(_FLAT_HALF_WINDOW_S / dt)))
    if n <= 2 * h:
        return []

    # Load in units of the tolerance: > 1 is "nonzero".
    load = np.maximum(np.linalg.norm(wrench[:, :3], axis=1) / tol6[0],
                      np.linalg.norm(wrench[:, 3:], axis=1) / tol6[3])
    nonzero = load > 1.0
    step_ok = np.all(np.abs(wrench[h:] - wrench[:-h]) <= tol6, axis=1)  # sample i vs i + h
    flat = np.zeros(n, dtype=bool)
    flat[h:-h] = step_ok[h:] & step_ok[:-h]
    flat &= nonzero

    zero_idx = np.flatnonzero(~nonzero)
    holds: list[Hold] = []
    last_stop = -1
    for start, stop in _runs(flat):
        if t[stop - 1] - t[start] < 0.5 * min_duration or start < last_stop:
            continue
        median = np.median(wrench[start:stop], axis=0)
        centre = (start + stop) // 2
        off = np.flatnonzero(np.any(np.abs(wrench - median) > tol6, axis=1))
        k = np.searchsorted(off, centre)
        if k < off.size and off[k] == centre:
            continue
        lo = off[k - 1] + 1 if k > 0 else 0
        hi = off[k] if k < off.size else n
        if t[hi - 1] - t[lo] < min_duration or lo < last_stop:
            continue
        mean = wrench[lo:hi].mean(axis=0)
        if not (np.linalg.norm(mean[:3]) > tol6[0] or np.linalg.norm(mean[3:]) > tol6[3]):
            continue
        # Ramp start: the last ~0 sample before the flat top, then back down the ramp while the load
        # still decreases (a smooth ramp stays below tol for a while after it starts).
        onset = release = None
        z = np.searchsorted(zero_idx, lo)
        if z > 0:
            k = zero_idx[z - 1]
            while k > 0 and load[k - 1] < load[k]:
                k -= 1
            onset = float(t[k])
        z = np.searchsorted(zero_idx, hi)
        if z < zero_idx.size:
            k = zero_idx[z]
            while k < n - 1 and load[k + 1] < load[k]:
                k += 1
            release = float(t[k])
        holds.append(Hold(float(t[lo]), float(t[hi - 1]), mean, _kind(mean, tol6), onset, release))
        last_stop = hi
    return holds


def so3_log(R) -> np.ndarray:
    """Rotation vector (3,) [rad] of a rotation matrix (3, 3): axis times angle, angle in
    [0, pi]."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"R: expected shape (3, 3), got {R.shape}")
    cos = np.clip(0.5 * (np.trace(R) - 1.0), -1.0, 1.0)
    angle = float(np.arccos(cos))
    # sin(angle) times the rotation axis
    vee = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-7:
        return vee
    if angle < np.pi - 1e-4:
        return angle / np.sin(angle) * vee
    # Near pi: R + I = 2 a a^T (+ small antisymmetric part); take the best-conditioned column.
    B = 0.5 * (R + np.eye(3))
    i = int(np.argmax(np.diag(B)))
    axis = B[:, i] / np.sqrt(max(B[i, i], 1e-300))
    if np.dot(axis, vee) < 0:
        axis = -axis
    return angle * axis / np.linalg.norm(axis)


_PARTS = {"translation": slice(0, 3), "rotation": slice(3, 6)}


def _mean_rotation(R: np.ndarray) -> np.ndarray:
    """Chordal mean of (M, 3, 3) rotations: their average projected onto SO(3)."""
    U, _, Vt = np.linalg.svd(R.mean(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def compliance_during_holds(
    t,
    tcp_p,
    tcp_R,
    holds: Sequence[Hold],
    stiffness6,
    settle_s: float = 1.0,
    baseline_s: float = 0.5,
) -> list[dict]:
    """Actual versus expected static displacement of the TCP during each hold.

    For each hold the TCP pose is averaged over the baseline window
    ``[t_onset - baseline_s, t_onset]`` (before the ramp, unloaded) and over the settled window
    ``[t_start + settle_s, t_end]`` (after the transient). The actual displacement is
    ``[p_hold - p_base; log(R_hold R_base^T)]`` (translation [m] and base-frame rotation vector
    [rad]); the expected one is ``[f / K_t; mu / K_r]`` per axis with ``K = stiffness6``, the static
    law of a diagonal Cartesian impedance. The ratio compares them along the wrench direction:
    ``ratio = (actual . u) / (expected . u)`` with ``u`` the unit force direction (push) or unit
    torque direction (twist), so 1 is the commanded compliance, 0.5 half as soft.

    Args:
        t: (N,) sample times [s] of the pose samples (need not be uniform).
        tcp_p: (N, 3) TCP position in the base frame [m].
        tcp_R: (N, 3, 3) TCP orientation in the base frame.
        holds: from :func:`detect_holds` (``t_onset`` is needed for the baseline).
        stiffness6: (6,) diagonal stiffness [N/m, N/m, N/m, Nm/rad, Nm/rad, Nm/rad].
        settle_s: time after ``t_start`` left out of the hold's average [s].
        baseline_s: length of the baseline window before the onset [s].

    Returns:
        One dict per hold with ``kind``, ``t_start``, ``t_end``, ``t_onset`` [s], ``wrench`` (6,),
        ``expected`` (6,), ``actual`` (6,) [m, rad], ``direction`` (6,) (``u`` in the pushed or
        twisted part, zeros elsewhere), ``expected_along`` and ``actual_along`` (projections on
        ``u``) [m or rad], ``ratio``, ``error_pct = 100 (ratio - 1)``, ``ratio_translation`` and
        ``ratio_rotation`` (nan where that part of the wrench is ~0; for a ``"mixed"`` hold
        ``ratio`` is nan and both parts are given), ``baseline_window`` and ``settled_window``
        [s], ``samples_baseline``, ``samples_settled``, ``p_base`` (3,), ``R_base`` (3, 3), and
        ``note`` (empty, or why the values are nan).
    """
    t = _check_time("t", t)
    n = t.shape[0]
    tcp_p = _check_rows("tcp_p", tcp_p, n, (3,))
    tcp_R = _check_rows("tcp_R", tcp_R, n, (3, 3))
    K = np.asarray(stiffness6, dtype=float)
    if K.shape != (6,) or np.any(~np.isfinite(K)) or np.any(K <= 0):
        raise ValueError(f"stiffness6: expected 6 positive values, got {stiffness6!r}")
    if settle_s < 0 or baseline_s <= 0:
        raise ValueError("settle_s, baseline_s: expected >= 0 and > 0, "
                         f"got {settle_s}, {baseline_s}")

    results = []
    for hold in holds:
        w = np.asarray(hold.wrench, dtype=float)
        if w.shape != (6,):
            raise ValueError(f"holds: wrench of a hold must have shape (6,), got {w.shape}")
        expected = w / K
        parts = {"push": ("translation",), "twist": ("rotation",)}.get(
            hold.kind, ("translation", "rotation"))
        u = np.zeros(6)
        for name in parts:
            part = _PARTS[name]
            u[part] = w[part] / np.linalg.norm(w[part])
        res = {
            "kind": hold.kind,
            "t_start": hold.t_start,
            "t_end": hold.t_end,
            "t_onset": hold.t_onset,
            "wrench": w,
            "expected": expected,
            "actual": np.full(6, np.nan),
            "direction": u,
            "expected_along": np.nan,
            "actual_along": np.nan,
            "ratio": np.nan,
            "error_pct": np.nan,
            "ratio_translation": np.nan,
            "ratio_rotation": np.nan,
            "baseline_window": (np.nan, np.nan),
            "settled_window": (hold.t_start + settle_s, hold.t_end),
            "samples_baseline": 0,
            "samples_settled": 0,
            "p_base": np.full(3, np.nan),
            "R_base": np.full((3, 3), np.nan),
            "note": "",
        }
        results.append(res)
        if hold.t_onset is None:
            res["note"] = "no unloaded sample before the hold: no baseline"
            continue
        res["baseline_window"] = (hold.t_onset - baseline_s, hold.t_onset)
        base = (t >= hold.t_onset - baseline_s) & (t <= hold.t_onset)
        settled = (t >= hold.t_start + settle_s) & (t <= hold.t_end)
        res["samples_baseline"] = int(base.sum())
        res["samples_settled"] = int(settled.sum())
        if not base.any() or not settled.any():
            res["note"] = "no pose samples in the baseline or settled window"
            continue
        p_base, R_base = tcp_p[base].mean(axis=0), _mean_rotation(tcp_R[base])
        p_hold, R_hold = tcp_p[settled].mean(axis=0), _mean_rotation(tcp_R[settled])
        actual = np.concatenate([p_hold - p_base, so3_log(R_hold @ R_base.T)])
        res["actual"], res["p_base"], res["R_base"] = actual, p_base, R_base

        for name in parts:
            part = _PARTS[name]
            exp_along, act_along = float(expected[part] @ u[part]), float(actual[part] @ u[part])
            res[f"ratio_{name}"] = act_along / exp_along
            if len(parts) == 1:
                res["expected_along"], res["actual_along"] = exp_along, act_along
                res["ratio"] = act_along / exp_along
                res["error_pct"] = 100.0 * (res["ratio"] - 1.0)
    return results
