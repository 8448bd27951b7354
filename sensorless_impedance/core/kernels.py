"""Compiled (numba) kernels of the 1 kHz hot path.

The EKF and the controller are a few hundred tiny array operations per sample; as NumPy calls
each carries interpreter overhead that dominates the arithmetic. These kernels do the same
arithmetic in compiled loops, cached on disk (:mod:`.kernel_cache`: one cache per content of this
file, shared by every checkout, venv and colcon install tree; ``sensorless-impedance warm-cache``
fills it ahead of the first start). The executables import them compiled ahead of time
(:mod:`.aot`) where warm-cache built that module.
For a serial chain of revolute joints (the Panda) the rigid-body dynamics and kinematics the
observers need are kernels too (``chain_*``, tested against Pinocchio); for any other model the
Pinocchio calls stay in Python around the kernels.

Every kernel is pure but for the arrays its docstring says it writes (named ``out``, or
updated in place) and is tested against finite differences or a NumPy expression of the same
formula. An EKF's sample is one call (:func:`paper_ekf_step`, :func:`commanded_ekf_step`) that
writes into the filter's own arrays: each array a kernel returns to the interpreter is a new
Python object, which costs more than the arithmetic of a small one.
"""

from __future__ import annotations

import math

import numpy as np

from . import aot

N = 7
#: The ahead-of-time module of this file's content, in a process that asked for it (the
#: executables, :mod:`.aot`); None: the JIT kernels.
AOT = aot.load()


def kernel(func):
    """The kernel ``func``: from the ahead-of-time module where this process uses it, else
    ``numba.njit`` with the on-disk cache of :mod:`.kernel_cache` (shared by every install tree
    of the same source)."""
    if AOT is not None:
        return getattr(AOT, func.__name__, None) or aot.not_compiled(func.__name__)
    from numba import njit

    from .kernel_cache import cached

    return cached(njit(func))


@kernel
def pid_acceleration(x, u, gains):
    """e = Kd (qd_d - qd) + Kp (q_d - q) + Ki (iq_d - iq) (7,) [rad/s^2] for the EKF state x
    (28,), the reference u (21,) and the acceleration gains = [Kd; Kp; Ki] (21,); the PID torque
    is B(q) e (:mod:`.position_controller`)."""
    y = np.empty(N)
    for i in range(N):
        y[i] = (gains[i] * (u[i] - x[i]) + gains[N + i] * (u[N + i] - x[N + i])
                + gains[2 * N + i] * (u[2 * N + i] - x[2 * N + i]))
    return y


@kernel
def ekf_transition(x, a, Binv, BinvBc, da_dq, gains, dt, F):
    """Semi-implicit Euler step of the closed loop and its Jacobian.

    x (28,) state, a = qdd = B^-1 (Bc e + tau_ext) (7,), Binv (7, 7) the filter's B^-1, BinvBc
    (7, 7) = B^-1 Bc (Bc the controller's inertia, which shapes its PID: the identity when the
    two models agree), da_dq (7, 7) = d a / dq, gains [Kd; Kp; Ki] (21,) [1/s, 1/s^2, 1/s^3].
    Writes F = df/dx (28, 28) into ``F``; returns f(x) (28,).
    """
    xn = x.copy()
    for i in range(N):
        xn[i] += dt * a[i]
    for i in range(N):
        xn[N + i] += dt * xn[i]
    for i in range(N):
        xn[2 * N + i] += dt * xn[N + i]
    F[:, :] = 0.0
    for i in range(4 * N):
        F[i, i] = 1.0
    # d qd+/dx = [I 0 0 0] + dt B^-1 Bc [-Kd, -Kp, -Ki, 0] + dt [0 da/dq 0 B^-1]
    for r in range(N):
        for c in range(N):
            b = dt * BinvBc[r, c]
            F[r, c] -= b * gains[c]
            F[r, N + c] += dt * da_dq[r, c] - b * gains[N + c]
            F[r, 2 * N + c] -= b * gains[2 * N + c]
            F[r, 3 * N + c] += dt * Binv[r, c]
    # q+ = q + dt qd+, int q+ = int q + dt q+
    for r in range(N):
        for c in range(4 * N):
            F[N + r, c] += dt * F[r, c]
    for r in range(N):
        for c in range(4 * N):
            F[2 * N + r, c] += dt * F[N + r, c]
    return xn


@kernel
def cholesky_into(A, L):
    """Lower Cholesky factor of A (n, n) (its lower triangle is read) into L (n, n, zeros above
    the diagonal); False (L partly written) when A is not positive-definite."""
    n = A.shape[0]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    return True


@kernel
def cholesky_solve(A, B):
    """X with A X = B for symmetric positive-definite A (n, n), B (n, k); returns (X, ok).

    ok is False (and X undefined) when A is not positive-definite."""
    n = A.shape[0]
    L = np.zeros((n, n))
    if not cholesky_into(A, L):
        return np.empty_like(B), False
    X = B.copy()
    forward_substitute(L, X)  # L W = B
    back_substitute(L, X)  # L^T X = W
    return X, True


@kernel
def forward_substitute(L, X):
    """X (n, m) replaced by L^-1 X for lower-triangular L (n, n), in place: row operations,
    contiguous along the right-hand sides."""
    n, m = X.shape
    for i in range(n):
        Xi = X[i]
        for k in range(i):
            lik = L[i, k]
            Xk = X[k]
            for c in range(m):
                Xi[c] -= lik * Xk[c]
        inv = 1.0 / L[i, i]
        for c in range(m):
            Xi[c] *= inv


@kernel
def back_substitute(L, X):
    """X (n, m) replaced by L^-T X for lower-triangular L (n, n), in place (row operations)."""
    n, m = X.shape
    for i in range(n - 1, -1, -1):
        Xi = X[i]
        for k in range(i + 1, n):
            lki = L[k, i]
            Xk = X[k]
            for c in range(m):
                Xi[c] -= lki * Xk[c]
        inv = 1.0 / L[i, i]
        for c in range(m):
            Xi[c] *= inv


@kernel
def mirror_upper(A):
    """A (n, n) made symmetric in place: its strict lower triangle set from the upper one."""
    n = A.shape[0]
    for r in range(n):
        for c in range(r + 1, n):
            A[c, r] = A[r, c]


@kernel
def chain_covariance_predict(F, P, q_diag, torque_var, dt, out):
    """``out = F P F^T + G diag(torque_var) G^T + diag(q_diag)`` (nx, nx), ``G = F[:, nx-7:]``
    (df/dtau_ext, through which a joint torque enters), by the block structure of the EKFs' F
    (:func:`ekf_transition`, :func:`commanded_transition`).

    That F is ``T F0``: ``F0`` is the identity but for its first block row ``A = F[:7, :]``
    (d qd+ / dx), and ``T`` the chain of integrators between qd and tau_ext (the blocks of 7 but
    the first and the last, ``nx / 7 - 2`` of them): block row k plus dt times block row k - 1
    (q+ = q + dt qd+, then int q+ = int q + dt q+); the last block (tau_ext, a random walk) is
    the identity. So ``F P F^T = T (F0 P F0^T) T^T`` and ``G = T G0``, where
    ``F0 P F0^T`` differs from P only in its first block row and column (``A P`` and
    ``A P A^T``) and ``G0 = [A[:, nx-7:]; 0; ...; I]``: about ``7 nx^2`` multiplications instead of
    the ``2 nx^3`` of the dense products. The upper triangle is kept and mirrored. P (nx, nx)
    symmetric is read, ``out`` (nx, nx, not P) written.
    """
    nx = P.shape[0]
    te = nx - N
    n_chain = nx // N - 2
    out[:, :] = P
    M = np.zeros((N, nx))  # A P, rows contiguous
    At = np.empty((nx, N))  # A^T
    for r in range(N):
        Mr = M[r]
        Fr = F[r]
        for k in range(nx):
            a = Fr[k]
            At[k, r] = a
            Pk = P[k]
            for c in range(nx):
                Mr[c] += a * Pk[c]
    X00 = np.zeros((N, N))  # A P A^T + A_te diag(torque_var) A_te^T
    for r in range(N):
        Xr = X00[r]
        Mr = M[r]
        for k in range(nx):
            m = Mr[k]
            Ak = At[k]
            for c in range(N):
                Xr[c] += m * Ak[c]
        for k in range(N):
            m = F[r, te + k] * torque_var[k]
            Ak = At[te + k]
            for c in range(N):
                Xr[c] += m * Ak[c]
    for r in range(N):
        out_r = out[r]
        Mr = M[r]
        for c in range(N, nx):
            out_r[c] = Mr[c]
            out[c, r] = Mr[c]
        for c in range(r, N):
            out_r[c] = X00[r, c]
            out[c, r] = X00[r, c]
        for c in range(N):  # A_te diag(torque_var): tau_ext's column of the first block row
            v = F[r, te + c] * torque_var[c]
            out_r[te + c] += v
            out[te + c, r] += v
        out[te + r, te + r] += torque_var[r]
    # T X T^T: the integrators' rows, then their columns.
    for b in range(1, n_chain + 1):
        for r in range(b * N, (b + 1) * N):
            out_r = out[r]
            prev = out[r - N]
            for c in range(nx):
                out_r[c] += dt * prev[c]
    for r in range(nx):
        out_r = out[r]
        for c in range(N, (n_chain + 1) * N):
            out_r[c] += dt * out_r[c - N]
    mirror_upper(out)
    for r in range(nx):
        out[r, r] += q_diag[r]


