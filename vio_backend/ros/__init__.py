"""The ROS 2 shell around the estimator.

Only ``node`` (``vio_node``) and ``bag_player`` (``vio_bag_player``) import rclpy; the rest
is plain Python, tested where ROS is absent: ``logic`` (what the node publishes and reports),
``parameters`` (declarations, validation, queue depth), ``rclpy_types`` (message classes by
type name), ``convert`` (rosbags messages into rclpy classes), ``playback`` (player timing).
"""
