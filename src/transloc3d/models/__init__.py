"""Networks assembled from transloc3d.modules on the transloc3d.sparse engine."""