@kernel
def joseph_update(x, P, qd, q, r_diag, x_out, P_out, K, S, y):
    """Kalman update with the measurement ``z = [qd; q]`` (nz = 14), ``H = [I_nz 0]`` (z picks
    the first nz states) and ``R = diag(r_diag)``, Joseph form.

    ``S = P[:nz, :nz] + R`` (Cholesky ``S = L L^T``), ``K = P[:, :nz] S^-1`` (no H product:
    ``H P`` is the first nz rows of P), ``x+ = x + K y`` with ``y = z - x[:nz]``,
    ``P+ = (I - K H) P (I - K H)^T + K R K^T = P - K HP - (K HP)^T + K S K^T``, summed as
    ``P + K Y + (K Y)^T`` with ``Y = S K^T / 2 - HP``: its upper triangle, mirrored.
    ``NIS = y^T S^-1 y = |L^-1 y|^2``.

    Reads x (nx,), P (nx, nx); writes x_out (nx,), P_out (nx, nx) (neither may be x or P) and,
    when S is positive-definite, K (nx, nz), S (nz, nz) and y (nz,). Returns (NIS, ok): ok is
    False when S is not positive-definite, and then x_out, P_out are copies of x, P and K, S, y
    are left as they were (NIS NaN).
    """
    nx = P.shape[0]
    nz = 2 * N
    L = np.zeros((nz, nz))
    Sl = np.empty((nz, nz))
    for i in range(nz):
        for j in range(nz):
            Sl[i, j] = P[i, j]
        Sl[i, i] += r_diag[i]
    if not cholesky_into(Sl, L):
        x_out[:] = x
        P_out[:, :] = P
        return np.nan, False
    # W = S^-1 [HP | y] (nz, nx + 1) by two triangular solves (row operations, contiguous
    # along the right-hand sides): its first nx columns are K^T.
    m = nx + 1
    W = np.empty((nz, m))
    yl = np.empty(nz)
    for i in range(nz):
        Wi = W[i]
        Pi = P[i]
        for c in range(nx):
            Wi[c] = Pi[c]
        yl[i] = (qd[i] if i < N else q[i - N]) - x[i]
        Wi[nx] = yl[i]
    forward_substitute(L, W)  # L U = [HP | y]
    nis = 0.0
    for i in range(nz):
        nis += W[i, nx] * W[i, nx]
    back_substitute(L, W)  # L^T W = U
    for r in range(nx):  # x+ = x + K y
        x_out[r] = x[r]
    for i in range(nz):
        yi = yl[i]
        Wi = W[i]
        for r in range(nx):
            x_out[r] += Wi[r] * yi
    # P - K HP - (K HP)^T + K S K^T = P + K Y + (K Y)^T with Y = S K^T / 2 - HP (nz, nx):
    # one rank-1 row update per measurement, then the upper triangle, mirrored.
    Y = np.empty((nz, nx))
    for k in range(nz):
        Yk = Y[k]
        Pk = P[k]
        for c in range(nx):
            Yk[c] = -Pk[c]
        for j in range(nz):
            s = 0.5 * Sl[k, j]
            Wj = W[j]
            for c in range(nx):
                Yk[c] += s * Wj[c]
    KY = np.zeros((nx, nx))
    for k in range(nz):
        Yk = Y[k]
        Wk = W[k]
        for r in range(nx):
            a = Wk[r]  # K[r, k]
            row = KY[r]
            for c in range(nx):
                row[c] += a * Yk[c]
    for r in range(nx):
        Pr = P[r]
        out_r = P_out[r]
        KYr = KY[r]
        for c in range(r, nx):
            out_r[c] = Pr[c] + KYr[c] + KY[c, r]
    mirror_upper(P_out)
    for r in range(nx):
        Kr = K[r]
        for i in range(nz):
            Kr[i] = W[i, r]
    S[:, :] = Sl
    y[:] = yl
    return nis, True


@kernel
def paper_ekf_step(x, P, u, gains, a, add_pid, Binv, BinvBc, da_dq, dt, qd, q, q_diag,
                   torque_var, r_diag, F, x_prior, P_prior, K, S, y):
    """One sample of the paper's EKF (:class:`.ekf.PaperEKF`): the prediction with the input u
    (21,) of the last period, then the update with ``[qd; q]``.

    ``a`` (7,) is ``B^-1 (Bc e + tau_ext)`` when ``add_pid`` is False, else ``B^-1 tau_ext`` and
    the PID's acceleration e (:func:`pid_acceleration`) is added here (the controller's B is
    the filter's); Binv, BinvBc, da_dq, gains, dt as in :func:`ekf_transition`. Writes F, the
    prior x_prior (28,), P_prior (28, 28) (:func:`chain_covariance_predict`), and the posterior
    into x, P in place; K, S, y and the result as :func:`joseph_update`.
    """
    acc = a.copy()
    if add_pid:
        e = pid_acceleration(x, u, gains)
        for i in range(N):
            acc[i] = e[i] + a[i]
    return _paper_ekf_predict_update(x, P, acc, Binv, BinvBc, da_dq, gains, dt, qd, q, q_diag,
                                     torque_var, r_diag, F, x_prior, P_prior, K, S, y)


@kernel
def _paper_ekf_predict_update(x, P, acc, Binv, BinvBc, da_dq, gains, dt, qd, q, q_diag,
                              torque_var, r_diag, F, x_prior, P_prior, K, S, y):
    """The prediction with the acceleration ``acc = qdd`` (7,) (:func:`ekf_transition`,
    :func:`chain_covariance_predict`) and the update (:func:`joseph_update`) of
    :func:`paper_ekf_step` and :func:`paper_ekf_chain_step` (the arguments as there)."""
    x_prior[:] = ekf_transition(x, acc, Binv, BinvBc, da_dq, gains, dt, F)
    chain_covariance_predict(F, P, q_diag, torque_var, dt, P_prior)
    return joseph_update(x_prior, P_prior, qd, q, r_diag, x, P, K, S, y)


@kernel
def paper_ekf_chain_step(x, P, u, gains, chain, dt, qd, q, q_diag, torque_var, r_diag, F,
                         x_prior, P_prior, K, S, y, a, Binv, da_dq):
    """One sample of the paper's EKF whose controller's B is the filter's own, with the
    filter's dynamics from :func:`chain_dynamics` (chain (7, CHAIN_WIDTH)): ``a = B^-1 tau_ext``,
    Binv and da_dq at the state's q and tau_ext, written into ``a``, ``Binv``, ``da_dq``, then
    the sample of :func:`paper_ekf_step` with the PID's acceleration added (``B^-1 Bc = I``),
    the other arguments as there. One call from Python instead of two. Returns (nis, ok,
    dynamics_ok): dynamics_ok False (B(q) not positive-definite, e.g. a non-finite state)
    leaves x, P and the step's other outputs untouched (nis NaN, ok False)."""
    qs = np.empty(N)
    tau = np.empty(N)
    for i in range(N):
        qs[i] = x[N + i]
        tau[i] = x[3 * N + i]
    if not chain_dynamics(qs, tau, chain, a, Binv, da_dq):
        return np.nan, False, False
    acc = pid_acceleration(x, u, gains)
    for i in range(N):
        acc[i] += a[i]
    nis, ok = _paper_ekf_predict_update(x, P, acc, Binv, np.eye(N), da_dq, gains, dt, qd, q,
                                        q_diag, torque_var, r_diag, F, x_prior, P_prior, K, S,
                                        y)
    return nis, ok, True


@kernel
def commanded_ekf_step(x, P, a, Binv, da_dq, da_dv, dfric, dt, qd, q, q_diag, torque_var,
                       r_diag, F, x_prior, P_prior, K, S, y):
    """One sample of the commanded-torque EKF (:class:`.ekf_commanded.CommandedTorqueEKF`): the
    prediction (a, Binv, da_dq, da_dv, dfric, dt as in :func:`commanded_transition`), then the
    update with ``[qd; q]``. Writes F, x_prior (21,), P_prior (21, 21) and the posterior into
    x, P in place; K, S, y and the result as :func:`joseph_update`."""
    x_prior[:] = commanded_transition(x, a, Binv, da_dq, da_dv, dfric, dt, F)
    chain_covariance_predict(F, P, q_diag, torque_var, dt, P_prior)
    return joseph_update(x_prior, P_prior, qd, q, r_diag, x, P, K, S, y)



@kernel
def commanded_ekf_chain_step(x, P, u, chain, gravity, gaz, p1, p2, p3, offset, scale, dt, qd,
                             q, q_diag, torque_var, r_diag, F, x_prior, P_prior, K, S, y, tau,
                             dfric, a, Binv, da_dq, da_dv):
    """One sample of the commanded-torque EKF whose model is a revolute chain: with ``gaz``
    True the applied torque and friction derivative of the nominal Gaz friction
    (:func:`gaz_applied_torque`, p1, p2, p3, offset, scale as there) into tau, dfric (7,),
    with ``gaz`` False tau, dfric as the caller computed them (``u - tau_f(qd) + tau_ext`` and
    ``d tau_f / d qd`` of another friction model); the dynamics of
    :func:`chain_aba_derivatives` (chain, gravity as there) at the state's q, qd and tau into
    a, Binv, da_dq, da_dv; then the sample of :func:`commanded_ekf_step` (the other arguments
    as there). One call from Python. Returns (nis, ok, dynamics_ok): dynamics_ok False (B(q)
    not positive-definite, e.g. a non-finite state) leaves x, P and the step's other outputs
    untouched (nis NaN, ok False)."""
    if gaz:
        gaz_applied_torque(x, u, p1, p2, p3, offset, scale, tau, dfric)
    return _commanded_ekf_chain_predict_update(x, P, chain, gravity, dt, qd, q, q_diag,
                                               torque_var, r_diag, F, x_prior, P_prior, K, S,
                                               y, tau, dfric, a, Binv, da_dq, da_dv)


