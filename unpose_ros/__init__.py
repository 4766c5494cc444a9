"""UnPose-ROS nodes: thin rclpy adapters over unpose_core."""
