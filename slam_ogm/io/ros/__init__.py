"""ROS bags through the pure-Python rosbags library: shared message helpers, the scan reader, the scan writer."""
