"""File formats: data set readers, rosbag writing and reading, the synthetic data set."""
