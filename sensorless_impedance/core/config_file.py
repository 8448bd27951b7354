"""The deployment file ``config/panda.yaml``: every node's parameters in ROS 2 params format.

    impedance_controller:
      ros__parameters:
        stiffness: [...]

The same file is loaded by ``ros2 run ... --ros-args --params-file`` and by the ROS-free
runner. Sections map to the core's parameter groups (:data:`NODE_GROUPS`); keys that only a
node uses (topic names, modes) are listed in :data:`NODE_ONLY_PARAMS` and ignored here.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import yaml

from .params import SPECS, ParamSpec, validate

#: Node name -> core parameter group.
NODE_GROUPS: dict[str, str] = {
    "impedance_controller": "controller",
    "ekf_observer": "ekf",
    "momentum_observer": "momentum",
    "panda_sim": "plant",
}

#: Parameters that exist only on a node (declared there), not in the core groups.
NODE_ONLY_PARAMS: dict[str, tuple[ParamSpec, ...]] = {
    "impedance_controller": (),
    "ekf_observer": (),
    "momentum_observer": (),
    "panda_sim": (),
}


def _format_value(v: Any) -> str:
    if isinstance(v, tuple):
        return "[" + ", ".join(_format_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isnan(v):
            return ".nan"
        r = repr(v)
        if "e" in r and "." not in r.split("e")[0]:
            # YAML 1.1 (PyYAML, ROS) reads 6e-05 as a string; 6.0e-05 is a float.
            m, e = r.split("e")
            r = f"{m}.0e{e}"
        return r
    if isinstance(v, str):
        return f'"{v}"'
    return str(v)


def params_file_text() -> str:
    """The text of config/panda.yaml generated from the specs' defaults (with descriptions)."""
    lines = [
        "# Parameters of every node of sensorless_impedance, in ROS 2 params-file format:",
        "#   ros2 run sensorless_impedance NODE --ros-args --params-file config/panda.yaml",
        "# The values equal the code's defaults (sensorless_impedance/core/params.py; a test checks",
        "# it). Regenerate with: sensorless-impedance params-file > config/panda.yaml",
        "",
    ]
    for node, group in NODE_GROUPS.items():
        lines.append(f"{node}:")
        lines.append("  ros__parameters:")
        for spec in SPECS[group] + NODE_ONLY_PARAMS[node]:
            ro = " (read-only)" if spec.read_only else ""
            lines.append(f"    # {spec.description}{ro}")
            lines.append(f"    {spec.name}: {_format_value(spec.default)}")
        lines.append("")
    return "\n".join(lines)


def load_params_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """Validated values per core group ({'controller': {...}, ...}) from a params file.

    Missing sections or keys keep the defaults. Raises FileNotFoundError naming a missing
    file and ValueError naming the file, line, node and parameter of any problem.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"parameter file {path} does not exist")
    text = path.read_text()
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        raise ValueError(f"{where}: not valid YAML: {getattr(e, 'problem', e)}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of node names, got {type(data).__name__}")
    out: dict[str, dict[str, Any]] = {}
    for node, section in data.items():
        if node not in NODE_GROUPS:
            raise ValueError(f"{path}: unknown node {node!r} (known: {sorted(NODE_GROUPS)})")
        if not isinstance(section, dict) or not isinstance(section.get("ros__parameters"), dict):
            raise ValueError(f"{path}: {node}: expected a 'ros__parameters' mapping")
        values = dict(section["ros__parameters"])
        for extra in NODE_ONLY_PARAMS[node]:
            values.pop(extra.name, None)
        group = NODE_GROUPS[node]
        validate(SPECS[group], values, where=f"{path}: {node}")
        out[group] = values
    return out
