"""Place-database benchmark: build time, memory and single-query latency of the exact and the
approximate faiss indexes (transloc3d.retrieval.PlaceIndex) against the database size.

    python benchmarks/retrieval.py --checkpoint CKPT --root DIR [--dataset synthetic]
        [--sizes 1000 10000 100000 1000000] [--kinds flat ivf hnsw] [--out FILE]

Descriptors (256-d) are drawn to look like a model's: clustered by place, with the shape of a
checkpoint's descriptors (``--checkpoint CKPT --root DIR``). On that benchmark's test set,
places are run 0's submaps together with each other run's nearest submap within
``--place-radius`` m; from the checkpoint's descriptors of them come the place-centre
covariance (bias of sample means removed) and the within-place covariance. Centres are drawn as
mean + V_c diag(sqrt(l_c)) z and every database entry and query as its centre +
V_w diag(sqrt(l_w)) z (z ~ N(0, I); V, l: eigenvectors and eigenvalues; the spectra past the
part a few dozen places can estimate are extended by a power law fitted to it). The
within-place spread is rho = sqrt(tr S_within / tr S_centres) (``--rho`` rescales it).
``--per-place`` entries per place; queries are fresh draws of random places (revisits that
are not in the database). ``--shape isotropic`` draws centres N(0, I) and members
centre + rho N(0, I) in all 256 dimensions instead: a stress case, far harder for approximate
search than real descriptors, whose variance spreads over a few dimensions (the participation
ratios are recorded).

Per size and kind: build time (train + add), the resident-memory peak the build adds, the
serialised index size, the single-query latency (one query at a time, ``--latency-queries`` of
them, median / p95 / mean) and the top-1 agreement with the exact index on
``--eval-queries`` queries. Approximate indexes pick their search effort (IVF nprobe, HNSW
efSearch) as the smallest value of a sweep that reaches ``--target`` agreement on separate
tuning queries. faiss runs on every CPU (``faiss.omp_set_num_threads``).
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, _proc_status_kib, environment, write_json  # noqa: E402

NPROBES = (1, 2, 4, 8, 16, 32, 64, 128, 256)
EF_SEARCHES = (16, 32, 64, 128, 256, 512)


# --- the within-place spread of a model's descriptors ------------------------------------------


def extend_spectrum(eigenvalues: np.ndarray, usable: int) -> np.ndarray:
    """Eigenvalues (descending) with those past the first ``usable`` replaced by a power law
    fitted to the first ``usable``: a sample of a few dozen places estimates only the leading
    part of a 256-d spectrum, and the trailing sample eigenvalues are biased towards 0."""
    lam = np.clip(np.sort(np.asarray(eigenvalues, dtype=np.float64))[::-1], 0, None)
    k = max(2, min(usable, int((lam > 0).sum())))
    i = np.arange(1, k + 1)
    slope, intercept = np.polyfit(np.log(i), np.log(lam[:k]), 1)
    out = lam.copy()
    out[k:] = np.exp(intercept + min(slope, 0.0) * np.log(np.arange(k + 1, len(lam) + 1)))
    return out


def _eig(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lam, vec = np.linalg.eigh(cov)
    return lam[::-1], vec[:, ::-1]


def participation(lam: np.ndarray) -> float:
    """(sum l)^2 / sum l^2: the number of dimensions the variance effectively spreads over."""
    lam = np.clip(lam, 0, None)
    return float(lam.sum() ** 2 / (lam**2).sum())


def measure_spread(checkpoint: Path, root: Path, dataset: str, radius: float):
    """(summary, shape) of a checkpoint's descriptors on a test set: the within-place and
    place-centre covariances, their spectra and rho = sqrt(tr S_within / tr S_centres)."""
    import torch

    from transloc3d.data.benchmark.protocol import build_test_sets
    from transloc3d.eval.evaluate import resolve_test_sets, set_descriptors
    from transloc3d.eval.metrics import evaluate_sets
    from transloc3d.models.checkpoint import read_checkpoint

    torch.set_num_threads(os.cpu_count() or 1)
    ckpt = read_checkpoint(checkpoint)
    name = resolve_test_sets(root, [dataset])[0]
    sets = build_test_sets(root, name)
    desc, _, _ = set_descriptors(ckpt.build_model(), sets, ckpt.hash, progress=True)
    recall = evaluate_sets(sets, desc)  # how well this model tells the places apart
    desc = [d.astype(np.float64) for d in desc]
    ref = sets.db_positions[0]
    members = [[desc[0][i]] for i in range(len(ref))]
    for r in range(1, len(desc)):
        pos = sets.db_positions[r]
        for i, p in enumerate(ref):
            dist = np.linalg.norm(pos - p, axis=1)
            j = int(np.argmin(dist))
            if dist[j] <= radius:
                members[i].append(desc[r][j])
    places = [np.stack(m) for m in members if len(m) >= 2]
    if len(places) < 3:
        raise ValueError(f"{root}: only {len(places)} places seen in two runs or more")
    dim = desc[0].shape[1]
    sizes = np.array([len(m) for m in places])
    means = np.stack([m.mean(0) for m in places])
    dev = np.concatenate([m - m.mean(0) for m in places])
    dof = int(sizes.sum() - len(places))
    cov_w = dev.T @ dev / dof
    # A sample mean of m members carries S_within / m of noise on top of the centres' spread.
    cov_c = np.cov(means.T) - cov_w * float(np.mean(1.0 / sizes))
    lam_w, vec_w = _eig(cov_w)
    lam_c, vec_c = _eig(cov_c)
    if np.clip(lam_c, 0, None).sum() <= 0:
        raise ValueError(
            f"{checkpoint}: place centres spread no more than their members (the model does not "
            "tell these places apart): no rho to measure"
        )
    ext_w = extend_spectrum(lam_w, min(dim, dof // 2))
    ext_c = extend_spectrum(lam_c, (len(places) - 1) // 2)
    measured_rho = float(np.sqrt(lam_w.clip(0).sum() / lam_c.clip(0).sum()))
    summary = {
        "checkpoint": str(checkpoint),
        "checkpoint_hash": ckpt.hash,
        "model": ckpt.model_config.to_dict().get("name"),
        "trained_epochs": ckpt.epoch,
        "trained_steps": ckpt.step,
        "ar_1": recall.ar_1,
        "ar_1pct": recall.ar_1pct,
        "root": str(root),
        "test_set": name,
        "place_radius_m": radius,
        "places": len(places),
        "members_mean": float(sizes.mean()),
        "descriptor_size": dim,
        "rho_measured": measured_rho,
        "rho": float(np.sqrt(ext_w.sum() / ext_c.sum())),
        # In the words: the RMS distance of a descriptor to its place centre over the
        # RMS distance between two place centres, sqrt(tr S_w) / sqrt(2 tr S_c).
        "spread_over_centre_distance": float(np.sqrt(ext_w.sum() / ext_c.sum() / 2)),
        "participation_ratio_centres": participation(lam_c),
        "participation_ratio_within": participation(lam_w),
        "spectrum_centres": ext_c.tolist(),
        "spectrum_within": ext_w.tolist(),
        "spectrum_usable": {"centres": (len(places) - 1) // 2, "within": min(dim, dof // 2)},
    }
    shape = {
        "mean": np.concatenate(desc).mean(0),
        "centres": (vec_c, np.sqrt(ext_c)),
        "within": (vec_w, np.sqrt(ext_w)),
    }
    return summary, shape


# --- descriptors --------------------------------------------------------------------------------


class Generator:
    """Clustered descriptors (float32): place centres and, around each, its members.

    ``shape`` None: isotropic, centres N(0, I) and members centre + rho N(0, I). Otherwise
    the measured covariances: centres mean + V_c diag(s_c) z, members centre + V_w diag(s_w) z
    (``rho`` rescales s_w when it differs from the measured one).
    """

    def __init__(self, places: int, dim: int, rho: float, seed: int, shape: dict | None = None):
        self.rng = np.random.default_rng(seed)
        self.dim, self.rho, self.shape = dim, rho, shape
        z = self.rng.standard_normal((places, dim), dtype=np.float32)
        if shape is None:
            self.centres = z
            self.noise_map = None
        else:
            vec_c, s_c = shape["centres"]
            vec_w, s_w = shape["within"]
            if len(s_c) != dim:
                raise ValueError(f"the measured descriptors are {len(s_c)}-d, not {dim}-d")
            scale = rho / float(np.sqrt((s_w**2).sum() / (s_c**2).sum()))
            basis_c = (vec_c * s_c).T.astype(np.float32)
            self.centres = shape["mean"].astype(np.float32) + z @ basis_c
            self.noise_map = (vec_w * (s_w * scale)).T.astype(np.float32)

    def members(self, place: np.ndarray) -> np.ndarray:
        out = np.empty((len(place), self.dim), dtype=np.float32)
        for s in range(0, len(place), 100_000):
            chunk = place[s : s + 100_000]
            z = self.rng.standard_normal((len(chunk), self.dim), dtype=np.float32)
            noise = np.float32(self.rho) * z if self.noise_map is None else z @ self.noise_map
            out[s : s + len(chunk)] = self.centres[chunk] + noise
        return out


# --- measurements -------------------------------------------------------------------------------


def rss_mib() -> float:
    return (_proc_status_kib("VmRSS") or 0) / 1024


def timed_build(build):
    """(result, seconds, peak resident MiB added) of build()."""
    gc.collect()
    try:
        Path("/proc/self/clear_refs").write_text("5")  # resets the high-water mark (Linux)
    except OSError:
        pass
    before = rss_mib()
    start = time.perf_counter()
    out = build()
    seconds = time.perf_counter() - start
    peak = (_proc_status_kib("VmHWM") or 0) / 1024
    return out, seconds, max(peak - before, 0.0)


def _latency_at(index, queries: np.ndarray) -> dict:
    for q in queries[:5]:
        index.search(q[None], 5)
    times = []
    for q in queries:
        t = time.perf_counter()
        index.search(q[None], 5)
        times.append(time.perf_counter() - t)
    ms = np.array(times) * 1e3
    return {
        "median_ms": float(np.median(ms)),
        "p95_ms": float(np.percentile(ms, 95)),
        "mean_ms": float(ms.mean()),
        "queries_per_s": float(1e3 / ms.mean()),
    }


def latency(index, queries: np.ndarray, threads: int) -> dict:
    """Single-query latency (one query at a time, PlaceIndex.search, top 5) on one thread and
    on ``threads``; the better mean is the index's figure. One query gives OpenMP little to
    share, and on a busy host its threads wait for each other: the exact index ran 1 ms per
    10^4-entry query on one thread and 15 ms on two."""
    import faiss

    runs = {}
    for t in sorted({1, threads}):
        faiss.omp_set_num_threads(t)
        runs[f"threads_{t}"] = _latency_at(index, queries)
    faiss.omp_set_num_threads(threads)
    best = min(runs, key=lambda k: runs[k]["mean_ms"])
    return {"queries": len(queries), **runs[best], "best_of": best, "runs": runs}


def agreement(index, queries: np.ndarray, truth: np.ndarray) -> float:
    return float((index.search(queries, 1)[1][:, 0] == truth).mean())


def run_size(n: int, kinds: list[str], args, rho: float, shape: dict | None) -> dict:
    from transloc3d.retrieval.index import IndexSpec, PlaceIndex, default_nlist

    places = max(1, n // args.per_place)
    gen = Generator(places, args.dim, rho, args.seed + n, shape)
    place_of = np.repeat(np.arange(places), args.per_place)[:n]
    if len(place_of) < n:
        place_of = np.concatenate([place_of, gen.rng.integers(0, places, n - len(place_of))])
    t = time.perf_counter()
    x = gen.members(place_of)
    gen_s = time.perf_counter() - t
    pos = np.zeros((n, 2))
    q_tune = gen.members(gen.rng.integers(0, places, args.tune_queries))
    eval_places = gen.rng.integers(0, places, args.eval_queries)
    q_eval = gen.members(eval_places)
    q_lat = gen.members(gen.rng.integers(0, places, args.latency_queries))
    row = {"size": n, "places": places, "generate_s": gen_s, "kinds": {}}
    # The host is shared: its load says how much of the 2 cores the timings had.
    row["load_average_before"] = os.getloadavg()[0]
    print(f"n = {n:,}: {places:,} places, descriptors drawn in {gen_s:.1f} s", flush=True)

    def build(spec):
        return PlaceIndex.build(x, pos, model_hash="bench", checkpoint_hash="bench", spec=spec)

    flat, flat_s, flat_mem = timed_build(lambda: build(IndexSpec("flat")))
    truth_tune = flat.search(q_tune, 1)[1][:, 0]
    truth_eval = flat.search(q_eval, 1)[1][:, 0]
    # How recognisable the places are: the exact top-1 is an entry of the query's own place.
    row["exact_top1_same_place"] = float((place_of[truth_eval] == eval_places).mean())
    exact_lat = latency(flat, q_lat, args.threads)
    if "flat" in kinds:
        row["kinds"]["flat"] = {
            "build_s": flat_s,
            "build_peak_mib": flat_mem,
            "index_mib": flat.nbytes() / 2**20,
            "latency": exact_lat,
            "top1_agreement": 1.0,
        }
        print(f"  flat: built {flat_s:.2f} s, {exact_lat['median_ms']:.3f} ms/query", flush=True)
    for kind in [k for k in kinds if k != "flat"]:
        if kind == "ivf":
            nlist = args.nlist or default_nlist(n)
            spec = IndexSpec("ivf", nlist=nlist, train_size=args.train_size)
            sweep_name, sweep = "nprobe", [p for p in NPROBES if p <= nlist]
        else:
            spec = IndexSpec("hnsw", m=args.hnsw_m, ef_construction=args.ef_construction)
            sweep_name, sweep = "ef_search", list(EF_SEARCHES)
        index, build_s, mem = timed_build(lambda spec=spec: build(spec))
        tried, chosen = [], None
        for value in sweep:
            index.set_search_params(**{sweep_name: value})
            a = agreement(index, q_tune, truth_tune)
            tried.append({sweep_name: value, "top1_agreement_tuning": a})
            if a >= args.target:
                chosen = value
                break
        chosen = chosen if chosen is not None else sweep[-1]
        index.set_search_params(**{sweep_name: chosen})
        lat = latency(index, q_lat, args.threads)
        entry = {
            "params": index.spec.params(),
            "build_s": build_s,
            "build_peak_mib": mem,
            "index_mib": index.nbytes() / 2**20,
            "sweep": tried,
            sweep_name: chosen,
            "latency": lat,
            "top1_agreement": agreement(index, q_eval, truth_eval),
            "speedup_vs_exact": exact_lat["mean_ms"] / lat["mean_ms"],
        }
        row["kinds"][kind] = entry
        print(
            f"  {kind}: built {build_s:.1f} s, {sweep_name} {chosen}, top-1 agreement "
            f"{entry['top1_agreement']:.4f}, {lat['median_ms']:.3f} ms/query "
            f"({entry['speedup_vs_exact']:.1f}x exact)",
            flush=True,
        )
        del index
        gc.collect()
    row["load_average_after"] = os.getloadavg()[0]
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, help="measure rho on this model's descriptors")
    ap.add_argument("--root", type=Path, help="benchmark root of the test set (with --checkpoint)")
    ap.add_argument("--dataset", default="synthetic", help="test set (default synthetic)")
    ap.add_argument("--place-radius", type=float, default=10.0, help="metres (default 10)")
    ap.add_argument("--rho", type=float, help="use this within-place spread instead")
    ap.add_argument(
        "--shape",
        choices=("measured", "isotropic"),
        default="measured",
        help="covariances of the checkpoint's descriptors (default) or isotropic N(0, I)",
    )
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10_000, 100_000, 1_000_000])
    ap.add_argument("--kinds", nargs="+", default=["flat", "ivf", "hnsw"])
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--per-place", type=int, default=5, help="database entries per place")
    ap.add_argument("--nlist", type=int, help="IVF lists (default ~4 sqrt(n))")
    ap.add_argument("--train-size", type=int, default=100_000, help="IVF training sample")
    ap.add_argument("--hnsw-m", type=int, default=16)
    ap.add_argument("--ef-construction", type=int, default=40)
    ap.add_argument("--target", type=float, default=0.99, help="top-1 agreement to reach")
    ap.add_argument("--tune-queries", type=int, default=1000)
    ap.add_argument("--eval-queries", type=int, default=2000)
    ap.add_argument("--latency-queries", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", type=Path, default=RESULTS / "retrieval.json")
    args = ap.parse_args(argv)

    import faiss
    import torch

    faiss.omp_set_num_threads(args.threads)
    shape = None
    if args.checkpoint and args.root:
        spread, measured = measure_spread(
            args.checkpoint, args.root, args.dataset, args.place_radius
        )
        print(
            f"rho = {spread['rho']:.4f} from {spread['places']} places of {args.dataset} "
            f"({args.checkpoint}: {spread['trained_steps']} training steps, AR@1 "
            f"{spread['ar_1']:.1f} %)",
            flush=True,
        )
        shape = measured if args.shape == "measured" else None
        if args.rho is not None:
            spread = {**spread, "rho": args.rho, "rho_source": "--rho"}
    elif args.rho is not None and args.shape == "isotropic":
        spread = {"rho": args.rho, "rho_source": "--rho"}
    else:
        ap.error(
            "give --checkpoint and --root to measure the descriptors' spread "
            "(or --rho with --shape isotropic)"
        )
    if shape is None:
        model = "place centres N(0, I); entries and queries centre + rho N(0, I)"
    else:
        model = (
            "place centres mean + V_c diag(sqrt(l_c)) z, entries and queries centre + "
            "V_w diag(sqrt(l_w)) z, z ~ N(0, I): the eigenvectors V and eigenvalues l of the "
            "checkpoint's place-centre and within-place covariances (spectra past the usable "
            "leading part extended by a power law), l_w scaled to rho"
        )
    doc = {
        "benchmark": "retrieval",
        "environment": {
            **environment(torch.device("cpu")),
            "faiss": faiss.__version__,
            "faiss_threads": args.threads,
        },
        "descriptors": {
            "shape": args.shape if shape is not None else "isotropic",
            "model": model,
            "dim": args.dim,
            "per_place": args.per_place,
            "queries": "fresh draws of random places (revisits not in the database)",
        },
        "spread": spread,
        "target_top1_agreement": args.target,
        "latency": "one query at a time, PlaceIndex.search(q, 5), after 5 warm-up queries; the "
        "better of 1 and faiss_threads OpenMP threads (by mean)",
        "sizes": [],
    }
    for n in args.sizes:
        doc["sizes"].append(run_size(n, args.kinds, args, spread["rho"], shape))
        write_json(args.out, doc)  # after every size, so that a long run keeps what it did
    print(summary(doc))
    return 0


def summary(doc: dict) -> str:
    """A table of the results, for the README."""
    lines = [
        "| entries | kind | params | build s | build peak MiB | index MiB | median ms/query | "
        "queries/s | top-1 = exact | x exact |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in doc["sizes"]:
        for kind, e in row["kinds"].items():
            params = {k: v for k, v in e.get("params", {}).items() if k not in ("seed",)}
            for k in ("nprobe", "ef_search"):
                if k in e:
                    params[k] = e[k]
            lines.append(
                f"| {row['size']:,} | {kind} | {params or ''} | {e['build_s']:.2f} | "
                f"{e['build_peak_mib']:.0f} | {e['index_mib']:.0f} | "
                f"{e['latency']['median_ms']:.3f} | {e['latency']['queries_per_s']:.0f} | "
                f"{100 * e['top1_agreement']:.2f} % | {e.get('speedup_vs_exact', 1.0):.1f} |"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
