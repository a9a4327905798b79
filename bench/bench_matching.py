"""Cost of the mutual nearest-neighbour matcher against the hardware's limit, a bare product of the same shapes.

For one query of ``--keypoints`` descriptors (``--dim``-d) and ``--views`` reference views of as many, on
``--threads`` torch threads (default 1), per pair:

- ``torch.mm``: the similarity product alone, (N0, D) x (D, N1): what any matcher must pay at least;
- ``old``: the matcher before the mutual check was rewritten (:func:`matchers.reference_nearest_neighbor`: topk
  of the rows, then topk over the columns of the row-major product, a strided reduction);
- ``new``: :class:`matchers.NearestNeighbor` as ``match_features`` calls it (the query's data built once, one
  model call per view).

The three run interleaved, view by view, for ``--repeats`` rounds (one warm-up pair first); each round gives a
mean per pair, the table shows the median and the best round. "share" is bare product / matcher: the fraction of
the machine's product throughput the matcher reaches, for one product, and for the two products a mutual check
costs when it is done as two row-wise passes (sim and sim^T). Every pair's ``matches0`` and float16 scores of
``new`` are checked equal to ``old``'s. Descriptors are seeded Gaussians (``--seed``), with ``--duplicates`` of
each image's descriptors copies of others (ties, as projected keypoints give).

    python -m bench.bench_matching [--keypoints 4096] [--dim 64] [--views 40] [--repeats 3] [--threads 1]
        [--ratio 0.8] [--duplicates 0.02]

Timings on a shared CPU are noisy (the load average is printed): compare the rows of one run only.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
import torch.nn.functional as F

from hloc_rendernet.teachers.matchers import NearestNeighbor, reference_nearest_neighbor


def descriptors(g: torch.Generator, n: int, dim: int, duplicates: float) -> torch.Tensor:
    """(1, dim, n) seeded Gaussian descriptors, a share ``duplicates`` of them copies of others."""
    d = torch.randn(1, dim, n, generator=g)
    k = int(round(duplicates * n))
    if k:
        src, dst = torch.randperm(n, generator=g)[:2 * k].view(2, k)
        d[..., dst] = d[..., src]
    return d


def old_matcher(conf: dict, d0: torch.Tensor, d1: torch.Tensor) -> dict:
    """NearestNeighbor._forward before the rewrite (per pair, both directions by topk)."""
    sim = torch.einsum("bdn,bdm->bnm", F.normalize(d0.float(), dim=1), F.normalize(d1.float(), dim=1))
    m0, s0 = reference_nearest_neighbor(sim, conf["ratio_threshold"], conf["distance_threshold"],
                                        conf["do_mutual_check"])
    return {"matches0": m0, "matching_scores0": torch.where(m0 >= 0, (s0 + 1) / 2, 0.0)}


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def run(keypoints: int, dim: int, views: int, repeats: int, threads: int, ratio: float | None,
        duplicates: float, seed: int) -> dict:
    """{method: [mean seconds per pair of each round]}; raises if new and old differ on a pair."""
    torch.set_num_threads(threads)
    g = torch.Generator().manual_seed(seed)
    d0 = descriptors(g, keypoints, dim, duplicates)
    refs = [descriptors(g, keypoints, dim, duplicates) for _ in range(views)]
    model = NearestNeighbor({"ratio_threshold": ratio}).eval()
    conf = model.conf
    a = F.normalize(d0, dim=1)[0].T.contiguous()
    bs = [F.normalize(d, dim=1)[0] for d in refs]
    data0 = {"descriptors0": d0}
    times = {"torch.mm": [], "old": [], "new": []}
    with torch.no_grad():
        torch.mm(a, bs[0]), old_matcher(conf, d0, refs[0]), model({**data0, "descriptors1": refs[0]})  # warm-up
        for _ in range(repeats):
            acc = dict.fromkeys(times, 0.0)
            for b, d1 in zip(bs, refs):
                acc["torch.mm"] += timed(lambda: torch.mm(a, b))[0]
                t, old = timed(lambda: old_matcher(conf, d0, d1))
                acc["old"] += t
                t, new = timed(lambda: model({**data0, "descriptors1": d1}))
                acc["new"] += t
                if not (torch.equal(new["matches0"], old["matches0"])
                        and torch.equal(new["matching_scores0"].half(), old["matching_scores0"].half())):
                    raise AssertionError("the new matcher's output differs from the old one's")
            for k in times:
                times[k].append(acc[k] / views)
    return times


def table(times: dict) -> str:
    bare = statistics.median(times["torch.mm"])
    rows = ["| method | ms per pair (median of rounds) | best round | share of 1 product | share of 2 products |",
            "|---|---:|---:|---:|---:|"]
    for k, v in times.items():
        med = statistics.median(v)
        rows.append(f"| {k} | {med * 1e3:.1f} | {min(v) * 1e3:.1f} | {bare / med:.2f} | {2 * bare / med:.2f} |")
    return "\n".join(rows)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keypoints", type=int, default=4096)
    parser.add_argument("--dim", type=int, default=64)
    parser.add_argument("--views", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--ratio", type=float, default=None, help="ratio test of the matcher (NN-ratio: 0.8)")
    parser.add_argument("--duplicates", type=float, default=0.0, help="share of duplicated descriptors")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    times = run(args.keypoints, args.dim, args.views, args.repeats, args.threads, args.ratio, args.duplicates,
                args.seed)
    print(f"N0 = N1 = {args.keypoints}, D = {args.dim}, {args.views} views x {args.repeats} rounds, "
          f"{args.threads} thread(s), ratio {args.ratio}, duplicates {args.duplicates}; torch {torch.__version__}, "
          f"{torch.backends.cpu.get_cpu_capability()}; load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores. new == old on every pair.\n")
    print(table(times))
    return times


if __name__ == "__main__":
    main()
