"""rclpy infrastructure shared by the nodes (QoS, parameters, diagnostics, process, threads)."""
