"""Linear stability analysis of the whole 1 kHz loop at rest at a configuration.

The loop of :class:`.runner.ClosedLoop` (plant, impedance law, CLIK, joint PID with dynamics
compensation, the observer whose wrench closes the impedance loop) is linearised about rest at
``q0`` (no external wrench, equilibrium at the TCP pose of ``q0``) and written as one discrete
map ``s_{k+1} = A s_k`` per 1 ms sample, in the runner's order:

1. measurement ``y_k = (q_k, qd_k)`` and ``effort_k`` (the torque applied over [k-1, k]);
2. impedance law (eq. 1-2) on the wrench ``h = C(J) J^-T tau_hat_{k-1}`` (the observer's
   estimate conditioned near singularities, :func:`.controller.wrench_conditioning`),
   CLIK on the measured pose (eq. 4), the inertia-shaped PID ``B(q0) (Kp e + Kd e_dot + Ki int e)``
   (eq. 5) and compensation ``dg/dq dq + tau_f' dqd``;
3. the observer's step (paper EKF with its steady-state Kalman gain, commanded-torque EKF or
   momentum observer), or none (:data:`NO_OBSERVER`: the loop without the wrench);
4. the plant: ``B(q0) qdd = tau_applied - dg/dq dq - tau_f'(0) qd`` integrated by semi-implicit
   Euler, as MuJoCo does, where ``tau_applied`` is the command of ``lag`` samples before (zero-order
   hold: the plant keeps applying an older command while the newer ones are late).

Linearised at rest, the Coriolis terms vanish, the Jacobians J(q0), B(q0) and the friction slope
``tau_f'(0)`` are constant and the command limits are inactive. Near rest this map is what the
simulation does, so a spectral radius above 1 means the run diverges from rest (a test checks
that against :class:`.runner.ClosedLoop`).

Margin. The loop has modes that are slow by design (the PID integrators, ``1 - |z| ~ dt Ki/Kp``,
and the offset of ``int q`` the paper EKF cannot observe, ``|z| = 1``): the spectral radius is
about 1 at every configuration and says nothing of robustness. The margin used here is therefore
the **delay margin**: the largest number of samples ``L`` by which every command may arrive late
(the plant holding the previous one) with the loop still stable for every lag ``0..L``.
:data:`REQUIRED_DELAY_MARGIN` = 2 samples: one late cycle is what a stall of the middleware or
the executor does, and the second covers a run of two and the inertia and friction the model
does not know. Beside it, ``rho_fast`` is the largest root magnitude outside the slow band
(``|1 - z| < dt * SLOW_BAND``), the loop's own speed of convergence; its time constant
``-dt / ln(rho_fast)`` [s] is reported.

Observers. The map does not branch on the observer: each observer's part of it (its states, its
step, its steady Kalman gain) is its :class:`.observer_linearisation.ObserverLinearisation`,
found by the observer's name through the registry (:data:`.observers.OBSERVERS`, field
``linearisation``), and its configuration is the field of :class:`LoopGains` named by its
entry's group. The linearisations live in :mod:`.observer_linearisation`, which imports neither
this module nor the registry, so that the registry names them without importing this module
(which imports the registry). :data:`NO_OBSERVER` is the analysis' own choice of no observer.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from .controller import WrenchConditioner, jacobian_transpose_pinv, wrench_conditioning
from .conventions import DT, N_JOINTS, Q_MAX, Q_MIN
from .observer_linearisation import LoopSignals, ObserverLinearisation, joint_labels
from .observers import OBSERVERS as REGISTRY
from .observers import observer_entry
from .params import ControllerConfig, EkfCommandedConfig, EkfConfig, MomentumConfig, make_config
from .robot_model import RobotModel

N = N_JOINTS
#: Delay margin [samples] required at every configuration of the regular workspace.
REQUIRED_DELAY_MARGIN = 2
#: Largest lag [samples] analysed.
MAX_LAG = 6
#: Modes with ``|1 - z| < dt * SLOW_BAND`` and ``|z| <= 1`` are the slow-by-design ones (the PID
#: integrators, the unobservable int q offset, the null-space pull of k_null <= 2 1/s) [rad/s].
SLOW_BAND = 2.0
#: Roots above 1 + this are unstable (the unobservable ``int q`` offset sits at 1 to rounding).
UNSTABLE_TOL = 1e-6
#: The regular workspace: joint limits less this [rad] ...
WORKSPACE_LIMIT_MARGIN = 0.1
#: ... and a TCP Jacobian whose smallest singular value is at least this [m or rad per rad].
WORKSPACE_SIGMA_MIN = 0.03
#: The loop without an observer: the impedance yields to no wrench (stiff position hold).
NO_OBSERVER = "none"
#: The observers a loop can be closed by: the registry's, then :data:`NO_OBSERVER`.
OBSERVERS = (*REGISTRY, NO_OBSERVER)

_AXES = ("x", "y", "z", "rx", "ry", "rz")


def slow_modes(z: np.ndarray, dt: float = DT) -> np.ndarray:
    """Which roots z (n,) are the slow-by-design ones (:data:`SLOW_BAND`)."""
    return (np.abs(1.0 - z) < dt * SLOW_BAND) & (np.abs(z) <= 1.0 + UNSTABLE_TOL)


def radii(z: np.ndarray, dt: float = DT) -> tuple[float, float]:
    """(spectral radius, largest |z| outside the slow band) of the roots z (n,)."""
    mag = np.abs(z)
    fast = mag[~slow_modes(z, dt)]
    return float(mag.max()), float(fast.max()) if fast.size else 0.0


@dataclass(frozen=True)
class LoopGains:
    """The configuration a loop is analysed with (defaults: the package's)."""

    controller: ControllerConfig = field(default_factory=lambda: make_config("controller"))
    ekf: EkfConfig = field(default_factory=lambda: make_config("ekf"))
    ekf_commanded: EkfCommandedConfig = field(default_factory=lambda: make_config("ekf_commanded"))
    momentum: MomentumConfig = field(default_factory=lambda: make_config("momentum"))
    #: The observer whose wrench closes the impedance loop ('none': stiff position hold).
    observer: str = "ekf"

    def __post_init__(self):
        if self.observer not in OBSERVERS:
            raise ValueError(f"observer: {self.observer!r} is not one of {list(OBSERVERS)}")


assert {e.group for e in REGISTRY.values()} <= {f.name for f in dataclasses.fields(LoopGains)}, \
    "LoopGains has the configuration group of every observer of the registry"


@dataclass
class LinearLoop:
    """``A`` (n, n) of ``s_{k+1} = A s_k`` and the name of every state (n,)."""

    A: np.ndarray
    names: list[str]
    lag: int


@dataclass
class Mode:
    """One eigenvalue of a loop: root ``z``, its magnitude, frequency [Hz], time constant [s]
    (negative when it grows) and the states that take part most (participation factors)."""

    z: complex
    magnitude: float
    frequency_hz: float
    time_constant_s: float
    participation: list[tuple[str, float]]

    def describe(self) -> str:
        parts = ", ".join(f"{n} {p:.2f}" for n, p in self.participation[:3])
        return (f"|z| {self.magnitude:.6f} at {self.frequency_hz:.1f} Hz "
                f"(time constant {self.time_constant_s:.3g} s; {parts})")


@dataclass
class Stability:
    """The analysis at one configuration ``q`` (7,) [rad].

    ``rho[L]`` is the spectral radius with every command ``L`` samples late; the lags are
    analysed from 0 up to the first unstable one (or :data:`MAX_LAG`). ``limiting`` is the
    dominant mode at that last lag analysed: the mode that is unstable there, or, when every lag
    is stable, the one closest to becoming so."""

    q: np.ndarray
    sigma_min: float  # smallest singular value of J(q) [-]
    rho: dict  # lag [samples] -> spectral radius
    rho_fast: dict  # lag -> largest |z| outside the slow band
    delay_margin: int  # largest L with a stable loop for every lag 0..L (-1: unstable at 0)
    limiting: Mode | None

    @property
    def stable(self) -> bool:
        """Stable with the commands on time."""
        return self.delay_margin >= 0

    @property
    def has_margin(self) -> bool:
        return self.delay_margin >= REQUIRED_DELAY_MARGIN

    @property
    def severity(self) -> tuple[int, float]:
        """Sort key, worst first when sorted descending: fewer samples of delay margin, then the
        larger root at the last lag analysed."""
        return (-self.delay_margin, self.rho_fast[max(self.rho_fast)])

    def margin_text(self) -> str:
        lags = ", ".join(f"{k}: {v:.5f}" for k, v in self.rho.items())
        return (f"delay margin {self.delay_margin} sample(s) (required "
                f"{REQUIRED_DELAY_MARGIN}); spectral radius by command lag {{{lags}}}; limiting "
                f"mode {self.limiting.describe()}")

    def as_dict(self) -> dict:
        return {"q": [float(v) for v in self.q], "sigma_min": self.sigma_min,
                "rho": {str(k): v for k, v in self.rho.items()},
                "rho_fast": {str(k): v for k, v in self.rho_fast.items()},
                "delay_margin": self.delay_margin, "has_margin": self.has_margin,
                "limiting_mode": {"magnitude": self.limiting.magnitude,
                                  "frequency_hz": self.limiting.frequency_hz,
                                  "time_constant_s": self.limiting.time_constant_s,
                                  "states": [[n, p] for n, p in self.limiting.participation[:5]]}}


class _Layout:
    """Named slices of the loop's state vector."""

    def __init__(self):
        self.n = 0
        self.slices: dict[str, slice] = {}
        self.labels: list[str] = []

    def add(self, name: str, size: int, labels=None) -> slice:
        s = slice(self.n, self.n + size)
        self.slices[name] = s
        self.n += size
        self.labels += [f"{name}[{labels[i] if labels else i}]" for i in range(size)]
        return s


class _NoObserver:
    """The loop of :data:`NO_OBSERVER`: no states, no estimate (the impedance yields to no
    wrench)."""

    sensitivity = ()

    def states(self):
        return []

    def estimate(self, x, n):
        return np.zeros((N, n))

    def step(self, x, loop):
        return {}


def observer_linearisation(gains: LoopGains, model: RobotModel,
                           dt: float = DT) -> ObserverLinearisation:
    """The linearisation of the observer that closes the loop of ``gains``: its registry entry's
    ``linearisation`` built from its configuration group of ``gains`` (or no observer)."""
    if gains.observer == NO_OBSERVER:
        return _NoObserver()
    entry = observer_entry(gains.observer)
    return entry.linearisation(getattr(gains, entry.group), gains.controller, model, dt)


class LoopModel:
    """Linearised loop of :mod:`.runner` at a configuration, for a gain set.

    Args:
        gains: the controller's and observers' configuration.
        model: the controller's model (default: one with the controller's armature); the plant
            is taken equal to it (matched model), as :class:`.runner.ClosedLoop` simulates it
            with the default plant.
        dt: sample period [s].
    """

    def __init__(self, gains: LoopGains | None = None, model: RobotModel | None = None,
                 dt: float = DT):
        self.gains = gains or LoopGains()
        self.model = model or RobotModel(armature=self.gains.controller.armature)
        self.dt = float(dt)
        #: The closing observer's part of the map (:func:`observer_linearisation`).
        self.observer = observer_linearisation(self.gains, self.model, self.dt)

    # --- the pieces at q0 ------------------------------------------------------------------
    def _terms(self, q0):
        m = self.model
        B = m.mass_matrix(q0)
        Binv = np.linalg.inv(B)
        pm, pd = m.model, m.data
        Gq = pin.computeGeneralizedGravityDerivatives(pm, pd, np.asarray(q0, float)).copy()
        fslope = m.friction_jacobian_diag(np.zeros(N))
        J = m.jacobian(q0)
        _, R0 = m.forward_kinematics(q0)
        return B, Binv, Gq, fslope, J, R0

    def build(self, q0, lag: int = 0) -> LinearLoop:
        """The loop's map A at rest at q0 (7,) [rad] with every command ``lag`` samples late."""
        g, dt = self.gains, self.dt
        c = g.controller
        q0 = np.asarray(q0, dtype=float)
        B, Binv, Gq, fslope, J, R0 = self._terms(q0)
        L = _Layout()
        sv = L.add("plant_qd", N, joint_labels())
        sq = L.add("plant_q", N, joint_labels())
        sqd_ = L.add("ref_q", N, joint_labels())
        siqd = L.add("ref_iq", N, joint_labels())
        siq = L.add("meas_iq", N, joint_labels())
        sxi = L.add("impedance_pose", 6, _AXES)
        sxid = L.add("impedance_rate", 6, _AXES)
        hist = [L.add(f"command_{j + 1}_old", N, joint_labels()) for j in range(lag + 1)]
        obs = self.observer
        so = {name: L.add(name, size, labels) for name, size, labels in obs.states()}
        n = L.n
        eye = np.eye(n)
        X = lambda s: eye[s]
        x_obs = {name: X(s) for name, s in so.items()}
        y_q, y_v = X(sq), X(sv)
        effort = X(hist[lag])  # tau_{k-1-lag}: the torque applied over [k-1, k]
        # Wrench the impedance yields to (the estimate of the previous sample).
        W = wrench_conditioning(J, c.wrench_sigma_threshold) @ jacobian_transpose_pinv(J)
        tau_hat = obs.estimate(x_obs, n)
        h = W @ tau_hat
        Wimp = np.zeros((6, 6))
        Wimp[:3, :3] = np.eye(3)
        Wimp[3:, 3:] = R0.T
        w = Wimp @ h
        M, K, D = c.mass, c.stiffness, c.damping
        xid = X(sxid) + dt * ((w - D[:, None] * X(sxid) - K[:, None] * X(sxi)) / M[:, None])
        xi = X(sxi) + dt * xid
        rot = np.eye(6)
        rot[3:, 3:] = R0
        twist = rot @ xid
        e_pc = rot @ xi - J @ y_q
        v_null = -c.k_null * X(sqd_)
        cond = WrenchConditioner(c.wrench_sigma_threshold)
        cond(J, np.zeros(6))
        JJt = J @ J.T + cond.clik_damping(c.pinv_damping) ** 2 * np.eye(6)
        Jpinv = J.T @ np.linalg.inv(JJt)
        qd_d = Jpinv @ (twist + c.k_pc * e_pc - J @ v_null) + v_null
        q_d = X(sqd_) + dt * qd_d
        iq_d = X(siqd) + dt * q_d
        iq = X(siq) + dt * y_q
        tau = B @ (c.kd[:, None] * (qd_d - y_v) + c.kp[:, None] * (q_d - y_q)
                   + c.ki[:, None] * (iq_d - iq))
        if c.compensate_gravity:
            tau = tau + Gq @ y_q
        if c.compensate_friction:
            tau = tau + fslope[:, None] * y_v
        A = np.zeros((n, n))
        A[sqd_], A[siqd], A[siq], A[sxi], A[sxid] = q_d, iq_d, iq, xi, xid
        A[hist[0]] = tau
        for j in range(1, lag + 1):
            A[hist[j]] = X(hist[j - 1])
        # Observer of sample k.
        signals = LoopSignals(q0=q0, qd=y_v, q=y_q, effort=effort, qd_d=qd_d, q_d=q_d,
                              iq_d=iq_d, B=B, Binv=Binv, Gq=Gq, fslope=fslope)
        for name, rows in obs.step(x_obs, signals).items():
            A[so[name]] = rows
        # Plant (matched to the controller's model), zero-order hold of the late command.
        applied = tau if lag == 0 else X(hist[lag - 1])
        qfrc = applied - Gq @ y_q - fslope[:, None] * y_v if c.compensate_gravity else \
            applied - fslope[:, None] * y_v
        v_new = y_v + dt * (Binv @ qfrc)
        A[sv] = v_new
        A[sq] = y_q + dt * v_new
        return LinearLoop(A, L.labels, lag)

    # --- analysis --------------------------------------------------------------------------
    def modes(self, loop: LinearLoop) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Eigenvalues (n,), right (n, n) and left (n, n) eigenvectors of a loop."""
        import scipy.linalg

        z, vl, vr = scipy.linalg.eig(loop.A, left=True, right=True)
        return z, vr, vl

    def _mode(self, loop: LinearLoop, z, vr, vl, i) -> Mode:
        p = np.abs(vl[:, i].conj() * vr[:, i])
        p = p / p.sum()
        order = np.argsort(p)[::-1]
        zi = complex(z[i])
        mag = abs(zi)
        tc = -self.dt / np.log(mag) if mag != 1.0 else np.inf
        return Mode(zi, float(mag), float(abs(np.angle(zi)) / (2 * np.pi * self.dt)), float(tc),
                    [(loop.names[j], float(p[j])) for j in order[:6]])

    def analyse(self, q0, max_lag: int = MAX_LAG, with_mode: bool = True) -> Stability:
        """Spectral radius and fast radius for lags 0..max_lag (up to the first unstable one),
        the delay margin and, with ``with_mode``, the limiting mode (see the module docstring;
        without it ``limiting`` is None, and the analysis costs one eigen-decomposition less)."""
        q0 = np.asarray(q0, dtype=float)
        rho, rho_fast = {}, {}
        margin = max_lag
        for lag in range(max_lag + 1):
            loop = self.build(q0, lag)
            rho[lag], rho_fast[lag] = radii(np.linalg.eigvals(loop.A), self.dt)
            if rho[lag] > 1.0 + UNSTABLE_TOL:
                margin = lag - 1
                break
        limiting = self.dominant_mode(loop) if with_mode else None
        sigma = float(np.linalg.svd(self.model.jacobian(q0), compute_uv=False)[-1])
        return Stability(q0, sigma, rho, rho_fast, margin, limiting)

    def dominant_mode(self, loop: LinearLoop) -> Mode:
        """The largest root of a loop outside the slow band (or any unstable one)."""
        z, vr, vl = self.modes(loop)
        mag = np.where(slow_modes(z, self.dt), -1.0, np.abs(z))
        return self._mode(loop, z, vr, vl, int(np.argmax(mag)))


#: Gain groups whose sensitivity :func:`limiting_gain` reports: (section, parameter), the
#: controller's and then each observer's (its linearisation's ``sensitivity``).
GAIN_GROUPS = (tuple(("controller", name) for name in ("kp", "kd", "ki", "k_pc", "k_null", "mass",
                                                       "stiffness", "damping_ratio"))
               + tuple((e.group, name) for e in REGISTRY.values()
                       for name in e.linearisation.sensitivity))


def _scaled(gains: LoopGains, section: str, name: str, factor: float) -> LoopGains | None:
    """The gain set with one parameter scaled, or None when the scaled value is out of range."""
    cfg = getattr(gains, section)
    value = np.asarray(getattr(cfg, name), dtype=float) * factor
    try:
        new = make_config(section, {name: value.tolist() if value.ndim else float(value)},
                          base=cfg)
    except ValueError:
        return None
    return dataclasses.replace(gains, **{section: new})


def limiting_gain(result: Stability, gains: LoopGains, model: RobotModel | None = None,
                  factor: float = 1.1) -> list[tuple[str, float]]:
    """Which gain limits the margin at ``result.q``: for every group of :data:`GAIN_GROUPS`
    that acts on the loop, d ln|z| / d ln(gain) of the root that limits it (at the last lag
    ``result`` analysed), by scaling the group by ``factor``; sorted, the most destabilising
    first (positive: raising the gain moves the root outward)."""
    lag = max(result.rho)
    base = result.rho_fast[lag]
    model = model or RobotModel(armature=gains.controller.armature)
    out = []
    observer_section = (None if gains.observer == NO_OBSERVER
                        else observer_entry(gains.observer).group)
    for section, name in GAIN_GROUPS:
        if section != "controller" and section != observer_section:
            continue
        g = _scaled(gains, section, name, factor)
        if g is None:
            continue
        loop = LoopModel(g, model).build(result.q, lag)
        rho = radii(np.linalg.eigvals(loop.A))[1]
        out.append((f"{section}.{name}", (np.log(rho) - np.log(base)) / np.log(factor)))
    return sorted(out, key=lambda kv: -kv[1])


# --- the workspace ---------------------------------------------------------------------------
class WorkspaceSampler:
    """Configurations of the regular workspace: joint limits less
    :data:`WORKSPACE_LIMIT_MARGIN`, free of self-collision (the URDF's collision meshes, the
    pairs that example-robot-data's SRDF disables left out) and with the smallest singular value
    of the TCP Jacobian at least ``sigma_min``."""

    def __init__(self, model: RobotModel | None = None, sigma_min: float = WORKSPACE_SIGMA_MIN,
                 limit_margin: float = WORKSPACE_LIMIT_MARGIN):
        from .robot_model import panda_description_dir, panda_urdf_text

        self.model = model or RobotModel()
        self.sigma_min = float(sigma_min)
        self.low = Q_MIN + limit_margin
        self.high = Q_MAX - limit_margin
        d = panda_description_dir()
        pm = self.model.model
        self._geom = pin.buildGeomFromUrdfString(pm, panda_urdf_text(), pin.COLLISION,
                                                 package_dirs=[str(d.parents[2])])
        self._geom.addAllCollisionPairs()
        srdf = d / "srdf" / "panda.srdf"
        if srdf.is_file():
            pin.removeCollisionPairsFromXML(pm, self._geom, srdf.read_text())
        self._data = pm.createData()
        self._gdata = pin.GeometryData(self._geom)

    def self_collision(self, q) -> bool:
        return bool(pin.computeCollisions(self.model.model, self._data, self._geom, self._gdata,
                                          np.asarray(q, dtype=float), True))

    def sigma(self, q) -> float:
        return float(np.linalg.svd(self.model.jacobian(np.asarray(q, float)),
                                   compute_uv=False)[-1])

    def regular(self, q) -> bool:
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.low) and np.all(q <= self.high)
                    and self.sigma(q) >= self.sigma_min and not self.self_collision(q))

    def sample(self, n: int, seed: int = 0, max_tries: int = 100000) -> np.ndarray:
        """n (n, 7) regular configurations drawn uniformly (rejection), seeded."""
        rng = np.random.default_rng(seed)
        out = []
        for _ in range(max_tries):
            q = self.low + (self.high - self.low) * rng.random(N)
            if self.regular(q):
                out.append(q)
                if len(out) == n:
                    return np.array(out)
        raise RuntimeError(f"only {len(out)} of {n} regular configurations in {max_tries} draws")


# --- checks at run time ----------------------------------------------------------------------
#: Observer that closes the loop for a controller subscribed to each wrench topic's prefix.
OBSERVER_OF_PREFIX = {e.prefix: name for name, e in REGISTRY.items()}


def observer_for_wrench_topic(topic: str) -> str:
    """The observer whose wrench a controller subscribed to ``topic`` yields to
    (:data:`NO_OBSERVER` for no topic; the paper EKF for a topic of no known observer, the most
    demanding case)."""
    if not topic:
        return NO_OBSERVER
    prefix = topic.strip("/").split("/")[0]
    return OBSERVER_OF_PREFIX.get(prefix, "ekf")


def check_loop(q, gains: LoopGains, model: RobotModel | None = None,
               required: int = REQUIRED_DELAY_MARGIN) -> str | None:
    """None when the loop linearised at q (7,) [rad] keeps a delay margin of ``required``
    samples with ``gains``; otherwise why not, with the margin (lags 0..required analysed)."""
    lm = LoopModel(gains, model)
    q = np.asarray(q, dtype=float)
    if lm.analyse(q, max_lag=required, with_mode=False).delay_margin >= required:
        return None
    r = lm.analyse(q, max_lag=required)
    return (f"at q = [{', '.join(f'{v:.3f}' for v in r.q)}] rad (Jacobian's smallest singular "
            f"value {r.sigma_min:.4f}) the loop closed by {gains.observer} would keep a "
            f"{r.margin_text()}")


def reach_configuration(model: RobotModel, q_start, p_goal, R_goal, iterations: int = 100,
                        damping: float = 0.05, tol: float = 1e-5) -> np.ndarray:
    """The configuration (7,) [rad] the CLIK settles at for the TCP pose (p_goal (3,) [m],
    R_goal (3, 3)) starting from q_start: damped least-squares steps on the measured-pose error,
    as :func:`.kernels.clik_pid` integrates it (the null space kept at q_start)."""
    from .rotations import log_so3

    q = np.array(q_start, dtype=float)
    for _ in range(iterations):
        p, R = model.forward_kinematics(q)
        e = np.concatenate([p_goal - p, log_so3(R_goal @ R.T)])
        if np.linalg.norm(e) < tol:
            break
        J = model.jacobian(q)
        q = q + J.T @ np.linalg.solve(J @ J.T + damping ** 2 * np.eye(6), e)
    return q


def check_equilibrium(model: RobotModel, q_now, p_goal, R_goal, gains: LoopGains,
                      sampler: WorkspaceSampler | None = None) -> str | None:
    """None when the equilibrium (p_goal, R_goal) leads the arm from q_now to a configuration
    of the regular workspace where the loop keeps its margin; otherwise why not."""
    q = reach_configuration(model, q_now, p_goal, R_goal)
    p, R = model.forward_kinematics(q)
    from .rotations import log_so3

    miss = float(np.linalg.norm(p - p_goal)) + float(np.linalg.norm(log_so3(R_goal @ R.T)))
    where = f"q = [{', '.join(f'{v:.3f}' for v in q)}] rad"
    if miss > 1e-3:
        return f"the arm cannot reach it from here (the closest TCP pose misses it by {miss:.3g})"
    sampler = sampler or WorkspaceSampler(model)
    if np.any(q < sampler.low) or np.any(q > sampler.high):
        j = int(np.argmax(np.maximum(sampler.low - q, q - sampler.high)))
        return (f"it takes joint {j + 1} to {q[j]:.3f} rad ({where}), within "
                f"{WORKSPACE_LIMIT_MARGIN} rad of its limits [{Q_MIN[j]}, {Q_MAX[j]}]")
    if sampler.self_collision(q):
        return f"the arm would collide with itself at {where}"
    return check_loop(q, gains, model)
