"""The robot side: a real Turtlebot over ROS 2 topics on Zenoh (`sguide actor --robot ros2`)
and the simulated one behind the same topics (`sguide robot-sim`)."""
