"""Maps built from the scans and the final poses: a point-cloud map, an occupancy grid, the results MCAP."""
