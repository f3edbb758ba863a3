"""Mapping: KISS-ICP odometry, sub-maps, segment-constrained place recognition, loop
verification and a GTSAM pose graph. One module per stage; :mod:`slam_pr.mapping.loop_closure`
ties them together."""
