"""Synthetic horticultural worlds with a simulated LiDAR: the demo, the test fixture and the
benchmark ground of slam-pr.

``simulate(config, out_dir)`` in ``slam_pr.sim.sequence`` writes a bag with ground truth; the
parts are: ``mesh`` (triangle soup with materials), ``terrain`` (rough ground), ``worlds``
(orchard, polytunnel, greenhouse and their headland objects), ``trajectory`` (serpentine laps
with U-turns), ``lidar`` (VLP-32, OS-16, OS-64 with motion during the sweep) and ``gnss``.
"""
