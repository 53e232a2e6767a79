"""Two processes on gloo against one process on the global batch."""

from __future__ import annotations

import socket

import pytest
import torch
import torch.multiprocessing as mp

from transloc3d.train.distributed import SyncBatchNorm1d, convert_sync_batchnorm

from .conftest import tiny_config
from .ddp_worker import one_step

TINY_TRANSLOC = {
    "name": "transloc3d",
    "voxel_size": 0.05,
    "channels": 8,
    "memory_sizes": [8],
    "attention_layers": 1,
    "feature_size": 16,
    "clusters": 4,
    "output_dim": 8,
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(cfg, tmp_path, world, name):
    result = tmp_path / f"{name}.pt"
    args = (world, _free_port(), cfg, str(tmp_path / name), str(result))
    if world == 1:
        one_step(0, *args)
    else:
        mp.spawn(one_step, args=args, nprocs=world, join=True)
    return torch.load(result, weights_only=True)


def _max_rel(a, b):
    """The largest relative difference over the parameters whose gradient is not ~0 (a bias
    before a BatchNorm or a softmax has a zero gradient up to float32 rounding)."""
    return max(float((a[k] - b[k]).norm() / a[k].norm()) for k in a if a[k].norm() > 1e-4)


@pytest.mark.parametrize("model", ["minkloc3d", "transloc3d"])
def test_two_gloo_processes_equal_one_process(tiny_root, tmp_path, model):
    sections = {"optim": {"name": "sgd", "lr": 1e-3}, "sampler": {"batch_size": 10}}
    if model == "transloc3d":
        sections["model"] = TINY_TRANSLOC
    cfg = tiny_config(tiny_root, **sections)
    single = _run(cfg, tmp_path, 1, "single")
    double = _run(cfg, tmp_path, 2, "ddp")
    assert single["batch"] == double["batch"] == 10  # 5 clouds per rank
    # float32 sums in another order: 1.2e-5 measured on an AMD EPYC host, so not 1e-5.
    assert double["loss"] == pytest.approx(single["loss"], rel=1e-4)
    assert single["grads"].keys() == double["grads"].keys()
    # float32 sums in another order: measured 1-4e-5.
    assert _max_rel(single["grads"], double["grads"]) < 2e-4
    total = float(torch.cat([g.flatten() for g in single["grads"].values()]).norm())
    for k, g in single["grads"].items():
        assert float((g - double["grads"][k]).norm()) <= 2e-4 * float(g.norm()) + 1e-6 * total, k
    # Without synchronised BatchNorm each rank normalises its own 5 clouds: another loss.
    off = cfg.replace(["distributed.sync_bn=false"])
    unsynced = _run(off, tmp_path, 2, "unsynced")
    assert _max_rel(single["grads"], unsynced["grads"]) > 1e-3
    assert unsynced["loss"] != pytest.approx(single["loss"], rel=1e-4)


def test_convert_sync_batchnorm_keeps_parameters_and_buffers():
    from transloc3d.models import build_model

    model = build_model(TINY_TRANSLOC)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.uniform_()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    convert_sync_batchnorm(model)
    assert not [m for m in model.modules() if type(m) is torch.nn.BatchNorm1d]
    assert [m for m in model.modules() if isinstance(m, SyncBatchNorm1d)]
    after = model.state_dict()
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before)
    # Without a process group it is plain BatchNorm1d.
    x = torch.randn(50, 8)
    bn = torch.nn.BatchNorm1d(8)
    sync = SyncBatchNorm1d(8)
    assert torch.allclose(bn(x), sync(x))
    assert torch.allclose(bn.running_var, sync.running_var)
