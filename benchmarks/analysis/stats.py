"""The statistics behind every verdict: pure functions on arrays, each tested against an independent computation.

Score matrices are [seeds, tasks]. A statistic takes its score arrays with any leading axes (the bootstrap's
resamples come first) and returns [..., k]. `bootstrap` is rliable's `get_interval_estimates` (percentile method,
stratified over tasks) with the same resample indices from the same seeded generator, the statistic computed over
all resamples at once instead of once per resample (rliable's loop was most of plot.py's time).
"""
import functools

import numpy as np

from .rules import THRESHOLDS, TIE_EDGE, TIE_SEEDS

REPS, CI, SEED = 10_000, 0.95, 0  # bootstrap resamples, CI level, the resampling seed (fixed: the same CIs)
CHUNK = 1000  # resamples evaluated at once (bounds the memory of a [resamples, seeds, seeds, tasks] comparison)


@functools.lru_cache(maxsize=16)
def resample_indices(shapes, reps, seed):
    """Per score array, the seed indices of each resample, [reps, *shape]: the draws rliable's stratified bootstrap
    makes (`np.random.choice(n, shape)` per array and resample, with NumPy's global generator seeded here). Equal
    seed counts give one stream that a single `randint` call reproduces; otherwise the draws are made in rliable's
    order, resample by resample. The same shapes and seed give the same draws, so they are made once (cached)."""
    np.random.seed(seed)
    sizes = [int(np.prod(s)) for s in shapes]
    if len({s[0] for s in shapes}) == 1:
        flat = np.random.randint(0, shapes[0][0], size=(reps, sum(sizes)), dtype=np.int32)  # the same draws as int64
        parts = np.split(flat, np.cumsum(sizes)[:-1], axis=1)
        out = [p.reshape(reps, *s) for p, s in zip(parts, shapes)]
    else:
        out = [np.empty((reps, *s), dtype=np.int32) for s in shapes]
        for r in range(reps):
            for o, s in zip(out, shapes):
                o[r] = np.random.randint(0, s[0], size=s, dtype=np.int32)
    for o in out:
        o.flags.writeable = False  # shared by every caller
    return out


def bootstrap(scores, stat, seed=None, reps=None):
    """The point estimate stat(*scores) and its 95% stratified-bootstrap CI [2, k] (rliable's percentile method):
    each resample draws every array's seeds with replacement within each task, as rliable does. scores: one array
    or a tuple of them, each [seeds, tasks, ...]."""
    seed, reps = SEED if seed is None else seed, REPS if reps is None else reps
    arrays = scores if isinstance(scores, tuple) else (scores,)
    point = np.asarray(stat(*arrays), dtype=float).reshape(-1)
    idx = resample_indices(tuple(a.shape for a in arrays), reps, seed)
    results = np.empty((reps, point.size))
    for start in range(0, reps, CHUNK):
        sl = slice(start, start + CHUNK)
        results[sl] = np.asarray(stat(*(resample(a, i[sl]) for a, i in zip(arrays, idx))),
                                 dtype=float).reshape(-1, point.size)
    alpha = (1.0 - CI) / 2  # arch's conf_int, as rliable calls it: the percentiles 100 alpha and 100 (1 - alpha)
    lo, hi = np.percentile(results, [100 * alpha, 100 * (1.0 - alpha)], axis=0)
    return point, np.stack([lo, hi])


def resample(a, idx):
    """a [seeds, tasks, ...] at resample indices idx [r, seeds, tasks, ...]: a[idx[r, i, j], j] (the task is kept),
    as one gather from the flat array."""
    inner = int(np.prod(a.shape[1:]))
    return np.ascontiguousarray(a).ravel()[idx * inner + np.arange(inner).reshape(a.shape[1:])]


def mean(x):
    """The mean over seeds and tasks, [..., 1]: rliable's `lambda x: np.array([np.mean(x)])` over resamples."""
    return x.reshape(*x.shape[:-2], -1).mean(-1)[..., None]


def iqm(x):
    """The interquartile mean over seeds x tasks, [...]: rliable's metrics.aggregate_iqm (scipy.stats.trim_mean
    with 0.25 cut from each end, the same partition and sum)."""
    flat = x.reshape(*x.shape[:-2], -1)
    cut = int(0.25 * flat.shape[-1])
    return np.partition(flat, (cut, flat.shape[-1] - cut - 1), axis=-1)[..., cut:flat.shape[-1] - cut].mean(-1)


