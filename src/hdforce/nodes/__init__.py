"""ROS 2 (rclpy) adapters of the hdforce core: thin nodes around the plain-math laws."""
