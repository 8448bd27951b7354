"""Interaction with an environment: the contact force a scenario commands and achieves, and the
observers' errors during the contact.

A contact scenario (e.g. ``table_contact``) has a plant ``surface`` (a stiff table) and
``equilibrium_moves`` that put the TCP's impedance equilibrium below the table top. With the
impedance stiffness ``K_z`` the law asks for the force ``K_z p`` on the table, ``p`` the
COMMANDED penetration: how far the equilibrium TCP height lies below the TCP height at which the
fingertips touch the table (table top + the TCP's height above the fingertips at the start).
The ground truth wrench (table on the robot, base frame) has ``fz > 0`` (up) in contact.
"""

from __future__ import annotations

import math

import numpy as np

from ..core.conventions import JOINT_NAMES, Topics
from ..core.series import JointStateSeries, WrenchSeries
from .report import stiffness_from_metadata

#: Truth |f_z| above which a sample counts as in contact [N].
CONTACT_THRESHOLD_N = 1.0
#: The force is averaged over the last SETTLED_S seconds of the hold [s].
SETTLED_S = 3.0


def _aligned(truth_stamp: np.ndarray, stamp: np.ndarray, values: np.ndarray) -> np.ndarray:
    index = {int(t): i for i, t in enumerate(stamp)}
    rows = [index.get(int(t)) for t in truth_stamp]
    out = np.full((len(truth_stamp), values.shape[1]), np.nan)
    ok = np.array([r is not None for r in rows])
    if ok.any():
        out[ok] = values[np.array([r for r in rows if r is not None])]
    return out


def interaction_metrics(bag, scenario, *, tip_below_tcp: float | None = None) -> dict:
    """Contact force achieved vs commanded and the estimates' errors during contact.

    Args:
        bag: a :class:`.core.series.Bag` or a path.
        scenario: the :class:`.core.operator.Scenario` of the run (surface and moves).
        tip_below_tcp: TCP height above the lowest fingertip point at the initial pose [m];
            computed with the plant when None.

    Returns:
        ``{"table_height", "tcp_at_touch_z", "equilibrium_z", "commanded_penetration_mm",
        "stiffness_z", "expected_force_n" (K_z p), "achieved_force_n" (mean truth fz, settled),
        "achieved_force_std_n", "force_ratio", "spring_force_n" (K_z (z_tcp - z_eq), settled),
        "settled_window", "contact_s", "observers": {prefix: {"fz_error_mean_n" (settled),
        "wrench_rmse" (contact) {axis}, "tau_rmse" (contact) {joint}}}}``.
    """
    from ..formats.bag import read_bag

    if isinstance(bag, (str, bytes)) or hasattr(bag, "__fspath__"):
        bag = read_bag(bag)
    if scenario.surface is None or scenario.equilibrium_moves is None:
        raise ValueError(f"scenario {scenario.name!r} has no surface and equilibrium moves: not a "
                         f"contact scenario")
    truth_w = bag.topics.get(Topics.TRUTH_WRENCH)
    truth_t = bag.topics.get(Topics.TRUTH_TORQUES)
    js = bag.topics.get(Topics.JOINT_STATES)
    if not isinstance(truth_w, WrenchSeries) or not isinstance(js, JointStateSeries):
        raise ValueError("interaction metrics need the ground-truth wrench and the joint states")
    stiffness, _ = stiffness_from_metadata(bag.metadata)
    k_z = float(stiffness[2])
    q0 = np.asarray(scenario.initial_configuration, dtype=float)
    from ..core.robot_model import RobotModel

    model = RobotModel()
    tcp0 = model.forward_kinematics(q0)[0]
    if tip_below_tcp is None:
        from ..core.params import make_config
        from ..core.plant import PandaPlant

        plant = PandaPlant(make_config("plant"))
        plant.reset(q0)
        tip_below_tcp = float(plant.tcp_pose()[0][2] - plant.lowest_point_z())
    table = float(scenario.surface["height"])
    touch_z = table + tip_below_tcp
    moves = scenario.equilibrium_moves.moves
    hold_start = moves[0].start + moves[0].duration
    hold_end = moves[1].start if len(moves) > 1 else scenario.duration
    eq_z = float(tcp0[2] + moves[0].translation[2])
    penetration = touch_z - eq_z
    t = (truth_w.stamp_ns - truth_w.stamp_ns[0]) * 1e-9
    settled = (t >= max(hold_start, hold_end - SETTLED_S)) & (t <= hold_end)
    contact = np.abs(truth_w.force[:, 2]) > CONTACT_THRESHOLD_N
    fz = truth_w.force[:, 2]
    # TCP height from the measured joint states over the settled window.
    names = list(js.names)
    q = np.asarray(js.position)[:, [names.index(n) for n in JOINT_NAMES]]
    tj = (js.stamp_ns - truth_w.stamp_ns[0]) * 1e-9
    sel = np.flatnonzero((tj >= max(hold_start, hold_end - SETTLED_S)) & (tj <= hold_end))
    z_tcp = np.array([model.forward_kinematics(q[i])[0][2] for i in sel[::10]])
    out = {
        "table_height": table,
        "tcp_at_touch_z": touch_z,
        "equilibrium_z": eq_z,
        "commanded_penetration_mm": 1e3 * penetration,
        "stiffness_z": k_z,
        "expected_force_n": k_z * penetration,
        "achieved_force_n": float(np.mean(fz[settled])) if settled.any() else math.nan,
        "achieved_force_std_n": float(np.std(fz[settled])) if settled.any() else math.nan,
        "spring_force_n": float(k_z * (np.mean(z_tcp) - eq_z)) if z_tcp.size else math.nan,
        "tcp_z_settled": float(np.mean(z_tcp)) if z_tcp.size else math.nan,
        "settled_window": [float(max(hold_start, hold_end - SETTLED_S)), float(hold_end)],
        "contact_s": float(np.sum(contact) * np.median(np.diff(t))) if t.size > 1 else 0.0,
        "observers": {},
    }
    out["force_ratio"] = (out["achieved_force_n"] / out["expected_force_n"]
                          if out["expected_force_n"] else math.nan)
    for topic, series in bag.topics.items():
        if not (topic.endswith("/external_wrench_in_base_frame") and topic != Topics.TRUTH_WRENCH
                and isinstance(series, WrenchSeries)):
            continue
        prefix = topic.split("/")[1]
        est = _aligned(truth_w.stamp_ns, series.stamp_ns, series.wrench)
        err = est - truth_w.wrench
        entry = {
            "fz_error_mean_n": float(np.nanmean(err[settled, 2])) if settled.any() else math.nan,
            "wrench_rmse": {a: float(np.sqrt(np.nanmean(err[contact, i] ** 2))) if contact.any()
                            else math.nan
                            for i, a in enumerate(("fx", "fy", "fz", "tx", "ty", "tz"))},
        }
        tau_topic = Topics.estimate_torques(prefix)
        if isinstance(truth_t, JointStateSeries) and tau_topic in bag.topics:
            est_t = bag.topics[tau_topic]
            idx_t = [list(truth_t.names).index(n) for n in JOINT_NAMES]
            idx_e = [list(est_t.names).index(n) for n in JOINT_NAMES]
            et = _aligned(truth_t.stamp_ns, est_t.stamp_ns, np.asarray(est_t.effort)[:, idx_e])
            tt = np.asarray(truth_t.effort)[:, idx_t]
            c = (np.abs(_aligned(truth_t.stamp_ns, truth_w.stamp_ns, truth_w.force)[:, 2])
                 > CONTACT_THRESHOLD_N)
            if c.any():
                rm = np.sqrt(np.nanmean((et[c] - tt[c]) ** 2, axis=0))
                entry["tau_rmse"] = dict(zip(JOINT_NAMES, (float(v) for v in rm), strict=True))
                entry["tau_rmse_mean"] = float(np.mean(rm))
        out["observers"][prefix] = entry
    return out


