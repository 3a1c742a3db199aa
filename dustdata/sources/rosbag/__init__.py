"""ROS 1/2 bags as Frames: topic planning, poses from odometry or tf, point clouds and Ouster packets."""
