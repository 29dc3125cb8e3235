"""Shield benchmark: query latency, per-episode rebuild time, peak memory and inertia.

For each N stored tuples, feature dim d and cluster rule:
  1. store 90% of N synthetic recovery tuples and build the clusters from scratch;
  2. run 1 + ``--episodes`` episodes that each add the remaining tuples in equal parts and
     call ``end_episode()`` (Algorithm 1, line 17). ``peak_mb`` is the tracemalloc peak over
     the fill, the initial fit and the first rebuild; ``rebuild_ms`` is the median of the
     other rebuilds, timed without tracemalloc;
  3. time ``--queries`` dangerous-state ``decide()`` calls: ``query_p50_us``/``query_p99_us``;
  4. ``inertia_ratio`` = our final clustering's inertia (with the labels the shield uses)
     / the inertia of a from-scratch sklearn ``KMeans(k, n_init=10)`` fit (k-means++, best
     of 10 seeds, same ``--max-iter``) on the same N rows; ``stale_pct`` = % of rows whose
     label is not their nearest centre among the centres in use; both null for brute force.
     At N = 1e6 that reference costs too much: ``--reference-n-init 1`` and
     ``--reference-max-iter M`` make it one seeding and at most M Lloyd iterations (the
     JSON row records both as ``reference``).
Features are a 64-component Gaussian mixture (or the first N rows of ``--features FILE``,
an .npz with a ``features`` array, e.g. a saved shield buffer), actions Discrete(8),
rewards N(0, 1).

Usage: python bench/shield_bench.py [--sizes 1000 10000 100000] [--dims 16 64] [--rules ...]
(also ``safeplan bench-shield``, with a small default grid). The issue 14 row at 1e6:
python bench/shield_bench.py --sizes 1000000 --dims 64 --rules sqrt --max-iter 20 \
    --reference-n-init 1 --reference-max-iter 20
Prints a table, then one JSON line {"rows": [...]} as the last line.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import tracemalloc
import warnings

import numpy as np
from sklearn.cluster import KMeans
from sklearn.exceptions import ConvergenceWarning

from . import CLUSTER_RULES, DiscreteActions, SafetyShield, ShieldConfig, n_clusters_for
from .clustering import nearest_centers


def synthetic_tuples(n: int, dim: int, rng: np.random.Generator):
    means = rng.normal(scale=3.0, size=(64, dim))
    features = (means[rng.integers(0, 64, n)] + rng.normal(size=(n, dim))).astype(np.float32)
    return features, rng.integers(0, 8, n).astype(np.float64)[:, None], rng.normal(size=n)


def run_case(n: int, dim: int, rule: str, episodes: int, queries: int, reference: bool, seed: int,
             max_iter: int = ShieldConfig.max_iter, refit_rows: int = ShieldConfig.refit_rows,
             real_features: np.ndarray | None = None, reference_n_init: int = 10,
             reference_max_iter: int | None = None) -> dict:
    rng = np.random.default_rng(seed)
    features, actions, rewards = synthetic_tuples(n, dim, rng)
    if real_features is not None:
        features = np.ascontiguousarray(real_features[:n], dtype=np.float32)
    query_features = features[rng.integers(0, n, queries)] + rng.normal(scale=0.3, size=(queries, dim)).astype(np.float32)
    query_actions = rng.integers(0, 8, queries)
    tracemalloc.start()
    shield = SafetyShield(dim, DiscreteActions(8), ShieldConfig(cluster_rule=rule, seed=seed, max_iter=max_iter, refit_rows=refit_rows))
    first = int(0.9 * n)
    shield.buffer.extend(features[:first], actions[:first], rewards[:first])
    start = time.perf_counter()
    shield.end_episode()
    initial_fit_ms = (time.perf_counter() - start) * 1e3
    rebuild_ms = []
    for episode, part in enumerate(np.array_split(np.arange(first, n), episodes + 1)):
        shield.buffer.extend(features[part], actions[part], rewards[part])
        start = time.perf_counter()
        shield.end_episode()
        if episode == 0:  # the traced episode: memory only; tracemalloc slows every allocation
            peak_mb = tracemalloc.get_traced_memory()[1] / 2**20
            tracemalloc.stop()
        else:
            rebuild_ms.append((time.perf_counter() - start) * 1e3)
    latencies = np.empty(queries)
    for i in range(queries):
        start = time.perf_counter_ns()
        shield.decide(int(query_actions[i]), query_features[i], 0.9)
        latencies[i] = (time.perf_counter_ns() - start) / 1e3
    inertia_ratio = stale_pct = reference_spec = None
    if CLUSTER_RULES[rule] is not None:
        clusters = shield._clusters
        nearest = nearest_centers(features, clusters.cluster_centers_, clusters._sq_norms)
        stale_pct = round(100.0 * float(np.mean(nearest != clusters.labels_)), 2)
    if reference and CLUSTER_RULES[rule] is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            reference_iter = max_iter if reference_max_iter is None else reference_max_iter
            scratch = KMeans(n_clusters_for(n, rule), n_init=reference_n_init, max_iter=reference_iter,
                             random_state=seed).fit(features)
        inertia_ratio = round(shield._clusters.inertia(features) / scratch.inertia_, 4)
        reference_spec = {"n_init": reference_n_init, "max_iter": reference_iter, "n_iter": int(scratch.n_iter_)}
    return {"n": n, "dim": dim, "rule": rule, "clusters": shield.n_clusters,
            "query_p50_us": round(float(np.percentile(latencies, 50)), 1),
            "query_p99_us": round(float(np.percentile(latencies, 99)), 1),
            "rebuild_ms": round(float(np.median(rebuild_ms)), 2), "rebuild_max_ms": round(max(rebuild_ms), 2),
            "initial_fit_ms": round(initial_fit_ms, 1), "inertia_ratio": inertia_ratio, "stale_pct": stale_pct, "peak_mb": round(peak_mb, 1),
            "reference": reference_spec}


def main(argv=None, prog=None, default_sizes=(1000, 10000, 100000)) -> int:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=list(default_sizes))
    parser.add_argument("--dims", type=int, nargs="+", default=[16, 64])
    parser.add_argument("--rules", nargs="+", default=list(CLUSTER_RULES), choices=list(CLUSTER_RULES))
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--queries", type=int, default=3000)
    parser.add_argument("--no-reference", action="store_true", help="skip the from-scratch KMeans(n_init=10) fit")
    parser.add_argument("--reference-n-init", type=int, default=10,
                        help="seedings of the from-scratch reference KMeans (1 at N = 1e6, where 10 costs too much)")
    parser.add_argument("--reference-max-iter", type=int, default=None,
                        help="Lloyd iterations of the reference fit (default: --max-iter)")
    parser.add_argument("--features", help=".npz with a (rows, d) 'features' array to cluster instead of the mixture "
                                           "(--dims is then ignored; sizes above rows are skipped)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-iter", type=int, default=ShieldConfig.max_iter,
                        help="Lloyd iterations of the initial and the reference fit (lower it for N**0.8 at 1e5)")
    parser.add_argument("--refit-rows", type=int, default=ShieldConfig.refit_rows,
                        help="ShieldConfig.refit_rows; set it above N to time full warm-started refits instead")
    args = parser.parse_args(argv)
    real = None
    if args.features:
        with np.load(args.features) as data:
            real = np.asarray(data["features"], dtype=np.float32)
        if real.ndim != 2 or real.shape[0] == 0:
            parser.error(f"--features {args.features}: need a non-empty (rows, d) 'features' array, got {real.shape}")
        args.sizes, args.dims = [n for n in args.sizes if n <= real.shape[0]], [real.shape[1]]
    cases = [(n, d, r) for n in args.sizes for d in args.dims for r in args.rules]
    header = f"{'n':>7} {'dim':>4} {'rule':>11} {'k':>6} {'q_p50_us':>9} {'q_p99_us':>9} {'rebuild_ms':>10} {'rb_max_ms':>9} {'init_ms':>9} {'inertia':>8} {'stale%':>6} {'peak_mb':>8}"
    print(header, flush=True)
    rows = []
    for i, (n, dim, rule) in enumerate(cases, 1):
        print(f"[{i}/{len(cases)}] n={n} dim={dim} rule={rule} ...", file=sys.stderr, flush=True)
        row = run_case(n, dim, rule, args.episodes, args.queries, not args.no_reference, args.seed, args.max_iter,
                       args.refit_rows, real, args.reference_n_init, args.reference_max_iter)
        rows.append(row)
        ratio = "-" if row["inertia_ratio"] is None else f"{row['inertia_ratio']:.4f}"
        stale = "-" if row["stale_pct"] is None else f"{row['stale_pct']:.2f}"
        print(f"{n:>7} {dim:>4} {rule:>11} {row['clusters']:>6} {row['query_p50_us']:>9} {row['query_p99_us']:>9} "
              f"{row['rebuild_ms']:>10} {row['rebuild_max_ms']:>9} {row['initial_fit_ms']:>9} {ratio:>8} {stale:>6} {row['peak_mb']:>8}", flush=True)
    print(json.dumps({"rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
