"""The per-sample pipeline of an external-torque observer, the same in the runner, the replay of
a bag and the observer node.

Per joint-state sample:

1. the joint-state gate (:class:`.safety.JointStateGate`, optional: the node feeds it decoded
   names and arrays; the runner and the replay feed arrays already in URDF order): a refused
   sample is counted and changes nothing;
2. the observer (:class:`.observers.Observer`) steps with the measurement and its input (the
   controller's reference of the previous sample or the joint state's effort, as the observer
   says); at the first sample it starts, and at the first sample after a gap it restarts at the
   measurement keeping tau_ext (no prediction over the gap as one step);
3. the health monitor (:class:`.safety.EkfHealth`, for the observers with a Kalman filter)
   recovers a diverged filter or a bad covariance in place;
4. the wrench ``h = J^-T tau_ext`` (:func:`.controller.wrench_from_joint_torques`) at the TCP in
   the base frame [N, Nm].

Faults (refused samples, recoveries, restarts) are counted here (:attr:`ObserverPipeline.faults`,
a :class:`.faults.FaultCounter`), never logged: a caller reports them at its own pace.
``tau_ext`` is the torque the environment applies to the joints (:mod:`.conventions`).
"""

from __future__ import annotations

import numpy as np

from . import kernels
from .controller import wrench_from_joint_torques, wrenches_from_joint_torques
from .faults import FaultCounter
from .observers import REFERENCE, Observer
from .robot_model import RobotModel
from .safety import EkfHealth, JointStateGate

#: Fault kind of a restart after a gap (the gate counts the gap itself as 'gap').
RESTART = "restart"
RESTART_REASON = ("joint states resume after a gap: observer restarted at the measurement, "
                  "tau_ext kept")


def _rows(a: np.ndarray) -> np.ndarray:
    """``a`` as C-contiguous float64 rows (the compiled replay's layout; a copy only if it is
    not)."""
    return np.ascontiguousarray(a, dtype=np.float64)


class Estimate:
    """What one sample gives (the pipeline's own buffers, overwritten by the next sample).

    Attributes:
        stamp_ns: the joint state's stamp [ns] (None when the caller gave none).
        tau_ext: the estimate (7,) [Nm].
        wrench: ``J^-T tau_ext`` (6,) [N, Nm], base frame, at the TCP.
        diagnostics: the observer's diagnostics of this step (:meth:`.observers.Observer.
            diagnostics`) when this sample is one to publish them (see ``diagnostics_period``),
            else None.
        health: the reason of a recovery of the filter at this sample, else None.
        restarted: whether the observer restarted at this sample after a gap.
    """

    __slots__ = ("stamp_ns", "tau_ext", "wrench", "diagnostics", "health", "restarted")

    def __init__(self):
        self.stamp_ns: int | None = None
        self.tau_ext = np.zeros(7)
        self.wrench = np.zeros(6)
        self.diagnostics: np.ndarray | None = None
        self.health: str | None = None
        self.restarted = False