@kernel
def _commanded_ekf_chain_predict_update(x, P, chain, gravity, dt, qd, q, q_diag, torque_var,
                                        r_diag, F, x_prior, P_prior, K, S, y, tau, dfric, a,
                                        Binv, da_dq, da_dv):
    """:func:`commanded_ekf_chain_step` after its applied torque (tau, dfric given), the
    arguments and the result as there."""
    state = np.empty((2, N))
    qds, qs = state[0], state[1]
    for i in range(N):
        qds[i] = x[i]
        qs[i] = x[N + i]
    if not chain_aba_derivatives(qs, qds, tau, chain, gravity, a, Binv, da_dq, da_dv):
        return np.nan, False, False
    nis, ok = commanded_ekf_step(x, P, a, Binv, da_dq, da_dv, dfric, dt, qd, q, q_diag,
                                 torque_var, r_diag, F, x_prior, P_prior, K, S, y)
    return nis, ok, True


#: What :func:`paper_ekf_chain_run` and :func:`commanded_ekf_chain_run` return as the code of
#: the sample they stopped at when the chain kernel refused its dynamics (B(q) not
#: positive-definite): that sample was not stepped.
DYNAMICS_REFUSED = -1


@kernel
def paper_ekf_chain_run(x, P, U, gains, chain, dt, QD, Q, start, stop, q_diag, torque_var,
                        r_diag, F, x_prior, P_prior, K, S, y, a, Binv, da_dq, nis, update_ok,
                        window, state, sample_cap, bound, rel_tol, tau):
    """The samples ``start .. stop - 1`` of a recording through the paper's EKF and its health
    test, in one call: at sample k, :func:`paper_ekf_chain_step` with the input ``U[k]`` (21,:
    the reference of the sample before) and the measurement ``QD[k]``, ``Q[k]`` (7,), then
    :func:`ekf_health` (window, state, sample_cap, bound, rel_tol as there) with the filter's
    NIS (that of its last update, ``nis`` before the first) and ``update_ok``; writes ``tau[k]``
    (7,), the posterior tau_ext. The other arguments as in :func:`paper_ekf_chain_step`. Stops
    after the first sample whose health is not :data:`HEALTH_OK` (the caller recovers the
    filter), or at a sample whose dynamics the chain kernel refused (not stepped, code
    :data:`DYNAMICS_REFUSED`). Returns (k, code, nis,
    update_ok): the sample it stopped at (``stop`` when every sample passed), its code, and the
    filter's NIS and update_ok after its last step."""
    for k in range(start, stop):
        nis_k, ok, dynamics_ok = paper_ekf_chain_step(
            x, P, U[k], gains, chain, dt, QD[k], Q[k], q_diag, torque_var, r_diag, F,
            x_prior, P_prior, K, S, y, a, Binv, da_dq)
        code, nis, update_ok = _ekf_sample_health(dynamics_ok, x, P, nis_k, ok, nis,
                                                  update_ok, window, state, sample_cap, bound,
                                                  rel_tol, tau[k])
        if code != HEALTH_OK:
            return k, code, nis, update_ok
    return stop, HEALTH_OK, nis, update_ok


@kernel
def commanded_ekf_chain_run(x, P, U, chain, gravity, p1, p2, p3, offset, scale, dt, QD, Q,
                            start, stop, q_diag, torque_var, r_diag, F, x_prior, P_prior, K, S,
                            y, tau_applied, dfric, a, Binv, da_dq, da_dv, nis, update_ok,
                            window, state, sample_cap, bound, rel_tol, tau):
    """:func:`paper_ekf_chain_run` for the commanded-torque EKF with the nominal Gaz friction:
    at sample k, :func:`commanded_ekf_chain_step` with the applied torque ``U[k]`` (7,) (the
    sample's effort, the torque applied over the period before it), the other arguments as
    there and in :func:`paper_ekf_chain_run`, which says what it writes and returns."""
    for k in range(start, stop):
        gaz_applied_torque(x, U[k], p1, p2, p3, offset, scale, tau_applied, dfric)
        nis_k, ok, dynamics_ok = _commanded_ekf_chain_predict_update(
            x, P, chain, gravity, dt, QD[k], Q[k], q_diag, torque_var, r_diag, F, x_prior,
            P_prior, K, S, y, tau_applied, dfric, a, Binv, da_dq, da_dv)
        code, nis, update_ok = _ekf_sample_health(dynamics_ok, x, P, nis_k, ok, nis,
                                                  update_ok, window, state, sample_cap, bound,
                                                  rel_tol, tau[k])
        if code != HEALTH_OK:
            return k, code, nis, update_ok
    return stop, HEALTH_OK, nis, update_ok


@kernel
def _ekf_sample_health(dynamics_ok, x, P, nis_k, ok, nis, update_ok, window, state,
                       sample_cap, bound, rel_tol, tau_row):
    """After an EKF's step that gave (nis_k, ok, dynamics_ok), the filter's NIS and update_ok
    before it (nis, update_ok): (code, nis, update_ok) after it. Its :func:`ekf_health` code,
    NIS (nis_k if the update was made, else that of the last) and ok, and its tau_ext (the last
    7 states) into tau_row (7,); :data:`DYNAMICS_REFUSED` and the values before when the step
    was not made (dynamics_ok False)."""
    if not dynamics_ok:
        return DYNAMICS_REFUSED, nis, update_ok
    if ok:
        nis = nis_k
    code = ekf_health(x, P, ok, nis, window, state, sample_cap, bound, rel_tol)
    te = x.shape[0] - N
    for i in range(N):
        tau_row[i] = x[te + i]
    return code, nis, ok


# --- rigid-body dynamics of a revolute chain ----------------------------------------------------
#: Columns of one joint's row in the chain parameters of :func:`chain_dynamics` (built by
#: :meth:`.robot_model.RobotModel.refresh_dynamics` from the Pinocchio model): the joint's axis
#: (0, 1, 2: x, y, z of its own frame), its placement in its parent joint's frame at q = 0
#: (rotation, row-major, and translation [m]), its link's mass [kg], centre of mass in the joint
#: frame [m] and rotational inertia about the centre of mass in the joint frame [kg m^2]
#: (row-major), and the rotor armature on B's diagonal [kg m^2].
CHAIN_AXIS, CHAIN_ROTATION, CHAIN_TRANSLATION = 0, 1, 10
CHAIN_MASS, CHAIN_COM, CHAIN_INERTIA, CHAIN_ARMATURE = 13, 14, 17, 26
CHAIN_WIDTH = 27


