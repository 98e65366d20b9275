"""Dataset converters to rosbag2, the synthetic route generator, bag replay, the sample bags and their ground truth."""