class ObserverPipeline:
    """Gate -> observer -> health monitor -> restart after a gap -> wrench, one call a sample.

    Args:
        observer: the observer (:func:`.observers.make_observer`).
        kinematics: the model whose Jacobian gives the wrench (default the observer's).
        gate: the joint-state gate of :meth:`admit` and :meth:`admit_message` (None: the caller
            checks its samples).
        health: the filter's health monitor (default :class:`.safety.EkfHealth` with its
            defaults); none for an observer without a Kalman filter.
        diagnostics_period: give the observer's diagnostics with the first step's estimate and
            then every ``diagnostics_period``-th [samples]; 0 for never.

    Attributes:
        faults: FaultCounter, kind -> count and last reason: the gate's refusals (its kinds,
            e.g. 'gap', 'finite'), the health monitor's recoveries ('divergence', 'repair',
            'reset'), 'restart', and whatever a caller adds with ``faults.count``
            (e.g. 'reference').
        samples: samples processed.
        estimate: the :class:`Estimate` of the last sample.
    """

    def __init__(self, observer: Observer, *, kinematics: RobotModel | None = None,
                 gate: JointStateGate | None = None, health: EkfHealth | None = None,
                 diagnostics_period: int = 0):
        self.observer = observer
        self.kinematics = observer.model if kinematics is None else kinematics
        self.gate = gate
        self.health = None if observer.filter is None else \
            (EkfHealth() if health is None else health)
        self.faults = FaultCounter()
        self.samples = 0
        self.estimate = Estimate()
        self._takes_reference = observer.input == REFERENCE
        has_diagnostics = observer.diagnostics().size > 0
        self._diag_period = int(diagnostics_period) if has_diagnostics else 0
        self._diag_countdown = 1  # steps until the next diagnostics

    # --- the gate ---------------------------------------------------------------------------
    def admit(self, names, position, velocity, effort, stamp_ns: int):
        """A joint state through the gate: the sample ``(stamp_ns, q, qd, effort, after_gap)``
        for :meth:`process` (arrays (7,) in URDF order), or None (refused and counted)."""
        return self._admitted(self.gate.check(names, position, velocity, effort, stamp_ns))

    def admit_message(self, decoder, data: bytes):
        """:meth:`admit` of a serialized JointState (CDR bytes) decoded by ``decoder``."""
        return self._admitted(self.gate.check_message(decoder, data))

    def _admitted(self, checked):
        gate = self.gate
        if checked is None:
            self.faults.count(gate.last_kind, gate.last_reason)
            return None
        return (gate.last_stamp_ns, *checked, gate.after_gap)

    # --- one sample -------------------------------------------------------------------------
    def process(self, sample, reference: np.ndarray | None = None) -> Estimate:
        """:meth:`step` of a sample :meth:`admit` gave."""
        stamp_ns, q, qd, effort, after_gap = sample
        return self.step(q, qd, effort, reference, after_gap=after_gap, stamp_ns=stamp_ns)

    def step(self, q: np.ndarray, qd: np.ndarray, effort: np.ndarray | None,
             reference: np.ndarray | None = None, *, after_gap: bool = False,
             stamp_ns: int | None = None, jacobian: np.ndarray | None = None) -> Estimate:
        """One sample of a valid measurement.

        Args:
            q: joint positions (7,) [rad]; qd: velocities (7,) [rad/s].
            effort: torque applied over the last period (7,) [Nm] (the input of the observers
                that take the applied torque; may be None for the others).
            reference: the controller's reference of the previous sample (21,) (the input of the
                paper's EKF; None at its first sample: it starts with int q = dt q).
            after_gap: the sample is the first after a gap: the observer restarts at it.
            stamp_ns: the sample's stamp [ns], passed on in the estimate.
            jacobian: J(q) (6, 7) if the caller has it (else the kinematics model's).
        """
        obs, est = self.observer, self.estimate
        u = reference if self._takes_reference else effort
        est.restarted = after_gap
        if after_gap or not obs.initialized:
            if after_gap:
                self.faults.count(RESTART, RESTART_REASON)
            tau = obs.reset(qd, q, u)
        else:
            tau = obs.step(qd, q, u)
        est.health = None
        if self.health is not None:
            reason = self.health.check(obs.filter, qd, q)
            if reason is not None:
                self.faults.count(self.health.kind, reason)
                est.health = reason
                tau = obs.current(q, qd)
        J = self.kinematics.jacobian(q) if jacobian is None else jacobian
        wrench_from_joint_torques(J, tau, out=est.wrench)
        est.tau_ext = tau
        est.stamp_ns = stamp_ns
        est.diagnostics = None
        if self._diag_period:
            self._diag_countdown -= 1
            if self._diag_countdown == 0:  # the first step's, then every period-th
                self._diag_countdown = self._diag_period
                est.diagnostics = obs.diagnostics()
        self.samples += 1
        return est

    # --- a whole recording ------------------------------------------------------------------
    def run(self, q: np.ndarray, qd: np.ndarray, effort: np.ndarray | None,
            reference: np.ndarray | None = None, *, wrench: bool = True
            ) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`step` over a recording of valid, gap-free samples, the loop in one place (the
        replay of a bag and the tuner call it). The observer's estimates are those of
        :meth:`step` one sample at a time, bit for bit: an EKF with a compiled run
        (:meth:`.observers.Observer.replay`) runs every sample in one call and comes back here
        only at a recovery of its health monitor. The wrenches follow the loop, the Jacobians
        of every sample in one call (:meth:`.robot_model.RobotModel.jacobians`) and the
        wrenches in another: :meth:`step`'s to rounding.

        Args:
            q, qd: (N, 7) [rad], [rad/s]; effort: (N, 7) [Nm] or None (as in :meth:`step`).
            reference: (N, 21) the controller's reference logged WITH each sample; sample k
                takes row k - 1 (the reference of the previous sample), sample 0 none.
            wrench: also compute the wrench of each sample (False: only tau_ext).

        Returns:
            tau_ext (N, 7) [Nm] and the wrench (N, 6) [N, Nm] (None without ``wrench``).
        """
        n = len(q)
        tau = np.empty((n, 7))
        obs, health, faults = self.observer, self.health, self.faults
        q, qd = _rows(q), _rows(qd)
        rows = reference if self._takes_reference else effort
        # The input sample k takes: the reference of sample k - 1 (sample 0 none), the effort
        # of sample k.
        if rows is None:
            inputs = None
        elif self._takes_reference:
            inputs = _rows(np.concatenate((rows[:1], rows[:n - 1]))) if n else _rows(rows[:0])
        else:
            inputs = _rows(rows[:n])
        replay = health is not None and inputs is not None
        k = 0
        while k < n:
            qk, qdk = q[k], qd[k]
            if replay and obs.initialized and (k or not self._takes_reference):
                # The compiled run of the samples from k on; back here at a recovery.
                stopped = obs.replay(qd, q, inputs, k, n, health, tau)
                if stopped is None:
                    replay = False
                else:
                    k, code = stopped
                    if k == n:
                        break
                    qk, qdk = q[k], qd[k]
                    if code != kernels.DYNAMICS_REFUSED:
                        reason = health.recover(obs.filter, code, qdk, qk)
                        faults.count(health.kind, reason)
                        tau[k] = obs.current(qk, qdk)
                        k += 1
                        continue
            u = None if inputs is None or (self._takes_reference and k == 0) else inputs[k]
            te = obs.step(qdk, qk, u) if obs.initialized else obs.reset(qdk, qk, u)
            if health is not None:
                reason = health.check(obs.filter, qdk, qk)
                if reason is not None:
                    faults.count(health.kind, reason)
                    te = obs.current(qk, qdk)
            tau[k] = te
            k += 1
        Js = self.kinematics.jacobians(q) if wrench else None
        out = None if Js is None else wrenches_from_joint_torques(Js, tau)
        self.samples += n
        if n:
            est = self.estimate
            est.tau_ext, est.restarted, est.health, est.diagnostics = tau[-1], False, None, None
            if out is not None:
                est.wrench[:] = out[-1]
        return tau, out
