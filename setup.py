"""ament_python packaging of sensorless_impedance (colcon, pip and setup_venv.sh all use it)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "sensorless_impedance"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml") + glob("config/*.xml"))),
        (f"share/{PACKAGE}/config/scenarios", sorted(glob("config/scenarios/*.yaml"))),
        (f"share/{PACKAGE}/config/studies", sorted(glob("config/studies/*.yaml"))),
        (f"share/{PACKAGE}/config/viz", sorted(glob("config/viz/*.rviz")
                                               + glob("config/viz/*.json"))),
    ],
    maintainer="Sensorlessimpedance maintainers",
    maintainer_email="maintainers@users.noreply.sensorlessimpedance.example",
    description="Sensorless Cartesian impedance control of a position-controlled Franka Panda.",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            f"sensorless-impedance = {PACKAGE}.cli:main",
            f"panda_sim = {PACKAGE}.nodes.launcher:panda_sim",
            f"ekf_observer = {PACKAGE}.nodes.launcher:ekf_observer",
            f"impedance_controller = {PACKAGE}.nodes.launcher:impedance_controller",
            f"recorder = {PACKAGE}.nodes.launcher:recorder",
            f"bringup = {PACKAGE}.nodes.launcher:bringup",
            f"visualizer = {PACKAGE}.nodes.launcher:visualizer",
            f"franka_standin = {PACKAGE}.nodes.launcher:franka_standin",
        ],
    },
)
