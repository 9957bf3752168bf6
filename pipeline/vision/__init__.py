"""Camera geometry shared by the visual odometry and the keypoint extractors: keypoints with depth,
their matching, and the motion between frames."""
