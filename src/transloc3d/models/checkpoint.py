"""Checkpoints: a model's config and weights (and, from training, the run's state) in one file.

A checkpoint is a plain ``torch.save`` of tensors, numbers, strings, lists and dicts, so it loads
with ``torch.load(weights_only=True)``: loading never runs code from the file. It carries the
model config and two hashes, so that any later tool (a descriptor cache, a place index) can
refuse a checkpoint that does not match what it was made with:

- ``model_hash``: SHA-256 of the model config (canonical JSON): same architecture;
- ``hash``: SHA-256 of the model config and every weight's bytes: same network, same numbers.

A third, ``payload_sha256``, covers everything else a resumed run restores (the run's config,
epoch, step, metrics and the training state: optimiser, scheduler, scaler, sampler and RNG), so
that a flipped byte anywhere in a checkpoint is refused, not resumed from. Files are written
atomically (temporary file + rename): an interrupted write, or a full disk, leaves the previous
checkpoint in place.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from transloc3d.errors import InputError, MissingFileError
from transloc3d.models.base import PlaceRecognitionNet
from transloc3d.models.config import ModelConfig, config_from_dict
from transloc3d.utils.io import atomic_write_bytes

CHECKPOINT_FORMAT = "transloc3d.checkpoint"
CHECKPOINT_VERSION = 1


class CheckpointError(InputError):
    """A checkpoint file that cannot be used; the message names the file."""


def config_hash(config: ModelConfig | dict) -> str:
    """SHA-256 of a model config's canonical JSON."""
    d = config if isinstance(config, dict) else config.to_dict()
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def weights_hash(config: ModelConfig | dict, state: dict[str, torch.Tensor]) -> str:
    """SHA-256 of the config and of every tensor of ``state`` (names, dtypes, shapes, bytes)."""
    h = hashlib.sha256(config_hash(config).encode())
    for name in sorted(state):
        t = state[name].detach().cpu().contiguous().reshape(-1)
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def content_hash(obj) -> str:
    """SHA-256 of nested dicts, lists, tuples, tensors, arrays, numbers, strings and None: the
    structure, every key, and every tensor's dtype, shape and bytes."""
    h = hashlib.sha256()
    _feed(h, obj)
    return h.hexdigest()


