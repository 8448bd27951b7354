"""The ROS 2 graph: thin rclpy nodes over :mod:`sensorless_impedance.core`.

Each module is one node with its own ``main()``, run by an entry point of :mod:`.launcher` (the
console scripts and ``ros2 run`` executables):
:mod:`.panda_sim`, :mod:`.ekf_observer`, :mod:`.impedance_controller`, :mod:`.recorder`, and
:mod:`.bringup` for all of them in one process. Topic names are in
:class:`sensorless_impedance.core.conventions.Topics`, QoS profiles in :mod:`.qos`, parameter
declaration and validation in :mod:`.parameters`.
"""
