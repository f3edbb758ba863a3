"""Reading and writing LiDAR data. Submodules are imported explicitly, so that
``import slam_pr.io`` stays cheap:

- :mod:`slam_pr.io.pointcloud2`: ``sensor_msgs/PointCloud2`` <-> :class:`slam_pr.scan.Scan`.
- :mod:`slam_pr.io.bag`: ``open_bag`` / ``BagReader`` / ``bag_info`` over rosbags' ``AnyReader``.
- :mod:`slam_pr.io.salvage`: record-by-record reading of truncated ROS 1 and MCAP bags.
- :mod:`slam_pr.io.bag_writer`: ``BagWriter``, atomic output in ``ros1``, ``ros2`` or ``mcap`` format.
- :mod:`slam_pr.io.reference`: reference poses (Odometry, TF) and NavSatFix records from a bag.
- :mod:`slam_pr.io.tum`: TUM trajectories with nanosecond stamps.
- :mod:`slam_pr.io.gnss`: WGS84 <-> local ENU (pymap3d).
- :mod:`slam_pr.io.scan_folder`: folders of ``.bin`` / ``.ply`` / ``.pcd`` scans.
"""
