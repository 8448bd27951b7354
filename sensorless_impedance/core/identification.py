"""Least-squares calibration of the observers' model from a free-motion recording.

With no contact, the torque applied to the joints is the model's prediction

    tau = Y(q, qd, qdd) pi + diag(armature) qdd + tau_f(qd) + offset

with ``Y`` Pinocchio's joint-torque regressor (7, 70) and ``pi`` the inertial parameters of the 7
joint bodies (mass, first moments, inertia about the body origin: Pinocchio's
``toDynamicParameters`` order). ``qdd`` comes from a zero-phase filtered derivative of the
measured qd (:func:`prepare`); the torque is the bag's effort (the torque applied over the period
before each sample, so it is shifted by half a period to the sample's time).

Three levels of what is fitted (``level``), each with per-joint friction and offsets:

- ``friction``: friction and offsets only, the inertial model is the URDF's;
- ``payload``: plus a point-mass payload (mass, centre of mass in the flange frame);
- ``inertial``: plus every link's inertial parameters (their deviation from the URDF's,
  ridge-regularised towards them so that directions the trajectory does not excite stay at the
  URDF values) and the rotor armature. Each link is then checked for physical consistency
  (positive mass, positive-definite inertia about the centre of mass, triangle inequalities of
  its principal moments, as Gaz et al. require); a link that fails is refitted as a scaled copy
  of its URDF parameters (physical for any positive scale), and when that is the last link a
  point-mass payload is fitted with it (a scale cannot move its centre of mass);
- ``auto``: ``payload`` or ``inertial``, whichever predicts the validation blocks better.

Everything but the Gaz shape parameters (p2, p3) enters linearly: those are solved by linear
least squares inside a trust-region fit of the shapes (variable projection).

Per joint the friction model is chosen by held-out error: the recording is cut into 2 s blocks
assigned in turn to training (3 of 5), validation (1 of 5) and test (1 of 5); both models are
fitted on training, each joint gets the model with the lower validation RMSE, the final fit uses
training + validation, and the reported RMSE (before = nominal model, after = calibrated) is
on the test blocks only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from scipy.optimize import least_squares
from scipy.signal import butter, sosfiltfilt

from .calibration import (
    FLANGE_FRAME,
    Calibration,
    JointFriction,
    LinkInertial,
    Payload,
    inertial_problems,
)
from .conventions import FRICTION_P2, FRICTION_P3, JOINT_NAMES, N_JOINTS
from .robot_model import RobotModel, friction_torque

LEVELS = ("friction", "payload", "inertial")
FRICTION_CHOICES = ("gaz", "coulomb_viscous")
#: Smoothing velocity of the Coulomb term, tanh(qd / smoothing) [rad/s] (fixed: the model is
#: then linear in its two gains).
COULOMB_SMOOTHING = 0.02
#: Regularisation of the link parameters: a deviation of one scale unit costs as much as this
#: RMS torque residual [Nm] on every sample.
REGULARISATION_NM = 0.05
N = N_JOINTS


@dataclass
class FitData:
    """Samples for the fit: t (M,) [s], q, qd [rad, rad/s], qdd [rad/s^2], tau [Nm] (M, 7),
    block (M,) 'train' | 'val' | 'test'."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau: np.ndarray
    block: np.ndarray

    def subset(self, mask: np.ndarray) -> FitData:
        return FitData(self.t[mask], self.q[mask], self.qd[mask], self.qdd[mask], self.tau[mask],
                       self.block[mask])


