"""sensorless_impedance: sensorless Cartesian impedance control for a position-controlled arm.

The algorithms live in :mod:`sensorless_impedance.core` (numpy, Pinocchio, MuJoCo; no ROS);
the rclpy nodes are thin wrappers around it.
"""

__version__ = "0.1.0"