@kernel
def chain_dynamics(q, y, chain, a, Binv, da_dq):
    """``a = B(q)^-1 y`` (n,), ``B(q)^-1`` (n, n) and ``d a / d q`` at fixed y (n, n) of a serial
    chain of n revolute joints at rest (qd = 0) without gravity: what Pinocchio's
    ``computeABADerivatives(model, data, q, 0, y)`` gives on the gravity-free model as
    ``(data.ddq, Minv, ddq_dq)``, written into ``a``, ``Binv``, ``da_dq``. Returns False (the
    outputs partly written) when B(q) is not positive-definite (q not finite, or inertias that
    are not physical).

    q (n,) [rad], y (n,) [Nm], chain (n, :data:`CHAIN_WIDTH`) the joints' parameters (the
    ``CHAIN_*`` columns), joint i's parent joint i - 1 (joint 0's the base); a [rad/s^2],
    Binv [1/(kg m^2)], da_dq [1/s^2]. B includes the armature on its diagonal, as Pinocchio's
    does.

    Everything is computed in the base frame, spatial vectors at its origin: joint i's motion
    subspace ``S_i = (p_i x z_i, z_i)`` (linear; angular) for its axis z_i through its origin
    p_i, the link inertias I_k and the composite inertias ``Ic_i = sum_{k >= i} I_k``. B by the
    composite-rigid-body algorithm, ``B_ij = S_i . (Ic_j S_j)`` for ``j >= i``, its inverse by
    Cholesky. For the derivative, ``B(q) a = RNEA(q, 0, a)`` (the velocity terms and their
    q-derivatives vanish at qd = 0), with the accelerations ``A_k = sum_{l <= k} S_l a_l`` and
    the forces ``F_i = sum_{k >= i} I_k A_k``: turning joint j moves every ``S_k``, ``I_k`` of
    k >= j by ``d/dq_j = S_j x``, which gives, with ``w_j = S_j x A_{j-1}``,

        d (B a)_i / d q_j = -(Ic_i S_i) . w_j                  for j <= i,
                          =  S_i . (S_j x* F_j - Ic_j w_j)      for j > i,

    and ``da/dq = -B^-1 d(B a)/dq``: a few thousand flops for 7 joints. It exists for the
    paper EKF's per-sample prediction (:class:`.ekf.PaperEKF`, the replay's hot path), where
    Pinocchio's ABA derivatives cost more per call, through its Python binding, than this
    arithmetic, and where the filter's step compiled with it (:func:`paper_ekf_chain_step`) is
    one call from Python.
    """
    n = q.shape[0]
    ok, sv, sw, mass, h, Io, mc, hc, Ioc, fl, fa = _chain_bodies(q, chain, Binv)
    if not ok:
        return False
    for i in range(n):
        s = 0.0
        for k in range(n):
            s += Binv[i, k] * y[k]
        a[i] = s
    # A_{j-1} (prefix sums of S_l a_l) and w_j = S_j x A_{j-1}; the links' forces I_k A_k,
    # their suffix sums F_j, and phi_j = S_j x* F_j - Ic_j w_j.
    vec = np.empty((6, n, 3))
    wv, ww, Av, Aw, phl, pha = vec[0], vec[1], vec[2], vec[3], vec[4], vec[5]
    Fs = np.zeros((2, n + 1, 3))  # row n: no links beyond the tip
    Fl, Fa = Fs[0], Fs[1]
    small = np.zeros((4, 3))
    gl, ga, av, aw = small[0], small[1], small[2], small[3]
    dtau = np.empty((n, n))
    for j in range(n):
        _motion_cross(sv[j], sw[j], av, aw, wv[j], ww[j])
        for r in range(3):
            av[r] += sv[j, r] * a[j]
            aw[r] += sw[j, r] * a[j]
            Av[j, r] = av[r]
            Aw[j, r] = aw[r]
    for k in range(n - 1, -1, -1):
        _inertia_times(mass[k], h[k], Io[k], Av[k], Aw[k], gl, ga)
        for r in range(3):
            Fl[k, r] = gl[r] + Fl[k + 1, r]
            Fa[k, r] = ga[r] + Fa[k + 1, r]
    for j in range(n):
        _inertia_times(mc[j], hc[j], Ioc[j], wv[j], ww[j], gl, ga)
        _force_cross(sv[j], sw[j], Fl[j], Fa[j], phl[j], pha[j])
        for r in range(3):
            phl[j, r] -= gl[r]
            pha[j, r] -= ga[r]
    for i in range(n):
        for j in range(n):
            s = 0.0
            if j <= i:
                for r in range(3):
                    s -= fl[i, r] * wv[j, r] + fa[i, r] * ww[j, r]
            else:
                for r in range(3):
                    s += sv[i, r] * phl[j, r] + sw[i, r] * pha[j, r]
            dtau[i, j] = s
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s -= Binv[i, k] * dtau[k, j]
            da_dq[i, j] = s
    return True


@kernel
def _chain_bodies(q, chain, Binv):
    """The rigid bodies of a revolute chain at q (q, chain as in :func:`chain_dynamics`) and
    B(q)^-1 (n, n) written into Binv: returns (ok, sv, sw, mass, h, Io, mc, hc, Ioc, fl, fa),
    new arrays: the motion subspaces and links of :func:`_chain_links`, the composite inertias
    of :func:`_chain_composites` and ``Ic_i S_i`` of :func:`_chain_inverse_mass`; ok False
    when B is not positive-definite (Binv, fl, fa partly written)."""
    n = q.shape[0]
    vec = np.empty((6, n, 3))
    sv, sw, h, hc, fl, fa = vec[0], vec[1], vec[2], vec[3], vec[4], vec[5]
    inertias = np.empty((2, n, 3, 3))
    Io, Ioc = inertias[0], inertias[1]
    masses = np.empty((2, n))
    mass, mc = masses[0], masses[1]
    _chain_links(q, chain, sv, sw, mass, h, Io)
    _chain_composites(mass, h, Io, mc, hc, Ioc)
    ok = _chain_inverse_mass(chain, sv, sw, mc, hc, Ioc, fl, fa, Binv)
    return ok, sv, sw, mass, h, Io, mc, hc, Ioc, fl, fa


@kernel
def _chain_links(q, chain, sv, sw, mass, h, Io):
    """The forward kinematics of a revolute chain (q (n,) [rad], chain as in
    :func:`chain_dynamics`) in the base frame, spatial vectors at its origin: writes each
    joint's motion subspace ``S_i = (p_i x z_i, z_i)`` into sv, sw (n, 3) (its axis z_i through
    its origin p_i), and each link's inertia about the base origin: mass (n,) [kg], first moment
    ``h = m c`` (n, 3) [kg m] and rotational inertia Io (n, 3, 3) [kg m^2]."""
    n = q.shape[0]
    small = np.zeros((2, 3))
    p, c = small[0], small[1]
    rot = np.zeros((5, 3, 3))
    R, Rp, Rj, Rq, T = rot[0], rot[1], rot[2], rot[3], rot[4]
    for r in range(3):
        R[r, r] = 1.0
    for i in range(n):
        row = chain[i]
        ax = _chain_frame(row, q[i], R, p, Rp, Rj, Rq)
        for r in range(3):
            sw[i, r] = R[r, ax]
        sv[i, 0] = p[1] * sw[i, 2] - p[2] * sw[i, 1]
        sv[i, 1] = p[2] * sw[i, 0] - p[0] * sw[i, 2]
        sv[i, 2] = p[0] * sw[i, 1] - p[1] * sw[i, 0]
        m = row[CHAIN_MASS]
        mass[i] = m
        for r in range(3):
            c[r] = p[r] + (R[r, 0] * row[CHAIN_COM] + R[r, 1] * row[CHAIN_COM + 1]
                           + R[r, 2] * row[CHAIN_COM + 2])
            h[i, r] = m * c[r]
        for r in range(3):  # T = R I_c
            for k in range(3):
                T[r, k] = (R[r, 0] * row[CHAIN_INERTIA + k] + R[r, 1] * row[CHAIN_INERTIA + 3 + k]
                           + R[r, 2] * row[CHAIN_INERTIA + 6 + k])
        cc = c[0] * c[0] + c[1] * c[1] + c[2] * c[2]
        for r in range(3):  # Io = R I_c R^T + m (|c|^2 1 - c c^T)
            for k in range(3):
                Io[i, r, k] = (T[r, 0] * R[k, 0] + T[r, 1] * R[k, 1] + T[r, 2] * R[k, 2]
                               - m * c[r] * c[k])
            Io[i, r, r] += m * cc


@kernel
def _chain_frame(row, qi, R, p, Rp, Rj, Rq):
    """Advance the base-frame rotation R (3, 3) and origin p (3,) [m] of joint i - 1's frame to
    joint i's at its angle qi [rad] (row: joint i's row of the chain parameters); Rp, Rj, Rq
    (3, 3) scratch. Returns the joint's axis index (0, 1, 2: x, y, z of its frame)."""
    ax = int(row[CHAIN_AXIS])
    for r in range(3):  # p += R t, Rp = R R_placement
        p[r] += (R[r, 0] * row[CHAIN_TRANSLATION] + R[r, 1] * row[CHAIN_TRANSLATION + 1]
                 + R[r, 2] * row[CHAIN_TRANSLATION + 2])
        for k in range(3):
            Rp[r, k] = (R[r, 0] * row[CHAIN_ROTATION + k]
                        + R[r, 1] * row[CHAIN_ROTATION + 3 + k]
                        + R[r, 2] * row[CHAIN_ROTATION + 6 + k])
    cq, sq = math.cos(qi), math.sin(qi)
    Rq[:, :] = 0.0
    Rq[ax, ax] = 1.0
    u1, u2 = (ax + 1) % 3, (ax + 2) % 3
    Rq[u1, u1] = cq
    Rq[u1, u2] = -sq
    Rq[u2, u1] = sq
    Rq[u2, u2] = cq
    for r in range(3):
        for k in range(3):
            Rj[r, k] = Rp[r, 0] * Rq[0, k] + Rp[r, 1] * Rq[1, k] + Rp[r, 2] * Rq[2, k]
    R[:, :] = Rj
    return ax


@kernel
def chain_jacobian(q, chain, tool, J):
    """The Jacobian (6, n) [linear; angular] of a point fixed to the last link of a revolute
    chain at q (n,) [rad], in base-frame axes at that point (Pinocchio's
    ``computeFrameJacobian`` with ``LOCAL_WORLD_ALIGNED``), into J (6, n). chain as in
    :func:`chain_dynamics`; tool (3,) the point in the last joint's frame [m] (a frame's
    orientation does not change its point's Jacobian in base-frame axes). Column i is
    ``(z_i x (p_tool - p_i), z_i)`` for joint i's axis z_i through its origin p_i."""
    n = q.shape[0]
    vec = np.empty((2, n, 3))
    pos, axes = vec[0], vec[1]
    small = np.zeros((2, 3))
    p, pt = small[0], small[1]
    rot = np.zeros((4, 3, 3))
    R, Rp, Rj, Rq = rot[0], rot[1], rot[2], rot[3]
    for r in range(3):
        R[r, r] = 1.0
    for i in range(n):
        ax = _chain_frame(chain[i], q[i], R, p, Rp, Rj, Rq)
        for r in range(3):
            pos[i, r] = p[r]
            axes[i, r] = R[r, ax]
    for r in range(3):
        pt[r] = p[r] + R[r, 0] * tool[0] + R[r, 1] * tool[1] + R[r, 2] * tool[2]
    for i in range(n):
        z = axes[i]
        d0, d1, d2 = pt[0] - pos[i, 0], pt[1] - pos[i, 1], pt[2] - pos[i, 2]
        J[0, i] = z[1] * d2 - z[2] * d1
        J[1, i] = z[2] * d0 - z[0] * d2
        J[2, i] = z[0] * d1 - z[1] * d0
        for r in range(3):
            J[3 + r, i] = z[r]