def format_interaction(m: dict) -> str:
    lines = [
        f"interaction: table top {m['table_height']:.4f} m, "
        f"TCP at touch {m['tcp_at_touch_z']:.4f} m, "
        f"equilibrium {m['equilibrium_z']:.4f} m -> commanded penetration "
        f"{m['commanded_penetration_mm']:.1f} mm",
        f"  contact force: expected K_z p = {m['stiffness_z']:g} N/m x "
        f"{m['commanded_penetration_mm'] / 1e3:.4f} m = {m['expected_force_n']:.2f} N; achieved "
        f"(truth fz, {m['settled_window'][0]:.1f}-{m['settled_window'][1]:.1f} s) "
        f"{m['achieved_force_n']:.2f} +- {m['achieved_force_std_n']:.2f} N (ratio "
        f"{m['force_ratio']:.3f}); impedance spring K_z (z_tcp - z_eq) = "
        f"{m['spring_force_n']:.2f} N",
        f"  {'observer':<34}{'fz bias [N]':>12}{'fz RMSE [N]':>12}{'fx,fy RMSE [N]':>16}"
        f"{'tau RMSE [Nm]':>15}   (during {m['contact_s']:.1f} s of contact)",
    ]
    for prefix, o in m["observers"].items():
        w = o["wrench_rmse"]
        lines.append(f"  {prefix:<34}{o['fz_error_mean_n']:>12.3f}{w['fz']:>12.3f}"
                     f"{w['fx']:>8.3f},{w['fy']:>7.3f}{o.get('tau_rmse_mean', math.nan):>15.4f}")
    return "\n".join(lines)
