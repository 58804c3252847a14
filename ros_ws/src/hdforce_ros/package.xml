<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hdforce_ros</name>
  <version>0.1.0</version>
  <description>
    ROS 2 (Jazzy) entry points of hdforce: torque-sensorless force/position decentralized control
    of a constrained reconfigurable manipulator with harmonic drives. A thin ament_python package:
    its executables call the nodes of the hdforce Python project (joint module lifecycle node, MuJoCo
    simulation bridge, hdforce command), which must be installed in the same Python environment
    (pip install the hdforce project from the repository root; it is not a rosdep key).
  </description>
  <maintainer email="hdforce@example.com">hdforce developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- Python dependency: the hdforce project (packages hdforce and hdforce_sim, with numpy,
       scipy, cvxpy, clarabel, mujoco, rosbags, PyYAML from its pyproject.toml). It is not a
       rosdep key: install it with `pip install -e <repo root>` (or `pip install <repo root>`)
       into the Python that runs ROS 2. -->

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
