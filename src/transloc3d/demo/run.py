"""The demo: from nothing to a TransLoc3D-vs-MinkLoc3D table on the synthetic benchmark.

Steps, each reused when already done (an interrupted demo goes on where it stopped):

1. the ``small`` synthetic benchmark under ``OUT/data`` (generated once);
2. TransLoc3D and MinkLoc3D trained with the same recipe (:data:`DEMO_CONFIG`, the shipped
   ``synthetic_tiny`` training config) for the same number of epochs (:data:`DEMO_EPOCHS`
   unless told otherwise, the recipe's schedule shortened in proportion), under ``OUT/runs``;
   an unfinished run is resumed, a finished one kept;
3. both trained models and their random initial weights (``init.pt``) evaluated under the
   benchmark protocol on the test runs;
4. the comparison table, the Recall@N plot, both trainings' loss and validation curves,
   retrieval pictures and the ARF branch weights.

Everything goes under ``OUT``; ``OUT/INDEX.md`` says what each file is.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from transloc3d.errors import InputError
from transloc3d.utils.io import atomic_write_text

#: The training recipe of the demo: the paper's, sized for minutes on 2 CPU cores, as shipped
#: in the package's configs/train/ (``transloc3d train --config synthetic_tiny``).
DEMO_CONFIG = "synthetic_tiny"


def demo_recipe() -> tuple[dict, Path]:
    """The demo's training config as a mapping, and the file it was read from."""
    import yaml

    from transloc3d.utils.config import config_file

    path = config_file(DEMO_CONFIG, "train", "training config")
    return yaml.safe_load(path.read_text(encoding="utf-8")), path


#: The demo's epochs: the recipe's 30 halved (its learning-rate drop moved from epoch 20 to 10)
#: so that the first command, setup included, fits its target on a slow 2-core CPU
#: (benchmarks/targets.yaml; the measurements behind the choice: docs/results.md). The
#: recipe's own 30 epochs (``--epochs 30``) are what the ablation study trains.
DEMO_EPOCHS = 15

#: The two models compared, by label.
DEMO_MODELS = {"TransLoc3D": "transloc3d", "MinkLoc3D": "minkloc3d"}
DATASET = "synthetic"


@dataclass
class DemoResult:
    """What the demo made."""

    out: Path
    #: Label -> {"ar_1", "ar_1pct"} on the synthetic test set (percent).
    table: dict[str, dict] = field(default_factory=dict)
    files: dict[str, str] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)

    def table_text(self) -> str:
        width = max(len(k) for k in self.table)
        lines = [f"{'model':<{width}}  {'AR@1':>6}  {'AR@1%':>6}"]
        for label, row in self.table.items():
            a1 = "-" if row["ar_1"] is None else f"{row['ar_1']:.1f}"
            a2 = "-" if row["ar_1pct"] is None else f"{row['ar_1pct']:.1f}"
            lines.append(f"{label:<{width}}  {a1:>6}  {a2:>6}")
        return "\n".join(lines)


def _say(message: str) -> None:
    print(f"[demo] {message}", flush=True)


def _dataset(out: Path, preset: str) -> Path:
    from transloc3d.data.synth.generate import generate, preset_config

    root = out / "data"
    info = root / DATASET / "synth.json"
    cfg = preset_config(preset)
    if info.is_file():
        from dataclasses import asdict

        stored = json.loads(info.read_text()).get("config")
        if stored == json.loads(json.dumps(asdict(cfg))):
            _say(f"dataset: reusing {root / DATASET} ({preset} preset, already generated)")
            return root
        _say(f"dataset: {root / DATASET} was made with another config: generating it again")
    _say(f"dataset: generating the {preset} synthetic benchmark under {root}")
    result = generate(cfg, root, progress=True)
    print(result.summary())
    return root


#: The mini preset (tests, docs checks) has 4 training submaps in its train split.
MINI_SAMPLER = {"batch_size": 2, "batch_size_limit": 2}


def shortened_schedule(schedule: dict, epochs: int) -> dict:
    """``schedule`` ({"epochs", "milestones", "gamma"}) run over ``epochs`` instead: each
    learning-rate milestone keeps its place as a fraction of the run (those that would fall on
    or after the last epoch are dropped)."""
    if epochs < 1:
        raise InputError(f"epochs must be at least 1 (got {epochs})")
    scale = epochs / schedule["epochs"]
    milestones = sorted({max(1, round(m * scale)) for m in schedule["milestones"]})
    return {**schedule, "epochs": epochs, "milestones": [m for m in milestones if m < epochs]}


def _train(out, root, model, epochs, device, progress, preset):
    from transloc3d.train.config import config_from_mapping
    from transloc3d.train.run_folder import run_progress
    from transloc3d.train.trainer import Trainer

    recipe, path = demo_recipe()
    recipe["model"] = {"name": model}
    recipe["data"]["root"] = str(root)
    recipe["device"] = device
    if preset == "mini":
        recipe["sampler"].update(MINI_SAMPLER)
    recipe["schedule"] = shortened_schedule(recipe["schedule"], epochs)
    recipe["validation"]["every_epochs"] = min(recipe["validation"]["every_epochs"], epochs)
    cfg = config_from_mapping(recipe, f"the demo's recipe ({path.name})", base=path.parent)
    run = out / "runs" / model
    progress_so_far = run_progress(run)
    resume = False
    if progress_so_far is not None:
        done = progress_so_far.epochs
        if progress_so_far.done(cfg.schedule.epochs) and (run / "best.pt").is_file():
            _say(f"{model}: reusing the trained run {run} ({done} epochs)")
            return run
        _say(f"{model}: resuming the unfinished run {run} after epoch {done}")
        resume = True
    else:
        _say(f"{model}: training for {cfg.schedule.epochs} epochs into {run}")
    summary = Trainer(cfg, run, resume=resume, progress=progress).fit()
    _say(
        f"{model}: {summary.steps} steps; validation AR@1 "
        f"{_pct(summary.initial_validation)} before, {_pct(summary.last_validation)} after"
    )
    return run


