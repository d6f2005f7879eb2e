"""Map outputs: map_server files and the NPZ (files), what made a map (record), maps as a ROS bag (bag)."""
