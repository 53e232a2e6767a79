"""Datasets: the PointNetVLAD benchmark layout and protocol, the synthetic city, own LiDAR."""