def probability_of_improvement(x, y):
    """rliable's metrics.probability_of_improvement, the same numbers: per task the share of seed pairs where x is
    ahead (ties half; the Mann-Whitney U over n * m), averaged over tasks; x [..., n, tasks], y [..., m, tasks].
    Counted directly: rliable's one scipy.stats.mannwhitneyu call per task and resample cost minutes."""
    a, b = x[..., :, None, :], y[..., None, :, :]
    wins = (a > b).sum((-3, -2)) + 0.5 * (a == b).sum((-3, -2))
    per_task = wins / (x.shape[-2] * y.shape[-2])
    per_task[np.isnan(x).any(-2) | np.isnan(y).any(-2)] = np.nan  # as scipy propagates a NaN
    return per_task.mean(-1)


def poi(x, y, seed=None):
    """P(X > Y) (probability_of_improvement) with its stratified-bootstrap CI; x, y: [seeds, tasks]. A CI with a
    bound within TIE_EDGE of a threshold is the union of the CIs at TIE_SEEDS resampling seeds (rules.TIE_RULE)."""
    seed = SEED if seed is None else seed
    point, ci = bootstrap((x, y), probability_of_improvement, seed)
    lo, hi = ci.ravel()
    if min(abs(b - t) for b in (lo, hi) for t in THRESHOLDS) < TIE_EDGE:
        cis = [bootstrap((x, y), probability_of_improvement, seed + k)[1].ravel() for k in range(1, TIE_SEEDS)]
        lo, hi = min(lo, *(c[0] for c in cis)), max(hi, *(c[1] for c in cis))
    return float(point[0]), np.array([lo, hi])


POWER, Z = 0.8, {0.975: 1.959964, 0.8: 0.841621}  # the normal quantiles of a two-sided 95% test at 80% power


def detectable(x, y, reps=2000):
    """The smallest |P(X > Y) - 0.5| that the comparison's design (its seeds, its ties) detects at 80% power with a
    two-sided 95% test, in the normal approximation (z_0.975 + z_0.8) * sd0, where sd0 is the standard deviation of
    P(X > Y) under no effect: over random relabellings of the observed runs (x, y: 1-d, one score per seed)."""
    pooled, n = np.concatenate([x, y]), len(x)
    perms = np.random.default_rng(SEED).permuted(np.tile(pooled, (reps, 1)), axis=1)
    a, b = perms[:, :n, None], perms[:, None, n:]
    p = ((a > b).sum((1, 2)) + 0.5 * (a == b).sum((1, 2))) / (n * (len(pooled) - n))
    return (Z[0.975] + Z[POWER]) * float(p.std())


def spearman_rows(x, y):
    """Spearman's rho along the last axis (Pearson's r of the ranks, as scipy.stats.spearmanr, for many rows at
    once); NaN where one side is constant."""
    from scipy.stats import rankdata

    rx, ry = (rankdata(v, axis=-1) for v in (x, y))
    rx, ry = rx - rx.mean(-1, keepdims=True), ry - ry.mean(-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (rx * ry).sum(-1) / np.sqrt((rx ** 2).sum(-1) * (ry ** 2).sum(-1))


def spearman_ci(ret, a, b):
    """rho(return, a), rho(return, b) and |rho_a| - |rho_b|, each with a 95% CI from REPS resamples of the cells."""
    def stats(idx):
        ra, rb = spearman_rows(ret[idx], a[idx]), spearman_rows(ret[idx], b[idx])
        return np.stack([ra, rb, abs(ra) - abs(rb)], -1)
    boot = stats(np.random.default_rng(SEED).integers(0, len(ret), (REPS, len(ret))))
    lo, hi = np.nanpercentile(boot, [100 * (1 - CI) / 2, 100 * (1 + CI) / 2], axis=0)
    return stats(np.arange(len(ret))), lo, hi


def drawdown(curve):
    """The largest fall of the curve below its running maximum."""
    return float(np.max(np.maximum.accumulate(curve) - curve))


def fisher(a, b, n_a, n_b):
    """Fisher's exact test, two-sided: a of n_a against b of n_b."""
    from scipy.stats import fisher_exact

    return float(fisher_exact([[a, n_a - a], [b, n_b - b]])[1])
