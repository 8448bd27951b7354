"""Where the package's configuration files are: source checkout, pip install or colcon install.

The folder ``config/`` holds ``panda.yaml`` (the deployment's parameters) and ``scenarios/*.yaml``
(the scripted operator's scenarios). It is looked for, in this order:

1. the folder named by the environment variable ``SENSORLESS_IMPEDANCE_CONFIG``;
2. ``config/`` of the source checkout this module lies in (also an editable pip install or a colcon
   ``--symlink-install``);
3. ``<sys.prefix>/share/sensorless_impedance/config`` (a non-editable pip install into a venv);
4. the package's share directory from ``ament_index_python`` (a colcon or apt install, with the
   workspace sourced). ROS is imported only here, and only if installed: the core needs no ROS.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

PACKAGE = "sensorless_impedance"
#: Environment variable naming a config folder that overrides every other place.
CONFIG_ENV = "SENSORLESS_IMPEDANCE_CONFIG"
SCENARIO_SUFFIXES = (".yaml", ".yml")


def _looks_like_config(folder: Path) -> bool:
    return (folder / "panda.yaml").is_file() or (folder / "scenarios").is_dir()


def _ament_config_dir() -> Path | None:
    try:
        from ament_index_python.packages import get_package_share_directory
    except ImportError:
        return None
    try:
        share = Path(get_package_share_directory(PACKAGE))
    except (LookupError, ValueError):  # PackageNotFoundError is a KeyError
        return None
    return share / "config"


def config_dir() -> Path:
    """The package's config folder (see the module docstring for the search order).

    Raises:
        FileNotFoundError: ``SENSORLESS_IMPEDANCE_CONFIG`` names no folder, or no config folder is
            found anywhere.
    """
    override = os.environ.get(CONFIG_ENV)
    if override:
        folder = Path(override).expanduser()
        if not folder.is_dir():
            raise FileNotFoundError(f"{CONFIG_ENV}={override!r} is not a folder")
        return folder

    tried = []
    source = Path(__file__).resolve().parents[2] / "config"
    if _looks_like_config(source):
        return source
    tried.append(str(source))

    installed = Path(sys.prefix) / "share" / PACKAGE / "config"
    if installed.is_dir():
        return installed
    tried.append(str(installed))

    ament = _ament_config_dir()
    if ament is not None and ament.is_dir():
        return ament
    tried.append(f"ament index share of {PACKAGE}" if ament is None else str(ament))

    raise FileNotFoundError(
        f"no config folder of {PACKAGE} found (tried {', '.join(tried)}); "
        f"set {CONFIG_ENV} to the folder holding panda.yaml and scenarios/"
    )


def default_params_file() -> Path | None:
    """``panda.yaml`` of :func:`config_dir` (the deployment's parameters), or None when no config
    folder or no such file is found."""
    try:
        path = config_dir() / "panda.yaml"
    except FileNotFoundError:
        return None
    return path if path.is_file() else None


def available_scenarios() -> list[str]:
    """Names of the scenarios in ``config_dir()/scenarios``, sorted."""
    folder = config_dir() / "scenarios"
    if not folder.is_dir():
        return []
    return sorted(p.stem for p in folder.iterdir() if p.suffix in SCENARIO_SUFFIXES and p.is_file())


def scenario_path(name_or_file: str | os.PathLike) -> Path:
    """Path of a scenario file, given as a path to a YAML file or as a name.

    Args:
        name_or_file: a path (a ``PathLike``, or a string that contains a path separator or ends in
            ``.yaml``/``.yml``) to an existing file; otherwise the name of a scenario in
            ``config_dir()/scenarios/NAME.yaml``, e.g. ``"paper"``.

    Raises:
        FileNotFoundError: a path was given and no such file exists.
        ValueError: a name was given that no scenario has (the message lists the available ones).
    """
    text = os.fspath(name_or_file)
    is_path = (
        not isinstance(name_or_file, str)
        or os.sep in text
        or (os.altsep is not None and os.altsep in text)
        or text.endswith(SCENARIO_SUFFIXES)
    )
    if is_path:
        path = Path(text).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"scenario file {text!r} not found")
        return path
    if not text:
        raise ValueError("empty scenario name")
    for suffix in SCENARIO_SUFFIXES:
        path = config_dir() / "scenarios" / f"{text}{suffix}"
        if path.is_file():
            return path
    available = available_scenarios()
    raise ValueError(
        f"unknown scenario {text!r}; available: {', '.join(available) if available else '(none)'} "
        f"(in {config_dir() / 'scenarios'}), or give a path to a .yaml file"
    )
