"""Evaluation under the PointNetVLAD protocol: recall metrics, descriptors, loop closure."""
