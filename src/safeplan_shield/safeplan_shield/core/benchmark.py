"""Shield benchmark: query latency, per-episode rebuild time, peak memory and inertia.

For each N stored tuples, feature dim d and cluster rule:
  1. store 90% of N synthetic recovery tuples and build the clusters from scratch;
  2. run 1 + ``--episodes`` episodes that each add the remaining tuples in equal parts and
     call ``end_episode()`` (Algorithm 1, line 17). ``peak_mb`` is the tracemalloc peak over
     the fill, the initial fit and the first rebuild; ``rebuild_ms`` is the median of the
     other rebuilds, timed without tracemalloc;
  3. time ``--queries`` dangerous-state ``decide()`` calls: ``query_p50_us``/``query_p99_us``,
     and in the same loop, alternately with them, the least work a query must do
     (``query_floor``: one float32 product of b_t with the shield's live centres, its
     argmin, the lookup of that cluster's candidates): ``floor_p50_us``/``floor_p99_us``,
     and ``floor_ratio`` = query p99 / floor p99 (issue 21's target: <= 2). Then
     ``--queries`` ``decide_batch()`` calls over ``--batch`` K copies (streams 0..K-1),
     alternately with the batched floor: ``batch_p50_us``/``batch_p99_us`` and
     ``batch_floor_p99_us`` per copy (call time / K), ``batch_ratio`` = batch p99 per copy /
     floor p99 of one query. Floors are null for brute force. ``stalls_per_s`` and
     ``stall_us``: the machine's own pauses over 10 us (``machine_stalls``, read right after):
     a call longer than ~1% of the time between them has them in its p99;
  4. ``inertia_ratio`` = our final clustering's inertia (with the labels the shield uses)
     / the inertia of a from-scratch sklearn ``KMeans(k)`` fit (k-means++, ``random_state``
     = ``--seed``) on the same N rows; ``stale_pct`` = % of rows whose label is not their
     nearest centre among the centres in use; both null for brute force. The reference is
     ``n_init=10`` (best of 10 seedings, ``--max-iter`` iterations) wherever that costs at
     most ``REFERENCE_BUDGET_FLOPS`` (``reference_flops``: up to N = 1e5 at d = 64 with the
     sqrt rule), else one seeding of at most 20 iterations. ``--reference-n-init`` and
     ``--reference-max-iter`` set it; ``reference_used`` in each row says which reference
     it was, and ``reference`` records n_init, max_iter, the iterations run and its seconds.
Features are a 64-component Gaussian mixture (or the first N rows of ``--features FILE``,
an .npz with a ``features`` array, e.g. a saved shield buffer), actions Discrete(8),
rewards N(0, 1).

Usage: python bench/shield_bench.py [--sizes 1000 10000 100000] [--dims 16 64] [--rules ...]
(also ``safeplan bench-shield``, with a small default grid). Issue 21's rows:
python bench/shield_bench.py --sizes 100000 1000000 --dims 64 --rules sqrt --max-iter 20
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

from .. import CLUSTER_RULES, DiscreteActions, SafetyShield, ShieldConfig, n_clusters_for
from .clustering import nearest_centers
from .batching import single_thread_product


def synthetic_tuples(n: int, dim: int, rng: np.random.Generator):
    means = rng.normal(scale=3.0, size=(64, dim))
    features = (means[rng.integers(0, 64, n)] + rng.normal(size=(n, dim))).astype(np.float32)
    return features, rng.integers(0, 8, n).astype(np.float64)[:, None], rng.normal(size=n)


def run_case(n: int, dim: int, rule: str, episodes: int, queries: int, reference: bool, seed: int,
             max_iter: int = ShieldConfig.max_iter, refit_rows: int = ShieldConfig.refit_rows,
             real_features: np.ndarray | None = None, reference_n_init: int | None = None,
             reference_max_iter: int | None = None, batch: int = 16) -> dict:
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
    batch_features = (features[rng.integers(0, n, (queries, batch))]
                      + rng.normal(scale=0.3, size=(queries, batch, dim)).astype(np.float32))
    batch_actions = rng.integers(0, 8, (queries, batch))
    timed = time_queries(shield, query_features, query_actions, batch_features, batch_actions)
    inertia_ratio = stale_pct = reference_spec = None
    if CLUSTER_RULES[rule] is not None:
        clusters = shield._clusters
        nearest = nearest_centers(features, clusters.cluster_centers_, clusters._sq_norms)
        stale_pct = round(100.0 * float(np.mean(nearest != clusters.labels_)), 2)
    reference_used = None
    if reference and CLUSTER_RULES[rule] is not None:
        k = n_clusters_for(n, rule)
        reference_iter = max_iter if reference_max_iter is None else reference_max_iter
        n_init = reference_n_init
        if n_init is None:  # automatic: n_init = 10 where it is affordable, else one seeding of at most 20 iterations
            n_init = 10 if reference_flops(n, k, dim, reference_iter, 10) <= REFERENCE_BUDGET_FLOPS else 1
            if n_init == 1:
                reference_iter = min(reference_iter, 20)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            start = time.perf_counter()
            scratch = KMeans(k, n_init=n_init, max_iter=reference_iter, random_state=seed).fit(features)
            reference_s = time.perf_counter() - start
        inertia_ratio = round(shield._clusters.inertia(features) / scratch.inertia_, 4)
        reference_spec = {"n_init": n_init, "max_iter": reference_iter, "n_iter": int(scratch.n_iter_),
                          "seconds": round(reference_s, 1)}
        reference_used = f"n_init={n_init} max_iter={reference_iter}"
        if n_init < 10:
            reference_used += (" (n_init=10 unaffordable at this size)" if reference_n_init is None
                               else " (chosen by --reference-n-init)")
    return {"n": n, "dim": dim, "rule": rule, "clusters": shield.n_clusters, **timed,
            "rebuild_ms": round(float(np.median(rebuild_ms)), 2), "rebuild_max_ms": round(max(rebuild_ms), 2),
            "initial_fit_ms": round(initial_fit_ms, 1), "inertia_ratio": inertia_ratio, "stale_pct": stale_pct, "peak_mb": round(peak_mb, 1),
            "reference": reference_spec, "reference_used": reference_used}


# The automatic reference stays KMeans(n_init=10) up to this much work (reference_flops): 1e5 x 64 with
# k = 316 and 100 iterations is 4.4e12 (about 2-7 minutes on the 2-core machine), 1e6 x 64 with k = 1000
# and 20 iterations 3.7e13.
REFERENCE_BUDGET_FLOPS = 1e13


def reference_flops(n: int, k: int, dim: int, max_iter: int, n_init: int) -> float:
    """Rough multiply-adds of sklearn's KMeans(k, n_init, max_iter) on (n, dim) rows: per seeding,
    greedy k-means++ (2 + ln k candidates per centre) plus at most max_iter Lloyd passes."""
    return 2.0 * n_init * n * k * dim * (max_iter + 2.0 + np.log(k))


def query_floor(shield: SafetyShield, feature: np.ndarray, action: int) -> bool:
    """The least work one query does (issue 21), on the shield's own cached centres and index:
    the float32 product of b_t with the live centres (-2 c, ||c||^2 added), its argmin, and
    the lookup of that cluster's candidates (discrete: whether a_t is among them)."""
    clusters = shield._clusters
    distances = clusters._live_scaled @ feature
    distances += clusters._live_sq_norms
    return shield._presence[clusters._live_ids[distances.argmin()], action]


