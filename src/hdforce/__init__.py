"""hdforce: torque-sensorless force/position decentralized control of a constrained
reconfigurable manipulator with harmonic drive transmission (Zhou, Dong, Li), as a ROS 2 Jazzy
node graph.

The core (this package, outside :mod:`hdforce.nodes`) is plain numpy/cvxpy: it imports neither
rclpy nor mujoco. The ROS 2 adapters live in :mod:`hdforce.nodes`; the MuJoCo simulator and its
bridge node in the separate package :mod:`hdforce_sim`.
"""

__version__ = "0.1.0"
