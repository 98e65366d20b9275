"""Dataset converters to rosbag2, the synthetic route generator, bag replay and the demo."""