def _pct(v) -> str:
    return "-" if not v or v.get("ar_1") is None else f"{v['ar_1']:.1f}"


def demo_command(out: Path, preset: str, epochs: int, device: str) -> str:
    """The `transloc3d demo` command line that makes these results (defaults left out)."""
    parts = ["transloc3d", "demo", "--out", str(out)]
    if preset != "small":
        parts += ["--preset", preset]
    if epochs != DEMO_EPOCHS:
        parts += ["--epochs", str(epochs)]
    if device != "cpu":
        parts += ["--device", device]
    return " ".join(parts)


def run_demo(
    out: str | Path = "out/demo",
    *,
    preset: str = "small",
    epochs: int = DEMO_EPOCHS,
    device: str = "cpu",
    progress: bool = True,
) -> DemoResult:
    """Run (or continue) the demo into ``out``; returns what it made."""
    from transloc3d.eval.evaluate import evaluate_checkpoints
    from transloc3d.train.log import read_run_log
    from transloc3d.viz.arf import show_arf
    from transloc3d.viz.curves import plot_recall_curves
    from transloc3d.viz.retrievals import show_retrievals
    from transloc3d.viz.training import plot_training_curves

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result = DemoResult(out)
    t0 = time.perf_counter()
    root = _dataset(out, preset)
    result.seconds["dataset"] = time.perf_counter() - t0
    runs = {}
    for label, model in DEMO_MODELS.items():
        t = time.perf_counter()
        runs[label] = _train(out, root, model, epochs, device, progress, preset)
        result.seconds[f"train {label}"] = time.perf_counter() - t

    t = time.perf_counter()
    _say("evaluating the trained models and their random initial weights on the test runs")
    entries = []
    for label, run in runs.items():
        entries += [(f"{label} (trained)", run / "best.pt")]
        entries += [(f"{label} (random weights)", run / "init.pt")]
    evaluation = evaluate_checkpoints(
        [p for _, p in entries], root, [DATASET], device=device, progress=progress
    )
    curves = {}
    for (label, _), ck in zip(entries, evaluation.checkpoints, strict=True):
        d = ck.datasets[DATASET]
        result.table[label] = {"ar_1": d.ar_1, "ar_1pct": d.ar_1pct}
        if d.recall_at_n is not None:
            curves[label] = d.recall_at_n
    result.seconds["evaluate"] = time.perf_counter() - t

    t = time.perf_counter()
    files = result.files
    metrics = out / "metrics.json"
    atomic_write_text(metrics, json.dumps(evaluation.to_dict(), indent=2, default=str) + "\n")
    files["metrics.json"] = "metrics of every checkpoint (AR@1, AR@1%, Recall@1..25, per pair)"
    plot_recall_curves(curves, out / "recall.png", title="Recall@N, synthetic test runs")
    files["recall.png"] = "Recall@N of the trained and random-weight models"
    logs = {label: read_run_log(run) for label, run in runs.items()}
    plot_training_curves(logs, out / "training.png", title="Training on the synthetic runs")
    files["training.png"] = "training loss and validation AR@1 per epoch of both models"
    for label, run in runs.items():
        name = f"retrievals_{DEMO_MODELS[label]}.png"
        show_retrievals(run / "best.pt", root, DATASET, out / name, device=device)
        files[name] = f"{label}: queries and their top 4 (green: same place, red: another)"
    show_arf(runs["TransLoc3D"] / "best.pt", out / "arf.png", root=root, dataset=DATASET)
    files["arf.png"] = "TransLoc3D's ARF: which receptive field dominates at each voxel"
    result.seconds["pictures"] = time.perf_counter() - t

    table = result.table_text()
    command = demo_command(out, preset, epochs, device)
    files["results.md"] = "the comparison table (this run's numbers and the command)"
    atomic_write_text(
        out / "results.md",
        f"# transloc3d demo\n\nCommand: `{command}`; test set: the {preset} synthetic "
        f"benchmark's {DATASET} test runs, averaged over the ordered (database, query) run "
        "pairs.\n\n```text\n" + table + "\n```\n",
    )
    for label in runs:
        files[f"runs/{DEMO_MODELS[label]}/"] = (
            f"{label}'s run: config.yaml, log.jsonl, init.pt, last.pt, best.pt, tensorboard/"
        )
    files["data/"] = f"the {preset} synthetic benchmark (PointNetVLAD layout)"
    files["results.json"] = "the table, the seconds each stage took and this list, as JSON"
    files["INDEX.md"] = "this list"
    index = ["# What the demo wrote", ""]
    index += [f"- `{name}`: {what}" for name, what in files.items()]
    atomic_write_text(out / "INDEX.md", "\n".join(index) + "\n")
    result.seconds["total"] = time.perf_counter() - t0
    atomic_write_text(
        out / "results.json",
        json.dumps(
            {
                "command": command,
                "epochs": epochs,
                "table": result.table,
                "seconds": result.seconds,
                "files": files,
            },
            indent=2,
        )
        + "\n",
    )
    return result
