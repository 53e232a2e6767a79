"""Own LiDAR: scan files (``formats``), pose files and scan times (``poses``), bags
(``rosbag``), sequences cut into benchmark submaps (``sequences``) and their sequence.json
(``sequence_file``), the frame conventions of submaps and queries (``frames``), the
preprocessing shared with the recogniser (``preprocess``) and the plausibility checks of poses
(``plausibility``). The names below load lazily.
"""

from __future__ import annotations

from transloc3d.utils.lazy import lazy_exports

_EXPORTS = {
    "EmptyScanError": "transloc3d.data.lidar.formats",
    "PoseFile": "transloc3d.data.lidar.poses",
    "order_scans": "transloc3d.data.lidar.poses",
    "pose_from_values": "transloc3d.data.lidar.poses",
    "poses_at": "transloc3d.data.lidar.poses",
    "quaternion_poses": "transloc3d.data.lidar.poses",
    "read_kitti_calib": "transloc3d.data.lidar.poses",
    "read_kitti_scan": "transloc3d.data.lidar.formats",
    "read_pcd": "transloc3d.data.lidar.formats",
    "read_ply": "transloc3d.data.lidar.formats",
    "read_poses": "transloc3d.data.lidar.poses",
    "read_times": "transloc3d.data.lidar.poses",
    "time_to_ns": "transloc3d.data.lidar.poses",
    "BagScans": "transloc3d.data.lidar.rosbag",
    "read_bag_poses": "transloc3d.data.lidar.rosbag",
    "FRAMES": "transloc3d.data.lidar.frames",
    "SENSOR": "transloc3d.data.lidar.frames",
    "WORLD": "transloc3d.data.lidar.frames",
    "FrameError": "transloc3d.data.lidar.frames",
    "describe_frame": "transloc3d.data.lidar.frames",
    "pose_rotation": "transloc3d.data.lidar.frames",
    "scan_to_frame": "transloc3d.data.lidar.frames",
    "EmptySubmapError": "transloc3d.data.lidar.preprocess",
    "SparseSubmapError": "transloc3d.data.lidar.preprocess",
    "SubmapPreprocess": "transloc3d.data.lidar.preprocess",
    "clean_points": "transloc3d.data.lidar.preprocess",
    "preprocess_points": "transloc3d.data.lidar.preprocess",
    "remove_ground": "transloc3d.data.lidar.preprocess",
    "PreparedSequence": "transloc3d.data.lidar.sequence_file",
    "SequenceConfig": "transloc3d.data.lidar.sequence_file",
    "SequenceInfo": "transloc3d.data.lidar.sequence_file",
    "load_prepared_sequence": "transloc3d.data.lidar.sequence_file",
    "read_sequence_info": "transloc3d.data.lidar.sequence_file",
    "write_sequence_info": "transloc3d.data.lidar.sequence_file",
    "LoadedSequence": "transloc3d.data.lidar.sequences",
    "SequenceResult": "transloc3d.data.lidar.sequences",
    "load_sequence": "transloc3d.data.lidar.sequences",
    "prepare_sequence": "transloc3d.data.lidar.sequences",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