@kernel
def chain_jacobians(Q, chain, tool, out):
    """:func:`chain_jacobian` at each row of Q (m, n) [rad] into out (m, 6, n), in one call."""
    for s in range(Q.shape[0]):
        chain_jacobian(Q[s], chain, tool, out[s])



@kernel
def _chain_composites(mass, h, Io, mc, hc, Ioc):
    """The composite inertias ``Ic_i = sum_{k >= i} I_k`` of links i..n-1 (mass (n,), first
    moment (n, 3), rotational inertia (n, 3, 3), as :func:`_chain_links` writes them) into mc,
    hc, Ioc."""
    n = mass.shape[0]
    mc[:] = mass
    hc[:, :] = h
    Ioc[:, :, :] = Io
    for i in range(n - 2, -1, -1):
        mc[i] += mc[i + 1]
        for r in range(3):
            hc[i, r] += hc[i + 1, r]
            for k in range(3):
                Ioc[i, r, k] += Ioc[i + 1, r, k]


@kernel
def _chain_inverse_mass(chain, sv, sw, mc, hc, Ioc, fl, fa, Binv):
    """B(q)^-1 (n, n) into Binv from the motion subspaces and composite inertias of
    :func:`_chain_links` and :func:`_chain_composites`: B by the composite-rigid-body
    algorithm, ``B_ij = S_i . (Ic_j S_j)`` for ``j >= i`` plus the armature on the diagonal,
    inverted by Cholesky. Writes ``fS_i = Ic_i S_i`` into fl, fa (n, 3). False (Binv partly
    written) when B is not positive-definite."""
    n = sv.shape[0]
    mats = np.zeros((3, n, n))
    B, L, W = mats[0], mats[1], mats[2]
    for i in range(n):
        _inertia_times(mc[i], hc[i], Ioc[i], sv[i], sw[i], fl[i], fa[i])
    for i in range(n):
        for j in range(i, n):
            b = 0.0
            for r in range(3):
                b += sv[i, r] * fl[j, r] + sw[i, r] * fa[j, r]
            B[i, j] = b
            B[j, i] = b
        B[i, i] += chain[i, CHAIN_ARMATURE]
    if not cholesky_into(B, L):
        return False
    # Binv = L^-T L^-1 from W = L^-1 (lower triangular).
    for j in range(n):
        W[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, n):
            s = 0.0
            for k in range(j, i):
                s += L[i, k] * W[k, j]
            W[i, j] = -s / L[i, i]
    for i in range(n):
        for j in range(i, n):
            s = 0.0
            for k in range(j, n):
                s += W[k, i] * W[k, j]
            Binv[i, j] = s
            Binv[j, i] = s
    return True


@kernel
def _chain_motion(qd, gravity, sv, sw, mass, h, Io, vv, vw, uv, uw, Hv, Hw, Av, Aw):
    """The velocity terms of each link k of a revolute chain in motion (the links of
    :func:`_chain_links`, qd (n,) [rad/s], gravity (3,) [m/s^2]), rows of (n, 3) arrays: its
    velocity ``v_k = sum_{l <= k} S_l qd_l`` (vv, vw), ``u_k = S_k x v_k`` (uv, uw), its momentum
    ``H_k = I_k v_k`` (Hv, Hw) and its acceleration at qdd = 0, ``A_k = a_g - sum_{l <= k} u_l
    qd_l`` with ``a_g = (-gravity, 0)`` (Av, Aw)."""
    n = qd.shape[0]
    for k in range(n):
        for r in range(3):
            vv[k, r] = (vv[k - 1, r] if k > 0 else 0.0) + sv[k, r] * qd[k]
            vw[k, r] = (vw[k - 1, r] if k > 0 else 0.0) + sw[k, r] * qd[k]
        _motion_cross(sv[k], sw[k], vv[k], vw[k], uv[k], uw[k])
        for r in range(3):
            Av[k, r] = (Av[k - 1, r] if k > 0 else -gravity[r]) - uv[k, r] * qd[k]
            Aw[k, r] = (Aw[k - 1, r] if k > 0 else 0.0) - uw[k, r] * qd[k]
        _inertia_times(mass[k], h[k], Io[k], vv[k], vw[k], Hv[k], Hw[k])


@kernel
def _chain_inertia_rates(vv, vw, mass, h, Io, dh, dIo):
    """The time derivative of each link's inertia (its velocity ``v_k = (v, w)`` in vv, vw
    (n, 3), its inertia as :func:`_chain_links` writes it), ``dI_k/dt = v_k x* I_k - I_k v_k x``:
    a symmetric spatial inertia of zero mass, first moment ``dh = m v + w x h`` (n, 3) and
    rotational part ``dIo = [w x, Io] + 2 (h . v) 1 - v h^T - h v^T`` (n, 3, 3)."""
    W = np.zeros((3, 3))
    for k in range(mass.shape[0]):
        v, w, hk, Ik = vv[k], vw[k], h[k], Io[k]
        dh[k, 0] = mass[k] * v[0] + w[1] * hk[2] - w[2] * hk[1]
        dh[k, 1] = mass[k] * v[1] + w[2] * hk[0] - w[0] * hk[2]
        dh[k, 2] = mass[k] * v[2] + w[0] * hk[1] - w[1] * hk[0]
        W[0, 1], W[0, 2], W[1, 2] = -w[2], w[1], -w[0]
        W[1, 0], W[2, 0], W[2, 1] = w[2], -w[1], w[0]
        hv2 = 2.0 * (hk[0] * v[0] + hk[1] * v[1] + hk[2] * v[2])
        for r in range(3):
            for c in range(3):
                s = -v[r] * hk[c] - hk[r] * v[c]
                for m in range(3):
                    s += W[r, m] * Ik[m, c] - Ik[r, m] * W[m, c]
                dIo[k, r, c] = s
            dIo[k, r, r] += hv2


