"""Readers and writers of recorded data: CARMEN logs, ROS bags, PLY/PCD clouds, TUM/KITTI trajectories, g2o pose graphs, 3DTK scans."""
