"""Data: the PointNetVLAD benchmark and its protocol (``data.benchmark``), the user's own LiDAR
(``data.lidar``) and the synthetic city (``data.synth``)."""