@kernel
def chain_aba_derivatives(q, qd, tau, chain, gravity, a, Binv, da_dq, da_dv):
    """The forward dynamics ``a = B(q)^-1 (tau - C(q, qd) qd - g(q))`` (n,) of a revolute chain
    in motion under gravity, ``B(q)^-1`` (n, n) and ``d a / d q``, ``d a / d qd`` at fixed tau
    (n, n) each: what Pinocchio's ``computeABADerivatives(model, data, q, qd, tau)`` gives as
    ``(data.ddq, Minv, ddq_dq, ddq_dv)``, written into ``a``, ``Binv``, ``da_dq``, ``da_dv``.
    Returns False (the outputs partly written) when B(q) is not positive-definite.

    q (n,) [rad], qd (n,) [rad/s], tau (n,) [Nm], chain as in :func:`chain_dynamics`, gravity
    (3,) the base frame's gravitational acceleration [m/s^2] (Pinocchio's
    ``model.gravity.linear``); a [rad/s^2], Binv [1/(kg m^2)], da_dq [1/s^2], da_dv [1/s].

    In the base frame, spatial vectors at its origin, with the links' terms of
    :func:`_chain_links`, :func:`_chain_motion` and :func:`_chain_inertia_rates`: the
    accelerations ``A_k += sum_{l <= k} S_l a_l``, the forces ``f_k = I_k A_k + v_k x* H_k`` and
    the suffix sums ``F``, ``Hc``, ``Ic``, ``Bc`` of f, H, I and dI/dt over links i..n-1. RNEA
    is ``tau_i = S_i . F_i + armature_i a_i``. Turning joint j turns every link k >= j about
    ``S_j`` (each of their motion, force and inertia by ``S_j x``), but for the parts of v_k and
    A_k that come from the joints up to j; with ``w_j = S_j x A_j + v_j x u_j`` that gives

        d tau_i / d q_j  = -(Ic_i S_i) . w_j + (S_i x* Hc_i - Bc_i S_i) . u_j    for j <= i,
                         =  S_i . (S_j x* F_j - Ic_j w_j - u_j x* Hc_j - Bc_j u_j)  for j > i,
        d tau_i / d qd_j = (Bc_i S_i - S_i x* Hc_i) . S_j - 2 (Ic_i S_i) . u_j    for j <= i,
                         =  S_i . (Bc_j S_j - 2 Ic_j u_j + S_j x* Hc_j)             for j > i,

    and ``da/dx = -B^-1 d tau/dx`` at the acceleration a. At qd = 0 without gravity the q
    derivative is that of :func:`chain_dynamics`. It exists for the commanded-torque EKF's
    per-sample prediction (:class:`.ekf_commanded.CommandedTorqueEKF`), compiled with the
    filter's step (:func:`commanded_ekf_chain_step`).
    """
    n = q.shape[0]
    ok, sv, sw, mass, h, Io, mc, hc, Ioc, fl, fa = _chain_bodies(q, chain, Binv)
    if not ok:
        return False
    inertias = np.empty((2, n, 3, 3))
    dIo, dIoc = inertias[0], inertias[1]
    motion = np.empty((10, n, 3))
    vv, vw, uv, uw = motion[0], motion[1], motion[2], motion[3]
    Hv, Hw, Av, Aw, dh, dhc = motion[4], motion[5], motion[6], motion[7], motion[8], motion[9]
    _chain_motion(qd, gravity, sv, sw, mass, h, Io, vv, vw, uv, uw, Hv, Hw, Av, Aw)
    _chain_inertia_rates(vv, vw, mass, h, Io, dh, dIo)
    zero = np.zeros(n)
    _chain_composites(zero, dh, dIo, zero, dhc, dIoc)
    # The bias forces and torques n = C qd + g (RNEA at a = 0), the momenta's suffix sums.
    sums = np.zeros((4, n + 1, 3))  # row n: no links beyond the tip
    Fl, Fa, Hcl, Hca = sums[0], sums[1], sums[2], sums[3]
    small = np.zeros((8, 3))
    gl, ga, bl, ba, cl, ca, xv, xw = (small[0], small[1], small[2], small[3], small[4],
                                      small[5], small[6], small[7])
    nb = np.empty(n)
    for k in range(n - 1, -1, -1):
        _inertia_times(mass[k], h[k], Io[k], Av[k], Aw[k], gl, ga)
        _force_cross(vv[k], vw[k], Hv[k], Hw[k], bl, ba)
        s = 0.0
        for r in range(3):
            Fl[k, r] = Fl[k + 1, r] + gl[r] + bl[r]
            Fa[k, r] = Fa[k + 1, r] + ga[r] + ba[r]
            Hcl[k, r] = Hcl[k + 1, r] + Hv[k, r]
            Hca[k, r] = Hca[k + 1, r] + Hw[k, r]
            s += sv[k, r] * Fl[k, r] + sw[k, r] * Fa[k, r]
        nb[k] = s
    for i in range(n):
        s = 0.0
        for k in range(n):
            s += Binv[i, k] * (tau[k] - nb[k])
        a[i] = s
    # At the acceleration a: A_k += sum_{l <= k} S_l a_l, and F_k += sum_{l >= k} I_l (that).
    for k in range(n):
        for r in range(3):
            xv[r] += sv[k, r] * a[k]
            xw[r] += sw[k, r] * a[k]
            Av[k, r] += xv[r]
            Aw[k, r] += xw[r]
        _inertia_times(mass[k], h[k], Io[k], xv, xw, gl, ga)
        for r in range(3):
            Hv[k, r] = gl[r]  # H_k is not needed any more: I_k sum_{l <= k} S_l a_l
            Hw[k, r] = ga[r]
    for r in range(3):
        bl[r] = 0.0
        ba[r] = 0.0
    for k in range(n - 1, -1, -1):
        for r in range(3):
            bl[r] += Hv[k, r]
            ba[r] += Hw[k, r]
            Fl[k, r] += bl[r]
            Fa[k, r] += ba[r]
    # Per joint: w_j, psi_j = Bc_j S_j - 2 Ic_j u_j + S_j x* Hc_j (the qd derivative, i < j),
    # chi_j = S_j x* F_j - Ic_j w_j - u_j x* Hc_j - Bc_j u_j (the q derivative, i < j), and
    # beta_j = Bc_j S_j, gamma_j = S_j x* Hc_j (both derivatives, i >= j).
    per = np.empty((10, n, 3))
    wv, ww, psl, psa, chl, cha = per[0], per[1], per[2], per[3], per[4], per[5]
    btl, bta, gml, gma = per[6], per[7], per[8], per[9]
    for j in range(n):
        _motion_cross(sv[j], sw[j], Av[j], Aw[j], wv[j], ww[j])
        _motion_cross(vv[j], vw[j], uv[j], uw[j], gl, ga)
        for r in range(3):
            wv[j, r] += gl[r]
            ww[j, r] += ga[r]
        _inertia_times(0.0, dhc[j], dIoc[j], sv[j], sw[j], btl[j], bta[j])
        _force_cross(sv[j], sw[j], Hcl[j], Hca[j], gml[j], gma[j])
        _inertia_times(mc[j], hc[j], Ioc[j], uv[j], uw[j], gl, ga)
        for r in range(3):
            psl[j, r] = btl[j, r] - 2.0 * gl[r] + gml[j, r]
            psa[j, r] = bta[j, r] - 2.0 * ga[r] + gma[j, r]
        _force_cross(sv[j], sw[j], Fl[j], Fa[j], chl[j], cha[j])
        _inertia_times(mc[j], hc[j], Ioc[j], wv[j], ww[j], gl, ga)
        _force_cross(uv[j], uw[j], Hcl[j], Hca[j], bl, ba)
        _inertia_times(0.0, dhc[j], dIoc[j], uv[j], uw[j], cl, ca)
        for r in range(3):
            chl[j, r] -= gl[r] + bl[r] + cl[r]
            cha[j, r] -= ga[r] + ba[r] + ca[r]
    dtau = np.empty((2, n, n))
    dq, dv = dtau[0], dtau[1]
    for i in range(n):
        for j in range(n):
            sq = 0.0
            sd = 0.0
            if j <= i:
                for r in range(3):
                    sq += ((gml[i, r] - btl[i, r]) * uv[j, r] + (gma[i, r] - bta[i, r]) * uw[j, r]
                           - fl[i, r] * wv[j, r] - fa[i, r] * ww[j, r])
                    sd += ((btl[i, r] - gml[i, r]) * sv[j, r] + (bta[i, r] - gma[i, r]) * sw[j, r]
                           - 2.0 * (fl[i, r] * uv[j, r] + fa[i, r] * uw[j, r]))
            else:
                for r in range(3):
                    sq += sv[i, r] * chl[j, r] + sw[i, r] * cha[j, r]
                    sd += sv[i, r] * psl[j, r] + sw[i, r] * psa[j, r]
            dq[i, j] = sq
            dv[i, j] = sd
    for i in range(n):
        for j in range(n):
            s = 0.0
            t = 0.0
            for k in range(n):
                s -= Binv[i, k] * dq[k, j]
                t -= Binv[i, k] * dv[k, j]
            da_dq[i, j] = s
            da_dv[i, j] = t
    return True


@kernel
def chain_momentum(q, qd, chain, gravity, p, beta):
    """The generalised momentum ``p = B(q) qd`` (n,) [Nm s] and ``beta = C(q, qd)^T qd - g(q)``
    (n,) [Nm] of a revolute chain (q, qd, chain, gravity as in :func:`chain_aba_derivatives`),
    written into p and beta: the terms of the momentum observer
    (:func:`.momentum_observer.momentum_terms`, whose friction is added outside).

    With the links' momenta ``H_k = I_k v_k`` and their suffix sums Hc (:func:`_chain_motion`),
    ``p_i = S_i . Hc_i + armature_i qd_i``; ``C^T qd = dB/dt qd - C qd`` (B's time derivative is
    ``C + C^T``), and the time derivative of ``S_i . Hc_i`` at qdd = 0 without gravity is
    ``(v_i x S_i) . Hc_i + (C qd)_i``, so ``(C^T qd)_i = -u_i . Hc_i``; ``g_i = S_i . (Ic_i
    a_g)``. No matrix is formed: a few hundred flops for 7 joints.
    """
    n = q.shape[0]
    links = np.empty((3, n, 3))
    sv, sw, h = links[0], links[1], links[2]
    Io = np.empty((n, 3, 3))
    mass = np.empty(n)
    _chain_links(q, chain, sv, sw, mass, h, Io)
    motion = np.empty((8, n, 3))
    vv, vw, uv, uw = motion[0], motion[1], motion[2], motion[3]
    Hv, Hw, Av, Aw = motion[4], motion[5], motion[6], motion[7]
    _chain_motion(qd, gravity, sv, sw, mass, h, Io, vv, vw, uv, uw, Hv, Hw, Av, Aw)
    sums = np.zeros((5, 3))
    Hl, Ha, hg, gl, ga = sums[0], sums[1], sums[2], sums[3], sums[4]
    mg = 0.0
    for i in range(n - 1, -1, -1):
        mg += mass[i]
        for r in range(3):
            Hl[r] += Hv[i, r]
            Ha[r] += Hw[i, r]
            hg[r] += h[i, r]
        # Ic_i a_g with a_g = (-gravity, 0): (-mc gravity, -hc x gravity)
        for r in range(3):
            gl[r] = -mg * gravity[r]
        ga[0] = -(hg[1] * gravity[2] - hg[2] * gravity[1])
        ga[1] = -(hg[2] * gravity[0] - hg[0] * gravity[2])
        ga[2] = -(hg[0] * gravity[1] - hg[1] * gravity[0])
        s = chain[i, CHAIN_ARMATURE] * qd[i]
        b = 0.0
        for r in range(3):
            s += sv[i, r] * Hl[r] + sw[i, r] * Ha[r]
            b -= uv[i, r] * Hl[r] + uw[i, r] * Ha[r] + sv[i, r] * gl[r] + sw[i, r] * ga[r]
        p[i] = s
        beta[i] = b


@kernel
def _inertia_times(m, h, Io, v, w, fl, fa):
    """The spatial force (fl, fa) = (m v - h x w, h x v + Io w) (3,) each [N, Nm] of a rigid
    body of mass m, first moment h = m c (3,) and rotational inertia Io (3, 3) about the origin,
    for the motion (v, w) (3,) each at the origin (spatial inertia times motion)."""
    fl[0] = m * v[0] - (h[1] * w[2] - h[2] * w[1])
    fl[1] = m * v[1] - (h[2] * w[0] - h[0] * w[2])
    fl[2] = m * v[2] - (h[0] * w[1] - h[1] * w[0])
    for r in range(3):
        fa[r] = Io[r, 0] * w[0] + Io[r, 1] * w[1] + Io[r, 2] * w[2]
    fa[0] += h[1] * v[2] - h[2] * v[1]
    fa[1] += h[2] * v[0] - h[0] * v[2]
    fa[2] += h[0] * v[1] - h[1] * v[0]


