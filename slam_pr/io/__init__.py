"""Reading and writing LiDAR data: PointCloud2 decoding, ROS 1 / ROS 2 / MCAP bags, reference poses.

Submodules (imported explicitly, so that ``import slam_pr.io`` stays cheap):

- :mod:`slam_pr.io.pointcloud2`: ``sensor_msgs/PointCloud2`` <-> :class:`slam_pr.scan.Scan`.
- :mod:`slam_pr.io.bag`: ``open_bag`` / ``BagReader`` / ``bag_info`` over rosbags' ``AnyReader``.
- :mod:`slam_pr.io.bag_writer`: ``BagWriter``, atomic output in ``ros1``, ``ros2`` or ``mcap`` format.
- :mod:`slam_pr.io.reference`: reference poses (Odometry, TF) and NavSatFix records from a bag.
"""
