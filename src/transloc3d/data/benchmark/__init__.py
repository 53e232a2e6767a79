"""The PointNetVLAD benchmark: its layout on disk (``layout``: folders, CSVs, protocol.json), its
files (``files``: reading and validating runs, CSVs and submaps), its protocol (``protocol``:
regions, training tuples, test sets, the classic pickles) and a torch dataset of submaps
(``dataset``). The names below load lazily, so that importing the package stays cheap.
"""

from __future__ import annotations

from transloc3d.utils.lazy import lazy_exports

_EXPORTS = {
    "BIN_BYTES": "transloc3d.data.benchmark.files",
    "POINTS_PER_SUBMAP": "transloc3d.data.benchmark.files",
    "Benchmark": "transloc3d.data.benchmark.files",
    "BenchmarkError": "transloc3d.data.benchmark.files",
    "Run": "transloc3d.data.benchmark.files",
    "SubmapList": "transloc3d.data.benchmark.files",
    "load_benchmark": "transloc3d.data.benchmark.files",
    "read_bin": "transloc3d.data.benchmark.files",
    "validate_bins": "transloc3d.data.benchmark.files",
    "write_bin": "transloc3d.data.benchmark.files",
    "write_locations_csv": "transloc3d.data.benchmark.files",
    "BUILTIN_LAYOUTS": "transloc3d.data.benchmark.layout",
    "INHOUSE_LAYOUT": "transloc3d.data.benchmark.layout",
    "OXFORD_LAYOUT": "transloc3d.data.benchmark.layout",
    "PROTOCOL_FILE": "transloc3d.data.benchmark.layout",
    "DatasetLayout": "transloc3d.data.benchmark.layout",
    "DatasetProtocol": "transloc3d.data.benchmark.layout",
    "FolderSpec": "transloc3d.data.benchmark.layout",
    "Region": "transloc3d.data.benchmark.layout",
    "TestSetting": "transloc3d.data.benchmark.layout",
    "TrainingSetting": "transloc3d.data.benchmark.layout",
    "TrainingSource": "transloc3d.data.benchmark.layout",
    "load_protocol_file": "transloc3d.data.benchmark.layout",
    "write_protocol_file": "transloc3d.data.benchmark.layout",
    "EvalSets": "transloc3d.data.benchmark.protocol",
    "TrainingTuples": "transloc3d.data.benchmark.protocol",
    "build_test_sets": "transloc3d.data.benchmark.protocol",
    "build_training_tuples": "transloc3d.data.benchmark.protocol",
    "build_validation_sets": "transloc3d.data.benchmark.protocol",
    "read_classic_pickle": "transloc3d.data.benchmark.pickles",
    "settings_for_root": "transloc3d.data.benchmark.protocol",
    "write_classic_eval_pickles": "transloc3d.data.benchmark.pickles",
    "write_classic_training_pickle": "transloc3d.data.benchmark.pickles",
    "SubmapDataset": "transloc3d.data.benchmark.dataset",
    "collate_clouds": "transloc3d.data.benchmark.dataset",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
