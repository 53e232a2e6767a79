"""The training loop: the paper's recipe, exact resumption, logs, validation, DDP.

A run folder holds ``config.yaml`` (the resolved config), ``log.jsonl`` (a line per step and per
epoch), ``init.pt`` (the weights before training, for "random weights" comparisons),
``last.pt`` (everything needed to continue) and ``best.pt`` (the best validation score), plus
TensorBoard event files under ``tensorboard/`` when the package is installed.

Resumption is exact: last.pt holds the model, the optimiser, the scheduler, the batch size, the
sampler's position and the epoch's running statistics; every random draw of a batch is seeded by
(seed, epoch, batch, slot). A resumed run therefore computes the same steps as one that was
never interrupted.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from transloc3d.errors import InputError, MissingFileError
from transloc3d.models import build_model
from transloc3d.models.checkpoint import (
    CheckpointError,
    check_model_config,
    read_checkpoint,
    save_checkpoint,
)
from transloc3d.sparse import collate
from transloc3d.train import distributed as D
from transloc3d.train.config import TrainConfig, config_from_mapping
from transloc3d.train.data import (
    EpochBatches,
    EpochPlan,
    check_submap_files,
    identity_collate,
)
from transloc3d.train.log import LOG_FILE
from transloc3d.train.loss import build_loss
from transloc3d.train.multistage import multistage_backward
from transloc3d.train.sampler import PairBatchSampler, next_batch_size, shard
from transloc3d.utils.io import atomic_write_text

CONFIG_FILE = "config.yaml"


@dataclass
class TrainState:
    """Where a run stands; saved in last.pt."""

    epoch: int = 0
    #: Batches of ``epoch`` already done.
    batch_in_epoch: int = 0
    step: int = 0
    batch_size: int = 32
    best_metric: float | None = None
    best_epoch: int | None = None
    #: Validations in a row since the best one (early stopping: see :func:`converged`).
    stale_validations: int = 0
    #: Sums over the epoch's steps so far: loss, triplets, active triplets, steps.
    epoch_sums: dict = field(default_factory=lambda: {"loss": 0.0, "triplets": 0, "active": 0})
    epoch_steps: int = 0

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class StepRecord:
    """What one step logs."""

    epoch: int
    step: int
    batch: int
    batch_size: int
    loss: float
    triplets: int
    active: int
    positive_distance: float
    negative_distance: float
    lr: float
    times: dict

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["active_share"] = self.active / self.triplets if self.triplets else 0.0
        return {"type": "step", **d}


@dataclass
class TrainSummary:
    """The outcome of :meth:`Trainer.fit`."""

    out_dir: Path
    steps: int
    epochs: int
    best_metric: float | None
    best_epoch: int | None
    #: Validation of the weights before training and of the last epoch (RecallResult dicts).
    initial_validation: dict | None
    last_validation: dict | None
    #: The schedule's epochs ran out, or the run converged.
    finished: bool
    #: Stopped early: ``validation.patience`` validations without a new best.
    converged: bool = False


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class Trainer:
    """Trains the config's model into ``out_dir``; ``resume=True`` continues from last.pt."""

    def __init__(
        self,
        cfg: TrainConfig,
        out_dir: str | Path,
        *,
        resume: bool = False,
        max_steps: int | None = None,
        progress: bool = True,
    ):
        self.cfg = cfg
        self.out = Path(out_dir)
        self.max_steps = max_steps
        self.dist = D.init_distributed(cfg.device, cfg.distributed.backend)
        self.progress = progress and self.dist.is_main
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        self.device = self._device()
        self._check_run_dir(resume)
        self._load_data()
        self.resumed_from = None
        ckpt = read_checkpoint(self.out / "last.pt") if resume else None
        self._build(ckpt)
        self.log_path = self.out / LOG_FILE
        self.tb = None
        self._data = self._plan = None

    # -- setup ---------------------------------------------------------------------------------
    def _device(self) -> torch.device:
        name = self.cfg.device
        if name.startswith("cuda"):
            if not torch.cuda.is_available():
                raise InputError(f"device {name!r}: CUDA is not available on this machine")
            if name == "cuda" and self.dist.enabled:
                name = f"cuda:{self.dist.local_rank}"
            dev = torch.device(name)
            torch.cuda.set_device(dev)
            return dev
        return torch.device("cpu")

    def _check_run_dir(self, resume: bool) -> None:
        if resume:
            if not (self.out / "last.pt").is_file():
                raise MissingFileError(f"{self.out}: nothing to resume (no last.pt)")
        elif (self.out / "last.pt").exists():
            raise InputError(
                f"{self.out}: already holds a run (last.pt); use --resume {self.out} to continue "
                "it or another --out"
            )

    def _load_data(self) -> None:
        from transloc3d.data.benchmark.protocol import build_training_tuples, build_validation_sets

        cfg = self.cfg.data
        root = Path(cfg.root)
        if not root.is_dir():
            raise MissingFileError(f"dataset root {root} not found (data.root / --root)")
        self.root = root
        cache = cfg.cache_dir or None
        validate = self.cfg.validation.every_epochs > 0
        val_runs = tuple(cfg.val_runs) or None
        split = "train" if validate else "all"
        self.tuples = build_training_tuples(
            root,
            cfg.setting,
            split=split,
            val_runs=val_runs,
            val_fraction=cfg.val_fraction,
            cache_dir=cache,
        )
        check_submap_files(root, self.tuples.files)
        self.val_sets = None
        if validate:
            self.val_sets = build_validation_sets(
                root,
                cfg.setting,
                self.tuples.val_runs,
                neighbour_radius=self.cfg.validation.neighbour_radius,
                cache_dir=cache,
            )
        # Raises for a training set without a single anchor/positive pair.
        self.sampler = PairBatchSampler(
            self.tuples.positives, self.cfg.sampler.batch_size, self.cfg.seed
        )
        if not self.sampler.epoch_batches(0):
            raise InputError(
                f"{root}: the {len(self.tuples)} training submaps of setting {cfg.setting!r} "
                f"make no batch of {self.cfg.sampler.batch_size} clouds (lower "
                "sampler.batch_size)"
            )

    def _build(self, ckpt) -> None:
        cfg = self.cfg
        torch.manual_seed(cfg.seed)
        model_cfg = cfg.model_config
        self.net = build_model(model_cfg)
        self.state = TrainState(batch_size=cfg.sampler.batch_size)
        if ckpt is not None:
            check_model_config(ckpt, model_cfg, "this training config")
            if ckpt.train_state is None:
                raise CheckpointError(f"{ckpt.path}: holds no training state to resume from")
            self.net.load_state_dict(ckpt.model_state)
        elif cfg.checkpoint.init_from:
            init = read_checkpoint(cfg.checkpoint.init_from)
            check_model_config(init, model_cfg, "this training config")
            self.net.load_state_dict(init.model_state)
        self.net.to(self.device)
        if self.dist.enabled and cfg.distributed.sync_bn:
            D.convert_sync_batchnorm(self.net)
        self.model = self.net
        if self.dist.enabled:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model = torch.nn.parallel.DistributedDataParallel(self.net, device_ids=ids)
        params = [p for p in self.net.parameters() if p.requires_grad]
        o = cfg.optim
        if o.name == "adam":
            self.optim = torch.optim.Adam(params, lr=o.lr, weight_decay=o.weight_decay)
        elif o.name == "adamw":
            self.optim = torch.optim.AdamW(params, lr=o.lr, weight_decay=o.weight_decay)
        else:
            self.optim = torch.optim.SGD(params, lr=o.lr, weight_decay=o.weight_decay, momentum=0.9)
        self.sched = torch.optim.lr_scheduler.MultiStepLR(
            self.optim, list(cfg.schedule.milestones), cfg.schedule.gamma
        )
        self.loss_fn = build_loss(cfg.loss, cfg.miner)
        self.amp_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(cfg.amp)
        if self.amp_dtype is not None and self.device.type != "cuda":
            raise InputError(f"amp={cfg.amp!r} needs a CUDA device (device is {cfg.device!r})")
        self.scaler = torch.amp.GradScaler(
            "cuda", enabled=self.amp_dtype is torch.float16 and self.device.type == "cuda"
        )
        if ckpt is not None:
            ts = ckpt.train_state
            self.optim.load_state_dict(ts["optimizer"])
            self.sched.load_state_dict(ts["scheduler"])
            self._follow_config_schedule()
            if ts.get("scaler"):
                self.scaler.load_state_dict(ts["scaler"])
            # "converged" was stored by the checkpoints of one version; it is derived now.
            self.state = TrainState(**{k: v for k, v in ts["state"].items() if k != "converged"})
            torch.set_rng_state(ts["torch_rng"])
            self.resumed_from = ckpt.step

    def _follow_config_schedule(self) -> None:
        """After a resume, the config's schedule rules, not the one saved in last.pt.

        A scheduler's state_dict carries its milestones and gamma, so a run resumed with a
        changed ``schedule`` or ``optim.lr`` (one extended to more epochs, say) would silently
        keep the old ones. Here the learning rate is recomputed for the epochs already done, in
        the order MultiStepLR multiplies (bit-identical when nothing changed).
        """
        s, lr0 = self.cfg.schedule, self.cfg.optim.lr
        milestones = Counter(s.milestones)
        lr = lr0
        for m in sorted(milestones):
            if m <= self.sched.last_epoch:
                lr = lr * s.gamma ** milestones[m]
        self.sched.milestones = milestones
        self.sched.gamma = s.gamma
        self.sched.base_lrs = [lr0] * len(self.optim.param_groups)
        for group in self.optim.param_groups:
            group["initial_lr"], group["lr"] = lr0, lr
        self.sched._last_lr = [lr] * len(self.optim.param_groups)

    # -- checkpoints and logs ------------------------------------------------------------------
    def _train_state(self) -> dict:
        return {
            "optimizer": self.optim.state_dict(),
            "scheduler": self.sched.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else None,
            "state": self.state.to_dict(),
            "torch_rng": torch.get_rng_state(),
        }

    def _save(self, name: str, metrics: dict | None = None, with_state: bool = True) -> None:
        if not self.dist.is_main:
            return
        save_checkpoint(
            self.out / name,
            self.net,
            run_config=self.cfg.to_dict(),
            epoch=self.state.epoch,
            step=self.state.step,
            metrics=metrics or {},
            train_state=self._train_state() if with_state else None,
        )

    def _log(self, record: dict) -> None:
        if not self.dist.is_main:
            return
        with open(self.log_path, "a") as fh:
            fh.write(json.dumps(record) + "\n")

    def _start_logs(self) -> None:
        if not self.dist.is_main:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        self.cfg.to_yaml(self.out / CONFIG_FILE)
        if self.resumed_from is not None and self.log_path.is_file():
            # Steps after the checkpoint are run again: their old lines go.
            keep = []
            for line in self.log_path.read_text().splitlines():
                rec = json.loads(line)
                if rec.get("step", 0) <= self.resumed_from:
                    keep.append(line)
            atomic_write_text(self.log_path, "".join(k + "\n" for k in keep))
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            return
        self.tb = SummaryWriter(str(self.out / "tensorboard"), purge_step=self.state.step + 1)

    def _tb(self, tag_values: dict, step: int) -> None:
        if self.tb is not None:
            for tag, value in tag_values.items():
                if value is not None:
                    self.tb.add_scalar(tag, value, step)

    # -- validation ----------------------------------------------------------------------------
    def validate(self) -> dict | None:
        """AR@1 / AR@1% on the validation split (rank 0 computes, every rank gets the result)."""
        if self.val_sets is None:
            return None
        result = None
        if self.dist.is_main:
            from transloc3d.eval.descriptors import embed_files
            from transloc3d.eval.metrics import evaluate_sets

            sets = self.val_sets
            descs = [
                embed_files(
                    self.net,
                    self.root,
                    files,
                    self.cfg.validation.batch_size,
                    progress=self.progress,
                    desc=f"validating {run}",
                )
                for run, files in zip(sets.run_names, sets.db_files, strict=True)
            ]
            result = evaluate_sets(sets, descs).to_dict()
        self.net.train()
        return D.broadcast_object(result)

    # -- steps ---------------------------------------------------------------------------------
    def _autocast(self):
        if self.amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self.amp_dtype)

    def _embed(self, clouds: list[torch.Tensor]) -> torch.Tensor:
        x, _ = collate([c.to(self.device) for c in clouds], self.net.config.voxel_size)
        with self._autocast():
            return self.model(x).float()

    def _masks(self, indices: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        pos, neg = self.tuples.masks(indices)
        return torch.from_numpy(pos).to(self.device), torch.from_numpy(neg).to(self.device)

    def _step(self, sb, t_wait: float) -> StepRecord:
        t0 = time.perf_counter()
        world = self.dist.world_size
        sizes = [len(shard(sb.indices, r, world)) for r in range(world)]
        pos, neg = self._masks(sb.indices)
        self.optim.zero_grad(set_to_none=True)
        t_masks = time.perf_counter()
        if self.cfg.multistage.enabled:
            out, times = self._multistage_step(sb.clouds, sizes, pos, neg)
        else:
            local = self._embed(sb.clouds)
            emb = D.gather_embeddings(local, sizes)
            _sync(self.device)
            t_fwd = time.perf_counter()
            out = self.loss_fn(emb, pos, neg)
            t_loss = time.perf_counter()
            self.scaler.scale(out.loss).backward()
            _sync(self.device)
            t_bwd = time.perf_counter()
            times = {"forward": t_fwd - t_masks, "loss": t_loss - t_fwd, "backward": t_bwd - t_loss}
        t_b = time.perf_counter()
        self.scaler.step(self.optim)
        self.scaler.update()
        _sync(self.device)
        t_end = time.perf_counter()
        times = {
            "data": t_wait + (t_masks - t0),
            **times,
            "optimizer": t_end - t_b,
        }
        times["total"] = sum(times.values())
        return StepRecord(
            self.state.epoch,
            self.state.step + 1,
            sb.number,
            len(sb.indices),
            float(out.loss.detach()),
            out.triplets,
            out.active,
            out.positive_distance,
            out.negative_distance,
            self.optim.param_groups[0]["lr"],
            times,
        )

    def _multistage_step(self, clouds, sizes, pos, neg):
        def no_sync():
            return self.model.no_sync() if self.dist.enabled else contextlib.nullcontext()

        return multistage_backward(
            self._embed,
            self.net,
            clouds,
            lambda emb: self.loss_fn(emb, pos, neg),
            self.cfg.multistage.chunk_size,
            sizes=sizes,
            rank=self.dist.rank,
            scale=self.scaler.scale,
            no_sync=no_sync,
            sync=lambda: _sync(self.device),
        )

    # -- the loop ------------------------------------------------------------------------------
    def _loader(self, batches, epoch: int, start: int):
        """The training DataLoader, set to ``batches[start:]`` of ``epoch`` (one loader, and
        one set of persistent workers, for the whole run)."""
        if self._data is None:
            ds = EpochBatches(
                self.root,
                self.tuples.files,
                self.cfg.seed,
                self.cfg.augment,
                self.dist.rank,
                self.dist.world_size,
            )
            workers = self.cfg.data.workers
            self._plan = EpochPlan()
            self._data = torch.utils.data.DataLoader(
                ds,
                batch_size=None,
                sampler=self._plan,
                num_workers=workers,
                collate_fn=identity_collate,
                prefetch_factor=2 if workers else None,
                persistent_workers=workers > 0,
            )
        self._plan.set(batches, epoch, start)
        return self._data

    def close(self) -> None:
        """Stop the data-loader workers (a later :meth:`_loader` starts new ones)."""
        self._data = None

    def _end_epoch(self, epoch_seconds: float) -> dict:
        st, cfg = self.state, self.cfg
        sums = st.epoch_sums
        steps = max(st.epoch_steps, 1)
        mean_triplets = sums["triplets"] / steps
        share = (sums["active"] / steps) / mean_triplets if mean_triplets else 0.0
        old_bs = st.batch_size
        th = cfg.sampler.batch_expansion_th
        if th > 0 and st.epoch_steps and share < th:
            st.batch_size = next_batch_size(
                st.batch_size, cfg.sampler.batch_expansion_rate, cfg.sampler.batch_size_limit
            )
        self.sched.step()
        st.epoch += 1
        st.batch_in_epoch = 0
        record = {
            "type": "epoch",
            "epoch": st.epoch,
            "step": st.step,
            "loss": sums["loss"] / steps,
            "active_share": share,
            "batch_size": old_bs,
            "next_batch_size": st.batch_size,
            "lr": self.optim.param_groups[0]["lr"],
            "seconds": epoch_seconds,
        }
        every = cfg.validation.every_epochs
        val = None
        if every and (st.epoch % every == 0 or st.epoch == cfg.schedule.epochs):
            val = self.validate()
            metric = val[cfg.validation.metric] if val else None
            record["validation"] = {k: val[k] for k in ("ar_1", "ar_1pct")} if val else None
            if metric is not None and (st.best_metric is None or metric > st.best_metric):
                st.best_metric, st.best_epoch = metric, st.epoch
                st.stale_validations = 0
                self._save("best.pt", {"validation": val}, with_state=False)
            elif metric is not None:
                st.stale_validations += 1
            if converged(st, cfg):
                record["converged"] = True
            self._tb({f"val/{k}": record["validation"][k] for k in ("ar_1", "ar_1pct")}, st.step)
        st.epoch_sums = {"loss": 0.0, "triplets": 0, "active": 0}
        st.epoch_steps = 0
        self._save("last.pt", {"validation": val} if val else {})
        if not every:
            self._save("best.pt", {}, with_state=False)
        self._log(record)
        self._tb({"epoch/loss": record["loss"], "epoch/active_share": share}, st.step)
        return record

    def fit(self) -> TrainSummary:
        """Train until the last epoch (or ``max_steps``); returns a :class:`TrainSummary`."""
        cfg, st = self.cfg, self.state
        self._start_logs()
        initial = None
        if self.resumed_from is None:
            self._save("init.pt", with_state=False)
            if cfg.validation.every_epochs:
                initial = self.validate()
                self._log(
                    {
                        "type": "validation",
                        "epoch": 0,
                        "step": 0,
                        "initial": True,
                        "validation": initial and {k: initial[k] for k in ("ar_1", "ar_1pct")},
                    }
                )
            self._save("last.pt")
        last_val = None
        epochs = cfg.schedule.epochs
        every_steps = cfg.checkpoint.every_steps
        step_times: list[float] = []
        stopped = False
        try:
            while st.epoch < epochs and not stopped and not converged(st, cfg):
                self.sampler.batch_size = st.batch_size
                batches = self.sampler.epoch_batches(st.epoch)
                if not batches:
                    raise InputError(
                        f"epoch {st.epoch}: {len(self.tuples)} training submaps make no batch of "
                        f"{st.batch_size} clouds (lower sampler.batch_size)"
                    )
                bar = None
                if self.progress:
                    from tqdm import tqdm

                    bar = tqdm(
                        total=len(batches),
                        initial=st.batch_in_epoch,
                        desc=f"epoch {st.epoch + 1}/{epochs}",
                        unit="batch",
                        dynamic_ncols=True,
                    )
                t_epoch = time.perf_counter()
                t_wait = time.perf_counter()
                for sb in self._loader(batches, st.epoch, st.batch_in_epoch):
                    waited = time.perf_counter() - t_wait
                    rec = self._step(sb, waited)
                    st.step += 1
                    st.batch_in_epoch += 1
                    st.epoch_sums["loss"] += rec.loss
                    st.epoch_sums["triplets"] += rec.triplets
                    st.epoch_sums["active"] += rec.active
                    st.epoch_steps += 1
                    record = rec.to_dict()
                    self._log(record)
                    self._tb(
                        {
                            "train/loss": rec.loss,
                            "train/active_share": record["active_share"],
                            "train/batch_size": rec.batch_size,
                            "train/lr": rec.lr,
                        },
                        st.step,
                    )
                    step_times.append(rec.times["total"])
                    if bar is not None:
                        mean = float(np.mean(step_times[-20:]))
                        left = (len(batches) - st.batch_in_epoch) + (epochs - st.epoch - 1) * len(
                            batches
                        )
                        bar.set_postfix(
                            loss=f"{rec.loss:.3f}",
                            active=f"{record['active_share']:.0%}",
                            bs=rec.batch_size,
                            clouds_s=f"{rec.batch_size / rec.times['total']:.1f}",
                            eta=f"{left * mean / 60:.1f}min",
                        )
                        bar.update(1)
                    reached = self.max_steps is not None and st.step >= self.max_steps
                    if reached or (every_steps and st.step % every_steps == 0):
                        if st.batch_in_epoch < len(batches):
                            self._save("last.pt")
                    if reached:
                        stopped = True
                        break
                    t_wait = time.perf_counter()
                if bar is not None:
                    bar.close()
                if st.batch_in_epoch >= len(batches):
                    rec_epoch = self._end_epoch(time.perf_counter() - t_epoch)
                    if "validation" in rec_epoch:
                        last_val = rec_epoch["validation"]
        finally:
            self.close()
            if self.tb is not None:
                self.tb.close()
        D.barrier()
        return TrainSummary(
            self.out,
            st.step,
            st.epoch,
            st.best_metric,
            st.best_epoch,
            initial,
            last_val,
            st.epoch >= epochs or converged(st, cfg),
            converged(st, cfg),
        )


def converged(state: TrainState, cfg: TrainConfig) -> bool:
    """Whether early stopping ended the run: ``validation.patience`` validations in a row
    without a new best, before the schedule's last epoch. Derived from the config rather than
    stored, so that a resume with another patience (or 0) follows that one."""
    patience = cfg.validation.patience
    return (
        bool(patience)
        and state.stale_validations >= patience
        and (state.epoch < cfg.schedule.epochs)
    )


@dataclass(frozen=True)
class RunProgress:
    """How far a run folder's training went, by its last.pt."""

    #: Epochs completed, and the epochs its config plans.
    epochs: int
    planned: int
    #: Ended early by ``validation.patience``.
    converged: bool

    def done(self, epochs: int | None = None) -> bool:
        """Trained to the end: converged, or ``epochs`` (default: the planned) completed."""
        return self.converged or self.epochs >= (self.planned if epochs is None else epochs)


def run_progress(run_dir: str | Path) -> RunProgress | None:
    """Where the run in ``run_dir`` stands (None: no last.pt yet)."""
    last = Path(run_dir) / "last.pt"
    if not last.is_file():
        return None
    ckpt = read_checkpoint(last)
    cfg = _run_config(ckpt)
    if not ckpt.train_state:
        return RunProgress(ckpt.epoch, cfg.schedule.epochs, False)
    saved = ckpt.train_state["state"]
    state = TrainState(saved["epoch"], stale_validations=saved.get("stale_validations", 0))
    return RunProgress(state.epoch, cfg.schedule.epochs, converged(state, cfg))


def resume_config(run_dir: str | Path) -> TrainConfig:
    """The training config a run folder's last.pt was written with."""
    return _run_config(read_checkpoint(Path(run_dir) / "last.pt"))


def _run_config(ckpt) -> TrainConfig:
    if ckpt.run_config is None:
        raise CheckpointError(f"{ckpt.path}: holds no training config")
    return config_from_mapping(ckpt.run_config, f"training config in {ckpt.path}")