@kernel
def _motion_cross(v1, w1, v2, w2, ov, ow):
    """The motion cross product (v1, w1) x (v2, w2) = (w1 x v2 + v1 x w2, w1 x w2) into
    (ov, ow) (3,) each."""
    ov[0] = w1[1] * v2[2] - w1[2] * v2[1] + v1[1] * w2[2] - v1[2] * w2[1]
    ov[1] = w1[2] * v2[0] - w1[0] * v2[2] + v1[2] * w2[0] - v1[0] * w2[2]
    ov[2] = w1[0] * v2[1] - w1[1] * v2[0] + v1[0] * w2[1] - v1[1] * w2[0]
    ow[0] = w1[1] * w2[2] - w1[2] * w2[1]
    ow[1] = w1[2] * w2[0] - w1[0] * w2[2]
    ow[2] = w1[0] * w2[1] - w1[1] * w2[0]


@kernel
def _force_cross(v, w, fl, fa, ol, oa):
    """The force cross product (v, w) x* (fl, fa) = (w x fl, w x fa + v x fl) into (ol, oa)
    (3,) each."""
    ol[0] = w[1] * fl[2] - w[2] * fl[1]
    ol[1] = w[2] * fl[0] - w[0] * fl[2]
    ol[2] = w[0] * fl[1] - w[1] * fl[0]
    oa[0] = w[1] * fa[2] - w[2] * fa[1] + v[1] * fl[2] - v[2] * fl[1]
    oa[1] = w[2] * fa[0] - w[0] * fa[2] + v[2] * fl[0] - v[0] * fl[2]
    oa[2] = w[0] * fa[1] - w[1] * fa[0] + v[0] * fl[1] - v[1] * fl[0]


# --- controller -------------------------------------------------------------------------------
@kernel
def euler_xyz_matrix(a, b, c):
    """Rx(a) Ry(b) Rz(c) (3, 3)."""
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    cc, sc = math.cos(c), math.sin(c)
    R = np.empty((3, 3))
    R[0, 0] = cb * cc
    R[0, 1] = -cb * sc
    R[0, 2] = sb
    R[1, 0] = ca * sc + sa * sb * cc
    R[1, 1] = ca * cc - sa * sb * sc
    R[1, 2] = -sa * cb
    R[2, 0] = sa * sc - ca * sb * cc
    R[2, 1] = sa * cc + ca * sb * sc
    R[2, 2] = ca * cb
    return R


@kernel
def s_omega_xyz(a, b):
    """S_omega of XYZ Euler angles (3, 3): omega = S phi_dot."""
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    S = np.zeros((3, 3))
    S[0, 0] = 1.0
    S[0, 2] = sb
    S[1, 1] = ca
    S[1, 2] = -sa * cb
    S[2, 1] = sa
    S[2, 2] = ca * cb
    return S


@kernel
def log3(R):
    """Rotation vector (3,) of a rotation matrix (angle in [0, pi])."""
    w = np.empty(3)
    w[0] = R[2, 1] - R[1, 2]
    w[1] = R[0, 2] - R[2, 0]
    w[2] = R[1, 0] - R[0, 1]
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    c = min(1.0, max(-1.0, c))
    theta = math.acos(c)
    if theta < 1e-6:
        return 0.5 * w
    if math.pi - theta < 1e-4:
        # Near pi: the axis from the largest diagonal entry of (R + I) / 2.
        k = 0
        for i in range(1, 3):
            if R[i, i] > R[k, k]:
                k = i
        axis = np.empty(3)
        d = math.sqrt(2.0 * (1.0 + R[k, k]))
        for i in range(3):
            axis[i] = (R[i, k] + (1.0 if i == k else 0.0)) / d
        if axis[0] * w[0] + axis[1] * w[1] + axis[2] * w[2] < 0.0:
            axis = -axis
        return theta * axis
    return (theta / (2.0 * math.sin(theta))) * w


@kernel
def impedance_step(xi, xid, mass, damping, stiffness, p_d, R_d, h, dt, p_c, R_c, twist):
    """One semi-implicit Euler step of M xidd + D xid + K xi = [f; S^T R_d^T mu].

    xi = [p_c - p_d; phi] (6,), xid its rate (6,), updated in place, as are the outputs p_c
    (3,), R_c (3, 3) and twist = [pd_c; omega_c] (6,) (base frame).
    """
    S = s_omega_xyz(xi[3], xi[4])
    w = np.empty(6)
    for i in range(3):
        w[i] = h[i]
    for i in range(3):  # w_rot = S^T R_d^T mu
        acc = 0.0
        for j in range(3):
            mu_d_j = R_d[0, j] * h[3] + R_d[1, j] * h[4] + R_d[2, j] * h[5]
            acc += S[j, i] * mu_d_j
        w[3 + i] = acc
    for i in range(6):
        xid[i] += dt * (w[i] - damping[i] * xid[i] - stiffness[i] * xi[i]) / mass[i]
        xi[i] += dt * xid[i]
    for i in range(3):
        p_c[i] = p_d[i] + xi[i]
    R_c[:, :] = R_d @ euler_xyz_matrix(xi[3], xi[4], xi[5])
    S1 = s_omega_xyz(xi[3], xi[4])
    om = R_d @ (S1 @ xid[3:])
    for i in range(3):
        twist[i] = xid[i]
        twist[3 + i] = om[i]


@kernel
def gaz_friction(qd, p1, p2, p3, offset, scale):
    """Gaz et al. friction p1 / (1 + exp(-p2 (qd + p3))) - offset, times scale (7,)."""
    out = np.empty(qd.shape[0])
    for i in range(qd.shape[0]):
        out[i] = scale * (p1[i] / (1.0 + math.exp(-p2[i] * (qd[i] + p3[i]))) - offset[i])
    return out


@kernel
def gaz_applied_torque(x, u, p1, p2, p3, offset, scale, tau, dfric):
    """What the commanded-torque EKF's model takes at its state x = [qd, q, tau_ext] (21,) and
    applied torque u (7,) [Nm], with the Gaz friction of :func:`gaz_friction`: writes
    ``tau = u - tau_f(qd) + tau_ext`` (7,) [Nm] and ``dfric = d tau_f / d qd`` (7,) [Nm s/rad]
    ``= scale p1 p2 e / (1 + e)^2``, ``e = exp(-p2 (qd + p3))``."""
    for i in range(N):
        e = math.exp(-p2[i] * (x[i] + p3[i]))
        f = scale * (p1[i] / (1.0 + e) - offset[i])
        tau[i] = u[i] - f + x[2 * N + i]
        dfric[i] = scale * p1[i] * p2[i] * e / (1.0 + e) ** 2


@kernel
def clik_pid(ref, meas, q, qd, p_c, R_c, twist, p, R, J, B, gains, k_pc, k_null, q_null, lam,
             dt, e_pc, tau_pid):
    """CLIK (eq. 4) and PID (eq. 5) of one sample; updates ref = [qd_d; q_d; iq_d] and
    meas = [qd; q; iq] in place, writes e_pc (6,) and tau_pid (7,) = B (G (ref - meas)), B (7, 7)
    the inertia at the measured q and G the acceleration gains [Kd; Kp; Ki] (21,).

    qd_d = J^# (twist + k_pc e_pc) + (I - J^# J) k_null (q_null - q_d), with
    J^# = J^T (J J^T + lam^2 I)^-1 evaluated at q_d (J given), so that
    qd_d = v_null + J^T (J J^T + lam^2 I)^-1 (twist + k_pc e_pc - J v_null).
    """
    n = q.shape[0]
    for i in range(3):
        e_pc[i] = p_c[i] - p[i]
    eo = log3(R_c @ R.T)
    for i in range(3):
        e_pc[3 + i] = eo[i]
    v_null = np.empty(n)
    for i in range(n):
        v_null[i] = k_null * (q_null[i] - ref[n + i])
    rhs = np.empty((6, 1))
    Jv = J @ v_null
    for i in range(6):
        rhs[i, 0] = twist[i] + k_pc * e_pc[i] - Jv[i]
    A = J @ J.T
    for i in range(6):
        A[i, i] += lam * lam
    sol, ok = cholesky_solve(A, rhs)
    if not ok:  # cannot happen for lam > 0; keep the reference still
        sol = np.zeros((6, 1))
    for i in range(n):
        acc = 0.0
        for r in range(6):
            acc += J[r, i] * sol[r, 0]
        ref[i] = acc + v_null[i]
        ref[n + i] += dt * ref[i]
        ref[2 * n + i] += dt * ref[n + i]
        meas[i] = qd[i]
        meas[n + i] = q[i]
        meas[2 * n + i] += dt * q[i]
    e = np.empty(n)
    for i in range(n):
        e[i] = (gains[i] * (ref[i] - meas[i]) + gains[n + i] * (ref[n + i] - meas[n + i])
                + gains[2 * n + i] * (ref[2 * n + i] - meas[2 * n + i]))
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += B[i, j] * e[j]
        tau_pid[i] = acc


