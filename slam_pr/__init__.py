"""slam-pr: loop closure for LiDAR SLAM in orchards, polytunnels and greenhouses.

Layers, bottom up: ``slam_pr.io`` (bags, PointCloud2, trajectories, GNSS, scan folders),
``slam_pr.sim`` (synthetic horticultural worlds with a simulated LiDAR), and the mapping
pipeline on top. Place recognition lives in the separate package ``pr_model``.
"""

__version__ = "0.1.0"
