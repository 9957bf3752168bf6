"""The simulator: synthetic worlds and sensors written as ROS 2 MCAP logs with exact ground truth."""
