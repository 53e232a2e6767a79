"""The synthetic LiDAR city: the embedded default benchmark (see generate.py)."""
