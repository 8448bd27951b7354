"""``sensorless-impedance stability``: the linearised loop's margin at a configuration or over a
seeded sample of the regular workspace (:mod:`.core.stability`), printed, as JSON and as a figure.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.conventions import Q_READY
from ..core.observers import OBSERVERS as REGISTRY
from ..core.stability import (
    MAX_LAG,
    OBSERVERS,
    REQUIRED_DELAY_MARGIN,
    WORKSPACE_LIMIT_MARGIN,
    WORKSPACE_SIGMA_MIN,
    LoopGains,
    LoopModel,
    WorkspaceSampler,
    limiting_gain,
)
from ..studies.experiment import build_settings


def loop_gains(params_file=None, observer: str = "ekf") -> LoopGains:
    """The gains of a params file (default config/panda.yaml) for the loop closed by ``observer``:
    the controller's and every observer's configuration group."""
    s = build_settings(params_file)
    return LoopGains(controller=s.controller, observer=observer,
                     **{e.group: getattr(s, e.group) for e in REGISTRY.values()})


def stability_report(q=None, sample: int | None = None, seed: int = 0, params_file=None,
                     observers=("ekf",), figure: str | Path | None = None,
                     progress: bool = False) -> dict:
    """The analysis at ``q`` (7,) [rad] (default the ready pose) or, with ``sample`` = N, at N
    configurations of the regular workspace drawn with ``seed``; one entry per observer that
    closes the loop. Each entry: the configurations' results, the worst (fewest samples of delay
    margin, then the largest root at the first unstable lag), the gains' sensitivities there,
    and whether every configuration has the required margin."""
    if sample is not None:
        if sample < 1:
            raise ValueError("--sample: expected a positive number of configurations, "
                             f"got {sample}")
        qs = WorkspaceSampler().sample(sample, seed=seed)
    else:
        q = np.array(Q_READY if q is None else q, dtype=float)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise ValueError(f"--q: expected 7 finite joint positions [rad], got {q.tolist()}")
        qs = q[None, :]
    report = {"required_delay_margin": REQUIRED_DELAY_MARGIN, "max_lag": MAX_LAG,
              "workspace": {"limit_margin_rad": WORKSPACE_LIMIT_MARGIN,
                            "sigma_min": WORKSPACE_SIGMA_MIN},
              "seed": seed if sample is not None else None, "observers": {}}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(qs) * len(observers), unit="q", desc="stability")
    for obs in observers:
        if obs not in OBSERVERS:
            raise ValueError(f"--observer: {obs!r} is not one of {list(OBSERVERS) + ['all']}")
        gains = loop_gains(params_file, obs)
        lm = LoopModel(gains)
        results = []
        for qi in qs:
            results.append(lm.analyse(qi))
            if bar is not None:
                bar.update(1)
        worst = max(results, key=lambda r: r.severity)
        sens = limiting_gain(worst, gains, lm.model)
        margins = np.array([r.delay_margin for r in results])
        report["observers"][obs] = {
            "configurations": [r.as_dict() for r in results],
            "all_have_margin": bool(np.all(margins >= REQUIRED_DELAY_MARGIN)),
            "delay_margin_counts": {str(int(m)): int(np.sum(margins == m))
                                    for m in np.unique(margins)},
            "worst": worst.as_dict(),
            "worst_text": worst.margin_text(),
            "limiting_gains": [[name, float(v)] for name, v in sens],
        }
    if bar is not None:
        bar.close()
    if figure is not None:
        report["figure"] = str(stability_figure(report, figure))
    return report


def format_stability(report: dict) -> str:
    lines = []
    n = None
    for obs, r in report["observers"].items():
        n = len(r["configurations"])
        counts = ", ".join(f"{m}: {c}" for m, c in sorted(r["delay_margin_counts"].items(),
                                                          key=lambda kv: int(kv[0])))
        w = r["worst"]
        lines.append(f"loop closed by {obs} ({n} configuration{'s' if n > 1 else ''}): delay "
                     f"margin [samples] -> count {{{counts}}}; required "
                     f"{report['required_delay_margin']}: "
                     f"{'met everywhere' if r['all_have_margin'] else 'NOT MET'}")
        lines.append(f"  worst at q = [{', '.join(f'{v:.3f}' for v in w['q'])}] "
                     f"(sigma_min {w['sigma_min']:.4f})")
        lines.append(f"  {r['worst_text']}")
        top = [f"{name} {v:+.3g}" for name, v in r["limiting_gains"][:3]]
        lines.append("  d ln|z| / d ln(gain) of that root: " + ", ".join(top))
    if "figure" in report:
        lines.append(f"wrote {report['figure']}")
    return "\n".join(lines)


def stability_figure(report: dict, path: str | Path) -> Path:
    """Delay margin and the root at the first unstable lag against the Jacobian's smallest
    singular value, one marker per configuration, per observer."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for obs, r in report["observers"].items():
        sig = np.array([c["sigma_min"] for c in r["configurations"]])
        margin = np.array([c["delay_margin"] for c in r["configurations"]])
        root = np.array([c["rho"][str(max(int(k) for k in c["rho"]))]
                         for c in r["configurations"]])
        jitter = 0.08 * (list(report["observers"]).index(obs) - 1)
        axes[0].scatter(sig, margin + jitter, s=12, label=obs)
        axes[1].scatter(sig, root, s=12, label=obs)
    for ax in axes:
        ax.axvline(report["workspace"]["sigma_min"], color="0.5", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_xlabel("smallest singular value of the TCP Jacobian [-]")
        ax.grid(alpha=0.3)
    axes[0].axhline(report["required_delay_margin"], color="r", lw=0.8, ls="--",
                    label="required")
    axes[0].set_ylabel("delay margin [samples of command lag]")
    axes[1].axhline(1.0, color="r", lw=0.8, ls="--")
    axes[1].set_ylabel("spectral radius at the first unstable lag [-]")
    axes[0].legend(fontsize=8)
    fig.suptitle("Linearised 1 kHz loop at rest (core/stability.py)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
