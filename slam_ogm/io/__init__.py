"""Files in and out: atomic writes and locks, reading user files, CARMEN logs (carmen/), ROS bags (ros/), trajectories. Above core only."""
