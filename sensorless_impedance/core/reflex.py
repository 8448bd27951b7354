"""The exception that stops a ROS-free run where panda_sim would raise a reflex (no ROS, no
simulation imports: the CLI and the analysis catch it without loading either)."""

from __future__ import annotations


class Reflex(RuntimeError):
    """A ROS-free run stopped by a fault of the plant's state (:func:`.safety.plant_fault`) or
    of the controller's command (:func:`.safety.command_fault`), where panda_sim would raise its
    reflex.

    ``str(reflex)`` is ``"<reason> at t = <t> s (sample <k>)"``, the reason worded as panda_sim's.

    Attributes:
        reason: what tripped, e.g. ``"joint_velocity_violation: joint 7 at 3.2803 rad/s
            (limit 2.61 rad/s)"``.
        sample: index k of the state (or of the command) that tripped it.
        t: its time k dt [s].
        log: the run's samples before it (a :class:`.runner.RunLog`), set by the runner; None
            when rebuilt from a record.
    """

    def __init__(self, reason: str, sample: int, t: float, log=None):
        super().__init__(f"{reason} at t = {t:.3f} s (sample {sample})")
        self.reason, self.sample, self.t, self.log = reason, int(sample), float(t), log

    def record(self) -> dict[str, str]:
        """Its fields as strings (the bag's MCAP metadata record :data:`..formats.bag.REFLEX_RECORD`
        holds string keys and values)."""
        return {"reason": self.reason, "sample": str(self.sample), "t": repr(self.t)}

    @classmethod
    def from_record(cls, record) -> Reflex:
        return cls(record["reason"], int(record["sample"]), float(record["t"]))
