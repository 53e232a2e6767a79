"""The classic PointNetVLAD pickles of training tuples and evaluation sets, written for
comparison with other code and read back without running code from the file.

The training pickle is ``{i: {'query', 'positives', 'negatives', 'northing', 'easting'}}``; the
evaluation pickles are one database dict and one query dict per run, the query entries holding
the indices of their true neighbours in every other run, as PointNetVLAD's code wrote them.
"""

from __future__ import annotations

import io
import os
import pickle
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from transloc3d.errors import InputError
from transloc3d.utils.io import atomic_path
from transloc3d.utils.paths import inside

if TYPE_CHECKING:
    from transloc3d.data.benchmark.protocol import EvalSets, TrainingTuples


def write_classic_training_pickle(path: str | os.PathLike, tuples: TrainingTuples) -> None:
    """{i: {'query', 'positives', 'negatives', 'northing', 'easting'}} as PointNetVLAD wrote it.

    positives are lists; negatives are int32 numpy arrays (lists of ~20k ints per submap would
    make the Oxford file several GB), in increasing order rather than shuffled.
    """
    doc = {}
    for i, f in enumerate(tuples.files):
        doc[i] = {
            "query": f,
            "positives": tuples.positives[i].tolist(),
            "negatives": tuples.negatives(i).astype(np.int32),
            "northing": float(tuples.positions[i, 0]),
            "easting": float(tuples.positions[i, 1]),
        }
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        pickle.dump(doc, fh, protocol=4)


def write_classic_eval_pickles(out_dir: str | os.PathLike, sets: EvalSets) -> tuple[Path, Path]:
    """<name>_evaluation_database.pickle and <name>_evaluation_query.pickle, as PointNetVLAD."""
    out_dir = Path(out_dir)
    databases, queries = [], []
    for r in range(len(sets.run_names)):
        pos = sets.db_positions[r]
        databases.append(
            {
                k: {"query": f, "northing": float(pos[k, 0]), "easting": float(pos[k, 1])}
                for k, f in enumerate(sets.db_files[r])
            }
        )
        run_q = {}
        for k, qi in enumerate(sets.query_indices[r]):
            entry = {
                "query": sets.db_files[r][qi],
                "northing": float(pos[qi, 0]),
                "easting": float(pos[qi, 1]),
            }
            for d in range(len(sets.run_names)):
                if d != r:
                    entry[d] = sets.neighbours[(r, d)][k].tolist()
            run_q[k] = entry
        queries.append(run_q)
    paths = (
        out_dir / f"{sets.name}_evaluation_database.pickle",
        out_dir / f"{sets.name}_evaluation_query.pickle",
    )
    for path, doc in zip(paths, (databases, queries), strict=True):
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            pickle.dump(doc, fh, protocol=4)
    return paths


class _RestrictedUnpickler(pickle.Unpickler):
    # The classic pickles hold only dicts, lists, numbers, strings and numpy arrays; anything
    # else could run code on load, so it is refused.
    ALLOWED = {
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
    }

    def find_class(self, module, name):
        if (module, name) not in self.ALLOWED:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name} from a classic pickle")
        return super().find_class(module, name)


def read_classic_pickle(path: str | os.PathLike, root: str | os.PathLike | None = None):
    """Load a classic pickle written by this module (only plain data and numpy arrays load).
    With ``root``, every submap it names (its ``query`` entries) must be a relative path that
    resolves inside ``root``: one that leads out is refused naming the entry."""
    data = Path(path).read_bytes()
    try:
        loaded = _RestrictedUnpickler(io.BytesIO(data)).load()
    except pickle.UnpicklingError as exc:
        raise InputError(f"{path}: {exc}") from exc
    if root is not None:
        for key, file in _query_entries(loaded):
            if not isinstance(file, str) or Path(file).is_absolute():
                raise InputError(f"{path}: entry {key}: query {file!r} is not a relative path")
            inside(root, Path(root) / file, f"{path}: entry {key}: query")
    return loaded


def _query_entries(data, key=""):
    """(key, value) of every ``query`` field in the nested dicts and lists of a pickle."""
    items = data.items() if isinstance(data, dict) else enumerate(data)
    for k, v in items if isinstance(data, (dict, list)) else ():
        if k == "query":
            yield key, v
        elif isinstance(v, (dict, list)):
            yield from _query_entries(v, f"{key}/{k}" if key else str(k))
