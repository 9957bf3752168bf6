"""The spine of slamkit: the shared vocabulary, log sources, and (as they land) odometry, runner and outputs."""