@kernel
def clip_command(tau, tau_max, tau_prev, max_step, use_rate):
    """Clip tau to +-tau_max and, if use_rate, to tau_prev +- max_step; returns a new array."""
    out = np.empty(tau.shape[0])
    for i in range(tau.shape[0]):
        v = min(tau_max[i], max(-tau_max[i], tau[i]))
        if use_rate:
            v = min(tau_prev[i] + max_step, max(tau_prev[i] - max_step, v))
        out[i] = v
    return out


@kernel
def commanded_transition(x, a, Binv, da_dq, da_dv, dfric, dt, F):
    """Semi-implicit Euler step of B qdd = u - C qd - g - tau_f(qd) + tau_ext and its Jacobian.

    x = [qd, q, tau_ext] (21,), a = qdd (7,), Binv (7, 7), da_dq, da_dv (7, 7) from ABA
    derivatives at the applied torque, dfric = d tau_f / d qd (7,). Writes F (21, 21) and
    returns f(x) (21,).
    """
    xn = x.copy()
    for i in range(N):
        xn[i] += dt * a[i]
    for i in range(N):
        xn[N + i] += dt * xn[i]
    F[:, :] = 0.0
    for i in range(3 * N):
        F[i, i] = 1.0
    # d qd+/dx = [I 0 0] + dt [da/dqd - B^-1 diag(tau_f'), da/dq, B^-1]
    for r in range(N):
        for c in range(N):
            F[r, c] += dt * (da_dv[r, c] - Binv[r, c] * dfric[c])
            F[r, N + c] += dt * da_dq[r, c]
            F[r, 2 * N + c] = dt * Binv[r, c]
    # d q+/dx = [0 I 0] + dt d qd+/dx
    for r in range(N):
        for c in range(3 * N):
            F[N + r, c] += dt * F[r, c]
    return xn


@kernel
def franka_limits(tau, tau_prev, tau_max, max_step):
    """Franka's command limits: rate (tau_prev +- max_step), then magnitude (+-tau_max).

    Returns (limited (7,), rate_limited, torque_limited): whether each limit changed any joint.
    """
    out = np.empty(tau.shape[0])
    rate_hit = False
    torque_hit = False
    for i in range(tau.shape[0]):
        v = tau[i]
        lo = tau_prev[i] - max_step
        hi = tau_prev[i] + max_step
        if v < lo:
            v = lo
            rate_hit = True
        elif v > hi:
            v = hi
            rate_hit = True
        if v > tau_max[i]:
            v = tau_max[i]
            torque_hit = True
        elif v < -tau_max[i]:
            v = -tau_max[i]
            torque_hit = True
        out[i] = v
    return out, rate_hit, torque_hit


@kernel
def quaternion_xyzw(R, out):
    """Unit quaternion [x, y, z, w] (w >= 0) of the rotation matrix R (3, 3) into ``out`` (4,);
    the formula of :func:`.rotations.quaternion_xyzw_from_matrix`."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        out[0] = (R[2, 1] - R[1, 2]) / s
        out[1] = (R[0, 2] - R[2, 0]) / s
        out[2] = (R[1, 0] - R[0, 1]) / s
        out[3] = 0.25 * s
    else:
        i = 0
        if R[1, 1] > R[i, i]:
            i = 1
        if R[2, 2] > R[i, i]:
            i = 2
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        out[i] = 0.25 * s
        out[j] = (R[j, i] + R[i, j]) / s
        out[k] = (R[k, i] + R[i, k]) / s
        out[3] = (R[k, j] - R[j, k]) / s
    if out[3] < 0.0:
        for m in range(4):
            out[m] = -out[m]
    return out


@kernel
def outside_limits(q, qd, low, high, qd_max):
    """Whether any q[i] is outside [low[i], high[i]] or any |qd[i]| > qd_max[i] (the plant's
    joint limit check, :class:`.safety.JointLimitMonitor`)."""
    for i in range(q.shape[0]):
        if q[i] < low[i] or q[i] > high[i] or abs(qd[i]) > qd_max[i]:
            return True
    return False


@kernel
def is_spd(P, rel_tol):
    """Whether P (n, n) is finite, symmetric to ``rel_tol`` relative to max |P| (at least 1) and
    positive-definite (a Cholesky factorisation succeeds)."""
    n = P.shape[0]
    scale = 1.0
    for i in range(n):
        for j in range(n):
            v = P[i, j]
            if not math.isfinite(v):
                return False
            scale = max(scale, abs(v))
    tol = rel_tol * scale
    for i in range(n):
        for j in range(i):
            if abs(P[i, j] - P[j, i]) > tol:
                return False
    return cholesky_into(P, np.zeros((n, n)))


@kernel
def filter_state_code(x, P, rel_tol):
    """The health of a filter's state: 0 if x (n,) and P (n, n) are finite and P is symmetric
    (to ``rel_tol`` relative to max |P|, at least 1) and positive-definite; 1 if x or P is not
    finite; 2 if P is finite but not symmetric positive-definite. One pass for the check an EKF
    runs every sample (the NumPy checks cost ~3x more): :func:`is_spd` already refuses a
    non-finite P, so P is scanned again only when it fails."""
    for v in x:
        if not math.isfinite(v):
            return 1
    if is_spd(P, rel_tol):
        return 0
    n = P.shape[0]
    for i in range(n):
        for j in range(n):
            if not math.isfinite(P[i, j]):
                return 1
    return 2



#: Codes of :func:`ekf_health`: the filter is healthy; its state or covariance is not finite
#: (reset it); its covariance is not symmetric positive-definite, or its update was skipped
#: (repair it); its windowed NIS is above the bound (divergence).
HEALTH_OK, HEALTH_RESET, HEALTH_REPAIR, HEALTH_DIVERGENCE = 0, 1, 2, 3


@kernel
def ekf_health(x, P, update_ok, nis, window, state, sample_cap, bound, rel_tol):
    """The health test of an EKF after its step (:class:`.safety.EkfHealth`, whose docstring
    says what each test means): the :data:`HEALTH_OK`, ... code of the filter's posterior x
    (n,), P (n, n) (:func:`filter_state_code` with ``rel_tol``), its ``update_ok`` and its NIS.
    A finite, positive-definite filter with an update pushes ``min(nis, sample_cap)`` (a NaN:
    sample_cap) into the NIS window: ``window`` (m,), the last m values, and ``state`` (3,)
    = [their sum, the next index, the count of values since the last clear], updated in place
    (the sum summed again from the window at each wrap, so that it does not drift); the code is
    :data:`HEALTH_DIVERGENCE` when the window is full and its sum above ``bound``."""
    code = filter_state_code(x, P, rel_tol)
    if code == 1:
        return HEALTH_RESET
    if not update_ok or code == 2:
        return HEALTH_REPAIR
    value = nis if nis < sample_cap else sample_cap
    m = window.shape[0]
    i = int(state[1])
    state[0] += value - window[i]
    window[i] = value
    i = (i + 1) % m
    state[1] = i
    if i == 0:
        total = 0.0
        for v in window:
            total += v
        state[0] = total
    state[2] += 1.0
    if state[2] >= m and state[0] > bound:
        return HEALTH_DIVERGENCE
    return HEALTH_OK

@kernel
def shifted_gram(J, shift):
    """J J^T + shift I (m, m) for J (m, n)."""
    m, n = J.shape
    A = np.empty((m, m))
    for i in range(m):
        for j in range(i + 1):
            s = 0.0
            for k in range(n):
                s += J[i, k] * J[j, k]
            A[i, j] = s
            A[j, i] = s
        A[i, i] += shift
    return A


@kernel
def damped_wrench(J, tau, damping2, out):
    """h = (J J^T + damping2 I)^-1 J tau into out (m,), for J (m, n), tau (n,): the wrench whose
    J^T h is closest to the joint torques (damped least squares), without forming J^-T.
    Returns False (out undefined) if the damped J J^T is not positive-definite."""
    m, n = J.shape
    A = shifted_gram(J, damping2)
    b = np.empty((m, 1))
    for i in range(m):
        s = 0.0
        for k in range(n):
            s += J[i, k] * tau[k]
        b[i, 0] = s
    X, ok = cholesky_solve(A, b)
    if ok:
        for i in range(m):
            out[i] = X[i, 0]
    return ok


@kernel
def damped_wrenches(Js, tau, damping2, out, ok):
    """:func:`damped_wrench` of every row: ``out[k]`` (N, m) from ``Js[k]`` (N, m, n) and ``tau[k]``
    (N, n), ``ok[k]`` (N,) bool whether it succeeded (``out[k]`` undefined where not). The same
    arithmetic as one call per row, in one call."""
    for k in range(Js.shape[0]):
        ok[k] = damped_wrench(Js[k], tau[k], damping2, out[k])


@kernel
def singular_values_above(J, s0, buf):
    """Whether every singular value of J (m, n), m <= n, is above s0: J J^T - s0^2 I is
    positive-definite (a Cholesky factorisation into ``buf`` (m, m) succeeds: far cheaper than an
    SVD)."""
    buf[:, :] = 0.0
    return cholesky_into(shifted_gram(J, -s0 * s0), buf)


@kernel
def all_finite3(a, b, c):
    """Whether the 1-D arrays a, b and c are all finite (one call instead of three NumPy
    reductions)."""
    for v in a:
        if not math.isfinite(v):
            return False
    for v in b:
        if not math.isfinite(v):
            return False
    for v in c:
        if not math.isfinite(v):
            return False
    return True
