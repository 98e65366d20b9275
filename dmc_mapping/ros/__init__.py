"""rclpy glue: message <-> numpy conversions, QoS profiles, diagnostics helpers, the stamp join."""
