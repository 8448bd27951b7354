"""``bringup``: panda_sim, impedance_controller, ekf_observer, momentum_observer and optionally the
commanded-torque EKF, the visualizer and the recorder in one process, on one executor: a
one-command start of the simulated graph.

    bringup --ros-args --params-file config/panda.yaml -p panda_sim:scenario:=push_hold
    bringup --record results/bag --ros-args --params-file config/panda.yaml

The nodes read their sections of the params file by name. In lockstep mode all but panda_sim
use the plant's /clock (``use_sim_time`` forced true); in realtime mode each node's
``use_sim_time`` is what its parameters say (e.g. ``-p impedance_controller:use_sim_time:=false``
for the wall clock, as on a robot). With ``exit_when_done`` on panda_sim the process ends (and the
bag is closed) when the run's duration is reached; otherwise on Ctrl-C or SIGTERM. At the stop
the controller stops commanding first (it leaves its active state), then the nodes are destroyed
in reverse order (the recorder closes its bag), then the context is shut down
(:func:`.runtime.run`).
"""

from __future__ import annotations

from rclpy.parameter import Parameter

from .ekf_observer import ObserverNode
from .impedance_controller import ImpedanceControllerNode
from .panda_sim import PandaSim
from .recorder import Recorder
from .runtime import parse_args, run
from .visualizer import Visualizer

NODES = ("panda_sim", "impedance_controller", "ekf_observer", "momentum_observer",
         "ekf_commanded_torque_observer", "visualizer", "recorder")


def sim_time() -> list[Parameter]:
    return [Parameter("use_sim_time", Parameter.Type.BOOL, True)]


def make_graph(*, momentum: bool = True, commanded_torque_ekf: bool = False,
               record: str | None = None, visualize: bool = False,
               overrides: dict[str, dict] | None = None, **kwargs) -> list:
    """The nodes of the simulated graph: [panda_sim, impedance_controller, ekf_observer,
    (momentum_observer), (ekf_commanded_torque_observer), (visualizer), (recorder)].

    Args:
        momentum: include the momentum observer.
        commanded_torque_ekf: include the commanded-torque EKF.
        record: bag directory of a recorder to include, or None.
        visualize: include the visualizer (/robot_description and the 3-D view's markers).
        overrides: node name -> {parameter: value}, over the command line's (for tests).
        kwargs: for every node (e.g. ``context``).
    """
    overrides = overrides or {}
    plant = PandaSim(parameter_overrides=[Parameter(k, value=v) for k, v in
                                          overrides.get("panda_sim", {}).items()], **kwargs)
    # Lockstep: every node follows the plant's /clock. Realtime: the plant runs on the wall
    # clock, and each node's use_sim_time is what its parameters say (the graph benchmark sets
    # it false: one 1 kHz /clock subscription less per node).
    lockstep = plant.mode == "lockstep"

    def params(name: str) -> list[Parameter]:
        given = [Parameter(k, value=v) for k, v in overrides.get(name, {}).items()]
        return (sim_time() if lockstep else []) + given

    nodes = [plant,
             ImpedanceControllerNode(parameter_overrides=params("impedance_controller"),
                                     **kwargs),
             ObserverNode("ekf_observer", parameter_overrides=params("ekf_observer"), **kwargs)]
    if momentum:
        nodes.append(ObserverNode("momentum_observer",
                                  parameter_overrides=params("momentum_observer"), **kwargs))
    if commanded_torque_ekf:
        name = "ekf_commanded_torque_observer"
        nodes.append(ObserverNode(name, parameter_overrides=params(name), **kwargs))
    if visualize:
        nodes.append(Visualizer(parameter_overrides=params("visualizer"), **kwargs))
    if record:
        nodes.append(Recorder(output=record, parameter_overrides=params("recorder"), **kwargs))
    if not plant.params.active.node["publish_clock"]:
        on_sim_time = [n.get_name() for n in nodes[1:] if n.get_parameter("use_sim_time").value]
        if on_sim_time:
            for node in reversed(nodes):
                node.destroy_node()
            raise ValueError(f"panda_sim: publish_clock is false but {', '.join(on_sim_time)} "
                             "run on use_sim_time and would get no time: set their "
                             "use_sim_time false (the wall clock) or publish_clock true")
    return nodes


def _arguments(parser) -> None:
    parser.add_argument("--record", metavar="DIR", default=None,
                        help="also run the recorder, writing the bag directory DIR")
    parser.add_argument("--no-momentum", action="store_true",
                        help="without the momentum observer")
    parser.add_argument("--commanded-torque-ekf", action="store_true",
                        help="also run the commanded-torque EKF")
    parser.add_argument("--visualize", action="store_true",
                        help="also run the visualizer (markers for RViz2 and Foxglove)")


def main(argv=None) -> int:
    args = parse_args("bringup", __doc__.split("\n\n")[0], argv, help_nodes=NODES,
                      add_arguments=_arguments)
    return run(lambda: make_graph(momentum=not args.no_momentum,
                                  commanded_torque_ekf=args.commanded_torque_ekf,
                                  record=args.record, visualize=args.visualize), argv)


if __name__ == "__main__":
    raise SystemExit(main())
