"""Pure Python + numpy logic: no rclpy, no torch. Unit-tested on its own."""