def batch_floor(shield: SafetyShield, features: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """query_floor for K rows at once: one (K, d) x (d, k) product (on one BLAS thread, as
    decide_batch computes it), K argmins, K lookups."""
    clusters = shield._clusters
    distances = single_thread_product(features, clusters._live_scaled)
    distances += clusters._live_sq_norms
    return shield._presence[clusters._live_ids[distances.argmin(axis=1)], actions]


def machine_stalls(seconds: float = 0.2, gap_us: float = 10.0) -> dict:
    """The machine's own stalls: read the clock in a tight loop for ``seconds`` and count the
    gaps over ``gap_us`` (interrupts, the hypervisor, other processes). Any call that lasts
    more than about 1% of the time between stalls has them in its p99."""
    clock, stop = time.perf_counter_ns, time.perf_counter_ns() + int(seconds * 1e9)
    gaps, last = [], clock()
    while last < stop:
        now = clock()
        if now - last > gap_us * 1e3:
            gaps.append(now - last)
        last = now
    return {"stalls_per_s": round(len(gaps) / seconds), "stall_us": round(float(np.median(gaps)) / 1e3, 1) if gaps else None}


def _percentiles(values: np.ndarray) -> tuple[float, float]:
    return round(float(np.percentile(values, 50)), 1), round(float(np.percentile(values, 99)), 1)


def time_queries(shield: SafetyShield, features: np.ndarray, actions: np.ndarray, batch_features: np.ndarray,
                 batch_actions: np.ndarray, warmup: int = 200) -> dict:
    """Per-query latencies of decide() and its floor, timed alternately in one loop (so the
    machine's state is the same for both), then per-copy latencies of decide_batch() over K
    copies (streams 0..K-1) and of the batched floor, alternately too. Every query is in
    danger (c_t = 0.9). The floor is None for brute force (no centres)."""
    queries, batch = batch_actions.shape
    floor = CLUSTER_RULES[shield.config.cluster_rule] is not None and shield._discrete
    streams = list(range(batch))
    costs = [0.9] * batch
    latencies, floors = np.empty(queries), np.full(queries, np.nan)
    batch_latencies, batch_floors = np.empty(queries), np.full(queries, np.nan)
    clock = time.perf_counter_ns
    order = list(range(min(warmup, queries))) + list(range(queries))  # a warm-up pass, then the timed one
    for i in order:
        action, feature = int(actions[i]), features[i]  # the arguments are ready before either clock starts
        if floor:
            start = clock()
            query_floor(shield, feature, action)
            floors[i] = (clock() - start) / 1e3
        start = clock()
        shield.decide(action, feature, 0.9)
        latencies[i] = (clock() - start) / 1e3
    for i in order:
        block, chosen = batch_features[i], batch_actions[i]
        if floor:
            start = clock()
            batch_floor(shield, block, chosen)
            batch_floors[i] = (clock() - start) / 1e3 / batch
        start = clock()
        shield.decide_batch(chosen, block, costs, streams)
        batch_latencies[i] = (clock() - start) / 1e3 / batch
    stalls = machine_stalls()
    p50, p99 = _percentiles(latencies)
    b50, b99 = _percentiles(batch_latencies)
    row = {"query_p50_us": p50, "query_p99_us": p99, "floor_p50_us": None, "floor_p99_us": None, "floor_ratio": None,
           "batch": batch, "batch_p50_us": b50, "batch_p99_us": b99, "batch_floor_p99_us": None, "batch_ratio": None,
           **stalls}
    if floor:
        f50, f99 = _percentiles(floors)
        row.update(floor_p50_us=f50, floor_p99_us=f99, floor_ratio=round(p99 / f99, 2),
                   batch_floor_p99_us=_percentiles(batch_floors)[1], batch_ratio=round(b99 / f99, 2))
    return row


def main(argv=None, prog=None, default_sizes=(1000, 10000, 100000)) -> int:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=list(default_sizes))
    parser.add_argument("--dims", type=int, nargs="+", default=[16, 64])
    parser.add_argument("--rules", nargs="+", default=list(CLUSTER_RULES), choices=list(CLUSTER_RULES))
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--queries", type=int, default=3000)
    parser.add_argument("--no-reference", action="store_true", help="skip the from-scratch KMeans(n_init=10) fit")
    parser.add_argument("--reference-n-init", type=int, default=None,
                        help="seedings of the from-scratch reference KMeans (default: 10 where affordable, "
                             "else 1 with at most 20 iterations; each row says which)")
    parser.add_argument("--reference-max-iter", type=int, default=None,
                        help="Lloyd iterations of the reference fit (default: --max-iter)")
    parser.add_argument("--batch", type=int, default=16, help="K: copies per decide_batch() call")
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
    header = (f"{'n':>7} {'dim':>4} {'rule':>11} {'k':>6} {'q_p50_us':>9} {'q_p99_us':>9} {'floor_p99':>9} {'x_floor':>7} "
              f"{'b_p50_us':>8} {'b_p99_us':>8} {'bx_floor':>8} {'rebuild_ms':>10} {'rb_max_ms':>9} {'init_ms':>9} "
              f"{'inertia':>8} {'stale%':>6} {'peak_mb':>8}  reference")
    print(header, flush=True)
    rows = []
    for i, (n, dim, rule) in enumerate(cases, 1):
        print(f"[{i}/{len(cases)}] n={n} dim={dim} rule={rule} ...", file=sys.stderr, flush=True)
        row = run_case(n, dim, rule, args.episodes, args.queries, not args.no_reference, args.seed, args.max_iter,
                       args.refit_rows, real, args.reference_n_init, args.reference_max_iter, args.batch)
        rows.append(row)
        shown = {key: "-" if row[key] is None else row[key] for key in row}
        ratio = "-" if row["inertia_ratio"] is None else f"{row['inertia_ratio']:.4f}"
        stale = "-" if row["stale_pct"] is None else f"{row['stale_pct']:.2f}"
        print(f"{n:>7} {dim:>4} {rule:>11} {row['clusters']:>6} {row['query_p50_us']:>9} {row['query_p99_us']:>9} "
              f"{shown['floor_p99_us']:>9} {shown['floor_ratio']:>7} {row['batch_p50_us']:>8} {row['batch_p99_us']:>8} "
              f"{shown['batch_ratio']:>8} {row['rebuild_ms']:>10} {row['rebuild_max_ms']:>9} {row['initial_fit_ms']:>9} "
              f"{ratio:>8} {stale:>6} {row['peak_mb']:>8}  {shown['reference_used']}", flush=True)
    print(json.dumps({"rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
