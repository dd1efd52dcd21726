"""Importers of real data formats into tta recordings, one small module per format
(KISS-ICP ``datasets/`` style): ``kitti`` (velodyne .bin folders + poses), ``pcd`` (folders of
.pcd/.ply/.npy scans), ``rosbag`` (ROS 1/2 bags with PointCloud2 and Image). ``scan`` turns raw
point arrays into valid LidarScan frames (cleaning, ring, per-point time); ``output`` writes the
recording and counts what was imported.
"""