def prepare(t: np.ndarray, q: np.ndarray, qd: np.ndarray, effort: np.ndarray, *,
            cutoff_hz: float = 10.0, decimate: int = 10, trim_s: float = 0.5,
            block_s: float = 2.0) -> FitData:
    """Filtered, differentiated, decimated samples from a uniformly sampled recording.

    Args:
        t: (K,) sample times [s] (uniform period).
        q, qd, effort: (K, 7) measured q [rad], qd [rad/s], torque applied over the period
            BEFORE each sample [Nm].
        cutoff_hz: zero-phase 4th-order Butterworth low-pass applied to q, qd and the torque.
        decimate: keep every n-th sample after filtering.
        trim_s: dropped at each end (filter transients) [s].
        block_s: length of the train/val/test blocks [s].
    """
    t = np.asarray(t, dtype=float)
    dt = float(np.median(np.diff(t)))
    if not dt > 0.0:
        raise ValueError("times must increase")
    if cutoff_hz >= 0.5 / dt:
        raise ValueError(f"cutoff_hz {cutoff_hz} must be below the Nyquist frequency {0.5 / dt}")
    # The torque over [k-1, k] belongs to the time k - 1/2: average consecutive ones to get the
    # torque at sample k (the last sample keeps its own).
    tau = np.asarray(effort, dtype=float).copy()
    tau[:-1] = 0.5 * (tau[:-1] + tau[1:])
    sos = butter(4, cutoff_hz, fs=1.0 / dt, output="sos")
    qf = sosfiltfilt(sos, q, axis=0)
    qdf = sosfiltfilt(sos, qd, axis=0)
    tauf = sosfiltfilt(sos, tau, axis=0)
    qdd = np.gradient(qdf, dt, axis=0)
    keep = np.flatnonzero((t >= t[0] + trim_s) & (t <= t[-1] - trim_s))[::decimate]
    if keep.size < 50:
        raise ValueError(f"recording too short for a calibration: {keep.size} samples after "
                         f"trimming {trim_s} s at each end and decimating by {decimate}")
    pattern = np.array(["train", "train", "train", "val", "test"])
    block = pattern[(((t[keep] - t[keep][0]) // block_s).astype(int)) % len(pattern)]
    return FitData(t[keep], qf[keep], qdf[keep], qdd[keep], tauf[keep], block)


# --------------------------------------------------------------------------------------------------
# The parametrised prediction: linear in everything but the Gaz shape (p2, p3)
# --------------------------------------------------------------------------------------------------
def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def gaz_shape(qd: np.ndarray, p2: float, p3: float) -> np.ndarray:
    """Gaz friction per unit p1: s(p2 (qd + p3)) - s(p2 p3), s the logistic function."""
    return _sigmoid(p2 * (qd + p3)) - _sigmoid(p2 * p3)


#: Bounds of the Gaz shape parameters p2 [s/rad] and p3 [rad/s].
P2_BOUNDS = (0.5, 200.0)
P3_BOUNDS = (-0.5, 0.5)


class _Problem:
    """One fit: a choice of friction model per joint, a level and, for 'inertial', a mode per link.

    For given Gaz shapes (p2, p3 of the 'gaz' joints) the prediction is linear in the remaining
    parameters ``beta``: p1 (gaz) or (coulomb, viscous) per joint, offsets, and the payload
    (m, m c) or, per link, either the deviation dpi (10) of its parameters from the URDF's
    (ridge-regularised, mode 'full') or one scale of its URDF parameters (mode 'scale', physical
    for any scale > 0), plus the armature (7). The shapes are fitted by a trust-region method on
    the residual with beta projected out (variable projection, Golub & Pereyra); beta is then
    solved with its bounds (:func:`scipy.optimize.lsq_linear`).
    """

    def __init__(self, data: FitData, Y: np.ndarray, pi_nom: np.ndarray, base_armature,
                 level: str, friction: tuple[str, ...], model: pin.Model,
                 link_mode: tuple[str, ...] | None = None, start: dict | None = None):
        self.data, self.Y, self.pi_nom, self.level = data, Y, pi_nom, level
        self.friction = tuple(friction)
        self.base_armature = np.asarray(base_armature, dtype=float)
        self.M = data.q.shape[0]
        self.gaz = [j for j, k in enumerate(friction) if k == "gaz"]
        self.link_mode = ("full",) * N if link_mode is None else tuple(link_mode)
        self.flange = model.frames[model.getFrameId(FLANGE_FRAME)].placement
        self.shape0 = np.concatenate([[FRICTION_P2[j] for j in self.gaz],
                                      [FRICTION_P3[j] for j in self.gaz]])
        if start is not None:  # warm start from a previous fit's Gaz shapes
            shapes = [(f.params["p2"], f.params["p3"]) for j, f in enumerate(start["friction"])
                      if j in self.gaz and f.model == "gaz"]
            if len(shapes) == len(self.gaz):
                self.shape0 = np.concatenate([[a for a, _ in shapes], [b for _, b in shapes]])
        self.payload_inertia = np.zeros(10)  # second-moment part of a point-mass payload
        #: A point-mass payload is fitted at level 'payload', and at 'inertial' when the last
        #: link is only scaled (a scale alone cannot move its centre of mass).
        self.has_payload = level == "payload" or (level == "inertial"
                                                  and self.link_mode[-1] == "scale")

    # --- columns -----------------------------------------------------------------------------
    def gaz_columns(self, shape: np.ndarray, data: FitData) -> np.ndarray:
        """(M*7, n_gaz): the Gaz friction per unit p1 of each 'gaz' joint, on its rows."""
        M, ng = data.q.shape[0], len(self.gaz)
        G = np.zeros((M * N, ng))
        for g, j in enumerate(self.gaz):
            G[np.arange(M) * N + j, g] = gaz_shape(data.qd[:, j], shape[g], shape[ng + g])
        return G

    def constant_columns(self, Y: np.ndarray, data: FitData):
        """(C (M*7, p), fixed (M*7,), low, high, names, reg (p,)) of every other parameter.

        ``reg`` holds the ridge weight of each column (0: none): one scale unit of a link's
        parameters (half its URDF value plus a floor) costs REGULARISATION_NM RMS on every
        residual."""
        M = data.q.shape[0]
        rows = lambda j: np.arange(M) * N + j
        cols, low, high, names, reg = [], [], [], [], []

        def add(c, lo, hi, name, w=0.0):
            cols.append(c), low.append(lo), high.append(hi), names.append(name), reg.append(w)

        for j, kind in enumerate(self.friction):
            if kind == "coulomb_viscous":
                c1, c2 = np.zeros(M * N), np.zeros(M * N)
                c1[rows(j)] = np.tanh(data.qd[:, j] / COULOMB_SMOOTHING)
                c2[rows(j)] = data.qd[:, j]
                add(c1, 0.0, 50.0, f"fc_{j}")
                add(c2, 0.0, 50.0, f"fv_{j}")
        for j in range(N):
            c = np.zeros(M * N)
            c[rows(j)] = 1.0
            add(c, -50.0, 50.0, f"offset_{j}")
        fixed = Y @ self.pi_nom
        if self.level == "inertial":
            w0 = REGULARISATION_NM * math.sqrt(self.M * N)
            for i, mode in enumerate(self.link_mode):
                Yi, p = Y[:, 10 * i:10 * i + 10], self.pi_nom[10 * i:10 * i + 10]
                if mode == "scale":
                    add(Yi @ p, -0.9, 10.0, f"scale_{i}", w0 / 0.5)
                    continue
                scale = np.concatenate([[0.5 * abs(p[0]) + 0.1], 0.5 * np.abs(p[1:4]) + 0.02,
                                        0.5 * np.abs(p[4:]) + 0.005])
                for k in range(10):
                    add(Yi[:, k], -np.inf, np.inf, f"dpi_{10 * i + k}", w0 / scale[k])
            for j in range(N):
                c = np.zeros(M * N)
                c[rows(j)] = data.qdd[:, j]
                add(c, 0.0, 10.0, f"armature_{j}")
        else:
            fixed = fixed + (self.base_armature * data.qdd).ravel()
        if self.has_payload:
            # m and m c (joint-7 frame) enter linearly; the point mass's second moment is
            # updated by fixed-point iteration (payload_inertia).
            Y7 = Y[:, 60:70]
            add(Y7[:, 0], 0.0, 10.0, "payload_m")
            for k, axis in enumerate("xyz"):
                add(Y7[:, 1 + k], -np.inf, np.inf, f"payload_mc{axis}")
            fixed = fixed + Y7 @ self.payload_inertia
        return (np.column_stack(cols), fixed, np.array(low), np.array(high), names,
                np.array(reg))

    # --- solving -----------------------------------------------------------------------------
    def _setup(self) -> None:
        C, fixed, self.c_low, self.c_high, self.c_names, reg = self.constant_columns(self.Y,
                                                                                    self.data)
        b = self.data.tau.ravel() - fixed
        R = np.diag(reg)[reg > 0.0]
        self.C_aug = np.vstack([C, R])
        self.b_aug = np.concatenate([b, np.zeros(R.shape[0])])
        self.n_rows = C.shape[0]
        self.Q, self.Rc = np.linalg.qr(self.C_aug)
        self.b_perp = self.b_aug - self.Q @ (self.Q.T @ self.b_aug)

    def _augmented_gaz(self, shape: np.ndarray) -> np.ndarray:
        G = self.gaz_columns(shape, self.data)
        return np.vstack([G, np.zeros((self.C_aug.shape[0] - self.n_rows, G.shape[1]))])

    def projected_residual(self, shape: np.ndarray) -> np.ndarray:
        """Residual with every linear parameter at its unbounded optimum."""
        G = self._augmented_gaz(shape)
        Gp = G - self.Q @ (self.Q.T @ G)
        beta_g = np.linalg.lstsq(Gp, self.b_perp, rcond=None)[0]
        return self.b_perp - Gp @ beta_g

    def solve_linear(self, shape: np.ndarray):
        """(beta_gaz (p1 per gaz joint), beta_const) with bounds, for the shapes ``shape``."""
        from scipy.optimize import lsq_linear

        G = self._augmented_gaz(shape)
        A = np.hstack([G, self.C_aug])
        low = np.concatenate([np.zeros(G.shape[1]), self.c_low])
        high = np.concatenate([np.full(G.shape[1], 50.0), self.c_high])
        beta = np.linalg.lstsq(A, self.b_aug, rcond=None)[0]
        if np.any(beta < low) or np.any(beta > high):
            beta = lsq_linear(A, self.b_aug, bounds=(low, high), method="bvls").x
        return beta[:G.shape[1]], beta[G.shape[1]:]

    def fit(self) -> dict:
        """Solve; returns the parameters (see :meth:`unpack`)."""
        for _ in range(3 if self.has_payload else 1):
            self._setup()
            shape = np.zeros(0)
            if self.gaz:
                ng = len(self.gaz)
                low = np.concatenate([[P2_BOUNDS[0]] * ng, [P3_BOUNDS[0]] * ng])
                high = np.concatenate([[P2_BOUNDS[1]] * ng, [P3_BOUNDS[1]] * ng])
                sol = least_squares(self.projected_residual, self.shape0, bounds=(low, high),
                                    method="trf", x_scale=np.maximum(np.abs(self.shape0), 0.02),
                                    diff_step=1e-4, max_nfev=50, xtol=1e-6, ftol=1e-9)
                shape = sol.x
                self.shape0 = shape  # the next fixed-point pass starts here
            beta_g, beta_c = self.solve_linear(shape)
            params = self.unpack(shape, beta_g, beta_c)
            if self.has_payload:
                m, mc = params["payload_joint7"]
                self.payload_inertia = _point_mass_second_moment(m, mc)
        return params

    def unpack(self, shape: np.ndarray, beta_g: np.ndarray, beta_c: np.ndarray) -> dict:
        ng = len(self.gaz)
        value = dict(zip(self.c_names, beta_c, strict=True))
        friction = []
        for j, kind in enumerate(self.friction):
            if kind == "gaz":
                g = self.gaz.index(j)
                friction.append(JointFriction("gaz", {"p1": float(beta_g[g]),
                                                      "p2": float(shape[g]),
                                                      "p3": float(shape[ng + g])}))
            else:
                friction.append(JointFriction("coulomb_viscous", {
                    "coulomb": float(value[f"fc_{j}"]), "viscous": float(value[f"fv_{j}"]),
                    "smoothing": COULOMB_SMOOTHING}))
        out = {"friction": friction, "offset": np.array([value[f"offset_{j}"] for j in range(N)]),
               "dpi": np.zeros(10 * N), "armature": self.base_armature.copy(), "payload": None}
        if self.level == "inertial":
            for i, mode in enumerate(self.link_mode):
                if mode == "scale":
                    out["dpi"][10 * i:10 * i + 10] = (value[f"scale_{i}"]
                                                      * self.pi_nom[10 * i:10 * i + 10])
                else:
                    out["dpi"][10 * i:10 * i + 10] = [value[f"dpi_{10 * i + k}"] for k in range(10)]
            out["armature"] = np.array([value[f"armature_{j}"] for j in range(N)])
        if self.has_payload:
            m = float(value["payload_m"])
            mc = np.array([value["payload_mcx"], value["payload_mcy"], value["payload_mcz"]])
            c_joint = mc / m if m > 1e-6 else np.zeros(3)
            out["payload_joint7"] = (m, mc)
            out["payload"] = (m, self.flange.actInv(c_joint))  # com in the flange frame
            if m > 1e-6:
                out["dpi"][60:70] += pin.Inertia(m, c_joint, np.zeros((3, 3))).toDynamicParameters()
        return out

    def predict(self, params: dict, Y: np.ndarray, data: FitData) -> np.ndarray:
        """Torque (M, 7) [Nm] of the fitted model on other samples."""
        tau = (Y @ (self.pi_nom + params["dpi"])).reshape(-1, N)
        tau += params["armature"] * data.qdd
        for j, f in enumerate(params["friction"]):
            tau[:, j] += f.torque(data.qd[:, j])
        return tau + params["offset"]


def _point_mass_second_moment(m: float, mc: np.ndarray) -> np.ndarray:
    """Inertia-about-origin part (10,) of a point mass m [kg] with first moment mc (joint 7)."""
    out = np.zeros(10)
    if m > 1e-6:
        out[4:] = pin.Inertia(m, mc / m, np.zeros((3, 3))).toDynamicParameters()[4:]
    return out


def regressor(model: pin.Model, data: FitData) -> np.ndarray:
    """Stacked joint-torque regressor (M * 7, 70), rows sample-major."""
    pdata = model.createData()
    Y = np.empty((data.q.shape[0] * N, 10 * N))
    for i in range(data.q.shape[0]):
        Y[i * N:(i + 1) * N] = pin.computeJointTorqueRegressor(model, pdata, data.q[i], data.qd[i],
                                                              data.qdd[i])
    return Y


def nominal_parameters(model: pin.Model) -> np.ndarray:
    return np.concatenate([model.inertias[i].toDynamicParameters() for i in range(1, N + 1)])


def nominal_prediction(data: FitData, Y: np.ndarray, pi_nom: np.ndarray, armature) -> np.ndarray:
    """The uncalibrated model's torque (M, 7): URDF inertias, configured armature, Gaz friction."""
    return ((Y @ pi_nom).reshape(-1, N) + np.asarray(armature) * data.qdd
            + friction_torque(data.qd))


def _rmse(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean((a - b) ** 2, axis=0))


def link_feasibility(pi: np.ndarray, link: int | None = None) -> list[str]:
    """Why the links (or only ``link``, 0-based) of the parameter vector (70,) are not
    physical: positive mass, positive-definite inertia about the com, triangle inequalities."""
    problems = []
    for i in range(N) if link is None else (link,):
        p = pi[10 * i:10 * i + 10]
        if not p[0] > 0.0:
            problems.append(f"{JOINT_NAMES[i]}: mass {p[0]:.4f} kg is not positive")
            continue
        inertia = pin.Inertia.FromDynamicParameters(p)
        for msg in inertial_problems(inertia.mass, inertia.inertia):
            problems.append(f"{JOINT_NAMES[i]}: {msg}")
    return problems


@dataclass
class CalibrationResult:
    """What :func:`calibrate` found and how well it predicts held-out data."""

    calibration: Calibration
    level: str
    friction_choice: tuple[str, ...]
    rmse_before: np.ndarray  # (7,) [Nm] test blocks, nominal model
    rmse_after: np.ndarray  # (7,) [Nm] test blocks, calibrated model
    validation_rmse: dict  # friction kind -> (7,) [Nm]
    samples: dict  # block -> count
    notes: list = field(default_factory=list)

    def table(self) -> str:
        lines = [f"calibration ({self.level}): held-out prediction RMSE per joint [Nm] "
                 f"({self.samples.get('test', 0)} test samples)",
                 f"  {'joint':<14}{'friction':>17}{'before':>10}{'after':>10}{'ratio':>8}"]
        for j, n in enumerate(JOINT_NAMES):
            ratio = (self.rmse_after[j] / self.rmse_before[j] if self.rmse_before[j] > 0
                     else math.nan)
            lines.append(f"  {n:<14}{self.friction_choice[j]:>17}{self.rmse_before[j]:>10.4f}"
                         f"{self.rmse_after[j]:>10.4f}{ratio:>8.3f}")
        lines.append(f"  mean{'':27}{np.mean(self.rmse_before):>10.4f}"
                     f"{np.mean(self.rmse_after):>10.4f}")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def _fit_levels(level: str) -> tuple[str, ...]:
    return ("payload", "inertial") if level == "auto" else (level,)


def calibrate(data: FitData, *, level: str = "auto", armature=0.0,
              friction: tuple[str, ...] | None = None) -> CalibrationResult:
    """Fit a calibration on ``data`` (see the module docstring).

    Args:
        data: from :func:`prepare` (train / val / test blocks).
        level: one of :data:`LEVELS`, or ``"auto"``: 'payload' or 'inertial', whichever has the
            lower mean validation RMSE.
        armature: the observers' configured armature [kg m^2] (the nominal model's).
        friction: force the friction model per joint (7 of :data:`FRICTION_CHOICES`) instead of
            choosing by validation error.
    """
    if level not in LEVELS + ("auto",):
        raise ValueError(f"level: {level!r} is not one of {list(LEVELS) + ['auto']}")
    armature = np.broadcast_to(np.asarray(armature, dtype=float), (N,)).copy()
    model = RobotModel(armature=armature).model
    pi_nom = nominal_parameters(model)
    notes = []
    train, val, test = (data.subset(data.block == b) for b in ("train", "val", "test"))
    fit_set = data.subset(data.block != "test")
    for name, part in (("train", train), ("val", val), ("test", test)):
        if part.q.shape[0] < 20:
            raise ValueError(f"too few {name} samples ({part.q.shape[0]}): record longer")
    Y = {name: regressor(model, part) for name, part in
         (("train", train), ("val", val), ("test", test), ("fit", fit_set))}

    # Model selection on the validation blocks: friction model per joint, then the level.
    validation = {}
    choice = {}
    for lv in _fit_levels(level):
        val_rmse = {}
        kinds = FRICTION_CHOICES if friction is None else ("forced",)
        for kind in kinds:
            fr = (kind,) * N if friction is None else tuple(friction)
            pb = _Problem(train, Y["train"], pi_nom, armature, lv, fr, model)
            params = pb.fit()
            if lv == "inertial":  # select with the links that would be kept (see below)
                bad = [i for i in range(N) if link_feasibility(pi_nom + params["dpi"], i)]
                if bad:
                    pb = _Problem(train, Y["train"], pi_nom, armature, lv, fr, model,
                                  tuple("scale" if i in bad else "full" for i in range(N)), params)
                    params = pb.fit()
            val_rmse[kind] = _rmse(pb.predict(params, Y["val"], val), val.tau)
        if friction is None:
            choice[lv] = tuple(min(FRICTION_CHOICES, key=lambda k: val_rmse[k][j])
                               for j in range(N))
            best = np.min(np.vstack([val_rmse[k] for k in FRICTION_CHOICES]), axis=0)
        else:
            choice[lv] = tuple(friction)
            best = val_rmse["forced"]
        validation[lv] = {k: [float(x) for x in v] for k, v in val_rmse.items()}
        validation[lv]["best_mean"] = float(np.mean(best))
    if friction is not None and (len(friction) != N or any(k not in FRICTION_CHOICES
                                                           for k in friction)):
        raise ValueError(f"friction: expected 7 of {list(FRICTION_CHOICES)}, got {friction!r}")
    chosen = min(validation, key=lambda lv: validation[lv]["best_mean"])
    if level == "auto":
        notes.append("level auto: validation mean RMSE "
                     + ", ".join(f"{lv} {validation[lv]['best_mean']:.4f} Nm" for lv in validation)
                     + f" -> {chosen}")
    level, friction = chosen, choice[chosen]

    # Final fit on train + validation. A link whose full parameter set comes out unphysical is
    # refitted as a scaled copy of its URDF parameters (physical for any positive scale).
    mode = ["full"] * N
    params = None
    for _attempt in range(N + 1):
        pb = _Problem(fit_set, Y["fit"], pi_nom, armature, level, friction, model, tuple(mode),
                      params)
        params = pb.fit()
        if level != "inertial":
            break
        bad = [i for i in range(N) if link_feasibility(pi_nom + params["dpi"], i)]
        if not bad:
            break
        for i in bad:
            notes.append(f"inertial fit of {JOINT_NAMES[i]} not physical "
                         f"({link_feasibility(pi_nom + params['dpi'], i)[0]}): refitted as a "
                         f"scaled URDF link")
            mode[i] = "scale"
    if level == "inertial":
        problems = link_feasibility(pi_nom + params["dpi"])
        if problems:
            raise ValueError(f"inertial calibration is not physically consistent: {problems[0]}")

    before = _rmse(nominal_prediction(test, Y["test"], pi_nom, armature), test.tau)
    after = _rmse(pb.predict(params, Y["test"], test), test.tau)
    links = payload = None
    if level == "inertial":
        pi = pi_nom + params["dpi"]
        links = []
        for i in range(N):
            inertia = pin.Inertia.FromDynamicParameters(pi[10 * i:10 * i + 10])
            I = inertia.inertia
            links.append(LinkInertial(float(inertia.mass), tuple(float(v) for v in inertia.lever),
                                      (I[0, 0], I[0, 1], I[1, 1], I[0, 2], I[1, 2], I[2, 2])))
        links = tuple(links)
    elif level == "payload":
        m, c = params["payload"]
        payload = Payload(float(m), tuple(float(v) for v in c))
    fit_info = {
        "level": level,
        "friction_choice": list(friction),
        "held_out_rmse_before": [float(v) for v in before],
        "held_out_rmse_after": [float(v) for v in after],
        "validation_rmse": validation,
        "samples": {b: int(np.sum(data.block == b)) for b in ("train", "val", "test")},
        "base_armature": [float(v) for v in armature],
    }
    cal = Calibration(tuple(params["friction"]), np.array(params["offset"], dtype=float),
                      np.array(params["armature"], dtype=float), payload, links, fit_info)
    return CalibrationResult(cal, level, tuple(friction), before, after, validation,
                             fit_info["samples"], notes)
