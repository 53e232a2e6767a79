"""FLOP counting against brute-force pair counts, and the model-info command."""

from __future__ import annotations

import json

import torch
from torch import nn

from tests.models.helpers import TINY, random_sparse
from transloc3d.cli import main
from transloc3d.models import build_model, count_flops, count_parameters
from transloc3d.models.info import synthetic_cloud
from transloc3d.sparse import Linear, SparseConv3d, collate, quantize


def _neighbour_pairs(coords: torch.Tensor, reach: int) -> int:
    """Ordered (voxel, voxel) pairs of one batch within a (2 reach + 1)^3 cube, brute force."""
    c = coords.long()
    same = c[:, None, 0] == c[None, :, 0]
    near = ((c[:, None, 1:] - c[None, :, 1:]).abs() <= reach).all(-1)
    return int((same & near).sum())


def test_conv_and_linear_flops_match_bruteforce():
    x = random_sparse(0, channels=3).to(torch.float32)
    net = nn.Sequential(SparseConv3d(3, 5, 3), SparseConv3d(5, 4, 5), Linear(4, 7))
    flops = count_flops(net, x, depth=1)
    n = len(x)
    assert flops["0"] == 2 * 3 * 5 * _neighbour_pairs(x.coords, 1)
    assert flops["1"] == 2 * 5 * 4 * _neighbour_pairs(x.coords, 2)
    assert flops["2"] == 2 * 4 * 7 * n
    assert flops["total"] == flops["0"] + flops["1"] + flops["2"]


def test_count_flops_keeps_the_mode_and_bn_stats():
    model = build_model(TINY["transloc3d"]).train()
    bn = model.stem[0][1].module
    before = bn.running_mean.clone()
    x = synthetic_cloud(300, voxel_size=0.05)
    count_flops(model, collate([x], 0.05)[0])
    assert model.training
    torch.testing.assert_close(bn.running_mean, before)


def test_count_flops_counts_whole_batches_through_eval_chunking():
    model = build_model(TINY["transloc3d"])
    clouds = [synthetic_cloud(200 + 50 * s, voxel_size=0.05, seed=s) for s in range(4)]
    x = collate(clouds, 0.05)[0]
    pooling = model.pooling
    kd = pooling.clusters * pooling.feature_size
    per_cloud = [count_flops(model, collate([c], 0.05)[0])["pooling"] for c in clouds]
    model.eval_chunk_voxels = 250  # one cloud per group
    flops = count_flops(model, x)
    assert model.eval_chunk_voxels == 250
    # The head (projection and gating) counted once per cloud, as alone.
    assert flops["pooling"] == sum(per_cloud)
    assert flops["pooling"] > 2 * len(clouds) * kd * pooling.output_dim
    del model.eval_chunk_voxels
    assert count_flops(model, x) == flops
    assert "eval_chunk_voxels" not in model.__dict__


def test_synthetic_cloud_has_exactly_the_voxels():
    for voxels in (1, 500, 3500):
        pts = synthetic_cloud(voxels, seed=voxels)
        assert quantize(pts, 0.01)[0].shape[0] == voxels
        assert bool((pts >= -1).all() and (pts <= 1).all())


def test_model_info_json(capsys, tmp_path):
    path = tmp_path / "tiny.yaml"
    build_model(TINY["minkloc3d"]).config.to_yaml(path)
    assert main(["model-info", str(path), "--json", "--voxels", "400"]) == 0
    info = json.loads(capsys.readouterr().out)
    model = build_model(path)
    assert info["parameters"] == count_parameters(model)["total"]
    assert sum(info["parameters_per_module"].values()) == info["parameters"]
    assert info["descriptor_size"] == 32 and info["voxels_per_cloud"] == 400
    assert info["flops_per_cloud"] == sum(info["flops_per_module"].values()) > 0


def test_model_info_text_and_real_cloud(capsys, tmp_path):
    cloud = tmp_path / "c.bin"
    synthetic_cloud(800, voxel_size=0.05).numpy().tofile(cloud)
    path = tmp_path / "tiny.yaml"
    build_model(TINY["transloc3d"]).config.to_yaml(path)
    assert main(["model-info", str(path), "--cloud", str(cloud), "--depth", "2"]) == 0
    out = capsys.readouterr().out
    assert "parameters" in out and "transformer.layers" in out and "1 cloud file" in out


def test_model_info_user_errors(capsys, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: minkloc3d\nplanez: [1]\n")
    assert main(["model-info", str(bad)]) == 2
    assert "unknown key 'planez'" in capsys.readouterr().err
    assert main(["model-info", str(tmp_path / "nope.yaml")]) == 2
    assert "no model config file" in capsys.readouterr().err
    assert main(["model-info", "minkloc3d", "--cloud", str(tmp_path / "x.bin")]) == 2
    assert "no such cloud file" in capsys.readouterr().err