def _feed(h, obj) -> None:
    import numpy as np

    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous().reshape(-1)
        h.update(f"T{t.dtype}{tuple(obj.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(obj, np.ndarray):
        h.update(f"A{obj.dtype.str}{obj.shape}".encode() + np.ascontiguousarray(obj).tobytes())
    elif isinstance(obj, dict):
        h.update(b"{")
        for key in sorted(obj, key=repr):
            _feed(h, key)
            _feed(h, obj[key])
        h.update(b"}")
    elif isinstance(obj, (list, tuple)):
        h.update(b"[" if isinstance(obj, list) else b"(")
        for v in obj:
            _feed(h, v)
        h.update(b"]")
    elif obj is None or isinstance(obj, (bool, int, float, str, bytes)):
        h.update(repr((type(obj).__name__, obj)).encode())
    else:
        raise TypeError(f"content_hash: cannot hash {type(obj).__name__}")


#: The fields of a checkpoint file that ``payload_sha256`` covers (the weights have ``hash``).
PAYLOAD_FIELDS = ("run_config", "epoch", "step", "metrics", "train_state")


@dataclass
class Checkpoint:
    """The contents of a checkpoint file (see :func:`read_checkpoint`)."""

    path: Path | None
    model_config: ModelConfig
    model_state: dict[str, torch.Tensor]
    model_hash: str
    hash: str
    #: The resolved training config of the run that wrote it (None for a bare model).
    run_config: dict | None = None
    epoch: int = 0
    step: int = 0
    metrics: dict[str, Any] = field(default_factory=dict)
    #: Optimiser, scheduler, sampler and RNG states, for exact resumption.
    train_state: dict[str, Any] | None = None

    def build_model(self, device: str | torch.device = "cpu") -> PlaceRecognitionNet:
        """The network with these weights, in eval mode, on ``device``."""
        from transloc3d.models.registry import build_model

        model = build_model(self.model_config)
        try:
            model.load_state_dict(self.model_state)
        except RuntimeError as exc:
            raise CheckpointError(
                f"{self.path}: weights do not fit its model config: {exc}"
            ) from None
        model.checkpoint_hash = self.hash
        return model.to(device).eval()


def _state_dict(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    model = getattr(model, "module", model)  # DistributedDataParallel
    return {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}


def save_checkpoint(
    path: str | os.PathLike,
    model: PlaceRecognitionNet,
    *,
    run_config: dict | None = None,
    epoch: int = 0,
    step: int = 0,
    metrics: dict | None = None,
    train_state: dict | None = None,
) -> Checkpoint:
    """Write ``model`` (and optionally the run's state) to ``path`` atomically."""
    net = getattr(model, "module", model)
    config = net.config.to_dict()
    state = _state_dict(net)
    ckpt = Checkpoint(
        Path(path),
        net.config,
        state,
        config_hash(config),
        weights_hash(config, state),
        run_config,
        int(epoch),
        int(step),
        dict(metrics or {}),
        train_state,
    )
    doc = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "model_config": config,
        "model_state": state,
        "model_hash": ckpt.model_hash,
        "hash": ckpt.hash,
        "run_config": run_config,
        "epoch": ckpt.epoch,
        "step": ckpt.step,
        "metrics": ckpt.metrics,
        "train_state": train_state,
    }
    doc["payload_sha256"] = content_hash({k: doc[k] for k in PAYLOAD_FIELDS})
    # Serialised in memory first: a full disk then fails in a plain write, which names the
    # file, where torch.save's own writer would fail with a stream error.
    buf = io.BytesIO()
    torch.save(doc, buf)
    atomic_write_bytes(path, buf.getvalue())
    return ckpt


def read_checkpoint(path: str | os.PathLike, map_location="cpu") -> Checkpoint:
    """Read a checkpoint with ``weights_only=True``; a missing, truncated, corrupt or foreign
    file raises :class:`CheckpointError` (or FileNotFoundError) naming it."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"{path}: checkpoint not found")
    try:
        doc = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, zipfile.BadZipFile, pickle.UnpicklingError, OSError) as exc:
        size = path.stat().st_size
        raise CheckpointError(
            f"{path}: not a readable checkpoint ({size} bytes; truncated or corrupt?): "
            f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
        ) from None
    if not isinstance(doc, dict) or doc.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a transloc3d checkpoint (format {CHECKPOINT_FORMAT})")
    if doc.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {doc.get('version')!r}, this transloc3d reads "
            f"{CHECKPOINT_VERSION}"
        )
    try:
        config = config_from_dict(doc["model_config"], source=f"in checkpoint {path}")
        state = doc["model_state"]
        stored = doc["hash"]
    except KeyError as exc:
        raise CheckpointError(f"{path}: checkpoint lacks {exc}") from None
    actual = weights_hash(config, state)
    if actual != stored:
        raise CheckpointError(f"{path}: weights do not match the hash stored with them (corrupt?)")
    payload = doc.get("payload_sha256")  # absent from checkpoints written before 2026-12-21
    if payload is not None and payload != content_hash({k: doc.get(k) for k in PAYLOAD_FIELDS}):
        raise CheckpointError(
            f"{path}: its config, counters, metrics or training state (optimiser, scheduler, "
            "sampler, RNG) do not match the checksum stored with them (corrupt?)"
        )
    return Checkpoint(
        path,
        config,
        state,
        config_hash(config),
        stored,
        doc.get("run_config"),
        int(doc.get("epoch", 0)),
        int(doc.get("step", 0)),
        dict(doc.get("metrics") or {}),
        doc.get("train_state"),
    )


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> PlaceRecognitionNet:
    """The model of a checkpoint (``best.pt``, ``last.pt``, ...), with its weights, in eval mode.

    The returned model's ``checkpoint_hash`` is the checkpoint's :attr:`Checkpoint.hash`.
    """
    return read_checkpoint(path).build_model(device)


def check_model_config(ckpt: Checkpoint, expected: ModelConfig, what: str) -> None:
    """Refuse a checkpoint whose model config differs from ``expected`` (naming the keys)."""
    got, want = ckpt.model_config.to_dict(), expected.to_dict()
    if got == want:
        return
    diff = sorted(k for k in set(got) | set(want) if got.get(k) != want.get(k))
    detail = ", ".join(f"{k}: {got.get(k)!r} (expected {want.get(k)!r})" for k in diff[:6])
    raise CheckpointError(f"{ckpt.path}: checkpoint of another model than {what}: {detail}")
