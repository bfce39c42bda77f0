"""The study's figures and table from results/: one command, works on a partial sweep.

    python benchmarks/plot.py [--results results] [--seed 0] [--summary PATH] [--no-figures]

Writes results/figures/ (reward curves: a grid and one PNG per task; HJB losses in both forms; the Bellman loss;
final return and area under the curve against lambda: lambda_grid.png and lambda_<task>.png; the clip-apart arm
beside the study, rewards_clip_apart.png; the fresh SB3 seeds, rewards_sb3_fresh.png; the verdict per task,
forest.png) and results/summary.md (the table, the per-task verdicts with each design's detectable effect,
stability, the across-task verdict, lambda sensitivity, the clip-apart arm with the mechanism and the entropy, the
fresh SB3 seeds, the Reacher-v4 step test, early dips on every task). Only finished runs (eval.json present) count;
missing ones are listed. Statistics use rliable's stratified bootstrap (95% CIs, 10,000 resamples, resampling seed
--seed: the same results and seed give the same numbers), with a tie rule near a verdict's threshold (TIE_RULE).
"""
import argparse
import csv
import json
import os
import re
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from rliable import library as rly  # noqa: E402
from rliable import metrics  # noqa: E402

from replicate import ARMS, ROOT, SB3_TASKS, TASKS, VARIANTS, grid  # noqa: E402
from replicate import parse_args as study_args  # noqa: E402

sys.path.insert(0, ROOT)
from hjbppo import PAPER_LAMBDA_HJB  # noqa: E402

STYLE = {"ppo": dict(color="tab:red", ls="--", label="PPO (lambda 0)"),
         "hjbppo": dict(color="tab:blue", ls="-", label="HJBPPO (eq. 6 as printed)"),
         "hjbppo-consistent": dict(color="tab:green", ls="-", label="HJBPPO, consistent form"),
         "sb3-ppo": dict(color="grey", ls="-", label="SB3 PPO (anchor)")}
STYLE.update({f"{v}-{clip}": {**STYLE[v], "ls": STYLE[v]["ls"] if clip == "joint" else ":",
                              "label": f"{STYLE[v]['label']}, clip {clip}"} for v in VARIANTS[:3]
              for clip in ("joint", "apart")})  # the clip-apart figure's two arms
# The paper's claim per task and the metric that tests it: "significant" and "slight improvement" the final return,
# "faster convergence" the area under the learning curve, "equal performance" the final return under an
# equivalence rule (verdict()).
CLAIMS = {"HalfCheetah-v4": ("significant improvement", "final"), "Ant-v4": ("significant improvement", "final"),
          "Reacher-v4": ("faster convergence and stability", "auc"),
          "Swimmer-v4": ("faster convergence and stability", "auc"),
          "InvertedDoublePendulum-v4": ("faster convergence and stability", "auc"),
          "HumanoidStandup-v4": ("slight improvement", "final"), "Hopper-v4": ("slight improvement", "final"),
          "Walker2d-v4": ("slight improvement", "final"), "Humanoid-v4": ("equal performance", "final"),
          "InvertedPendulum-v4": ("equal performance", "final")}
EQUIVALENCE = (0.25, 0.75)  # "equal performance" is supported where the CI of P(X > PPO) lies inside this band
REPS, CI, SEED = 10_000, 0.95, 0  # bootstrap resamples, CI level, the resampling seed (fixed: the same CIs)
LAST_STEPS = 100_000  # "final return": the mean episodic return over the last 100k training steps
WINDOW = 50  # the paper's curves and bands: 50 consecutive episodes
ZOOM_STEPS = 500_000  # the reward grid's insets: the last 500k steps, where the late differences are


def read_csv(path):
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) if r[k] != "" else np.nan for r in rows]) for k in (rows[0] if rows else {})}


def load(results):
    """{(task, variant): [run, ...]} of the study's finished runs, and its runs that have not finished, in its order."""
    study = [(t, v, seeds) for t, v, seeds, lam, arm in grid(study_args(["--results", results]))
             if lam is None and arm is None]
    return load_cells(results, [((t, v), os.path.join(results, t, v)) for t in TASKS for v in VARIANTS], study)


def load_lambda(results):
    """{(task, variant, lambda): [run, ...]} of the finished lambda-sensitivity runs, and the missing ones."""
    args = study_args(["--results", results, "--tasks", *TASKS])
    planned = [((t, v, lam), seeds) for t, v, seeds, lam, arm in grid(args) if lam is not None]
    base = os.path.join(results, "lambda")
    cells = [((t, v, float(d[6:])), os.path.join(base, t, v, d)) for t in TASKS for v in VARIANTS[1:3]
             if os.path.isdir(os.path.join(base, t, v)) for d in sorted(os.listdir(os.path.join(base, t, v)))
             if d.startswith("lambda")]
    cells += [(key, os.path.join(base, key[0], key[1], f"lambda{key[2]:g}")) for key, _ in planned
              if key not in dict(cells)]
    return load_cells(results, cells, [(*key, seeds) for key, seeds in planned])


def load_arm(results, arm):
    """{(task, variant): [run, ...]} of an arm's finished runs (results/<arm>/...), and its missing ones."""
    planned = [(t, v, seeds) for t, v, seeds, lam, a in grid(study_args(["--results", results])) if a == arm]
    return load_cells(results, [((t, v), os.path.join(results, arm, t, v)) for t in ARMS[arm]["tasks"]
                                for v in ARMS[arm]["variants"]], planned)


def load_cells(results, cells, planned):
    """Read the finished runs of each (key, directory) cell; missing: planned seeds without eval.json, and
    unfinished run directories, as (*key, seed)."""
    runs, missing = {}, []
    for key, base in cells:
        seeds = sorted(int(d[4:]) for d in os.listdir(base) if d.startswith("seed")) if os.path.isdir(base) else []
        seeds += [s for *k, plan in planned if tuple(k) == key for s in plan if s not in seeds]
        for seed in sorted(seeds):
            d = os.path.join(base, f"seed{seed}")
            if not os.path.exists(os.path.join(d, "eval.json")):
                missing.append((*key, seed))
                continue
            with open(os.path.join(d, "eval.json")) as f:
                ev = json.load(f)
            runs.setdefault(key, []).append(
                {"seed": seed, "progress": read_csv(os.path.join(d, "progress.csv")),
                 "episodes": read_csv(os.path.join(d, "episodes.csv")), "eval": ev["mean"]})
    order = {key: i for i, (key, _) in enumerate(cells)}
    missing.sort(key=lambda m: (order[m[:-1]], m[-1]))
    return runs, missing


def scores(run):
    """final: mean return of the episodes that ended in the last 100k steps; auc: mean of the learning curve
    (the 50-episode running return at every update), i.e. the area under it over its length; init: its first point;
    kl: the median over updates of approx_kl; ev: the mean explained variance of the second half of training;
    entropy_final, entropy_late: the policy's entropy at the last update and its mean over the second half."""
    ep, progress = run["episodes"], run["progress"]
    last = ep["global_step"] > progress["global_step"][-1] - LAST_STEPS
    late = progress["global_step"] > progress["global_step"][-1] / 2
    return {"final": float(np.mean(ep["episodic_return"][last])), "auc": float(np.nanmean(progress["episodic_return"])),
            "init": float(progress["episodic_return"][0]), "eval": run["eval"], "seed": run["seed"], **stability(run),
            "kl": float(np.nanmedian(progress["approx_kl"])),
            "ev": float(np.nanmean(progress["explained_variance"][late])),
            "entropy_final": float(progress["entropy"][-1]), "entropy_late": float(np.mean(progress["entropy"][late]))}


def stability(run):
    """spread: the mean, over the episodes that end in the second half of training, of the standard deviation
    (ddof 0) of the last 50 episode returns (the paper's shaded band); drawdown: the largest fall of the 50-episode
    running mean below its own running maximum, over the whole run."""
    ret, end = run["episodes"]["episodic_return"], run["episodes"]["global_step"]
    if len(ret) < WINDOW:  # too short a run to have one window
        return {"spread": np.nan, "drawdown": np.nan}
    windows = np.lib.stride_tricks.sliding_window_view(ret, WINDOW)  # row i: episodes i .. i + 49
    second_half = end[WINDOW - 1:] > run["progress"]["global_step"][-1] / 2
    return {"spread": float(np.mean(windows.std(axis=1)[second_half])), "drawdown": drawdown(windows.mean(axis=1))}


def drawdown(curve):
    """The largest fall of the curve below its running maximum."""
    return float(np.max(np.maximum.accumulate(curve) - curve))


def bootstrap(scores, func, seed=None):
    """rliable's point estimate and 95% stratified-bootstrap CI. rliable 1.2 resamples with NumPy's global
    generator whatever random_state it is given, so that generator is seeded here (SEED, or seed): the same data,
    the same CI."""
    np.random.seed(SEED if seed is None else seed)
    point, ci = rly.get_interval_estimates({"x": scores}, func, reps=REPS, confidence_interval_size=CI)
    return point["x"], ci["x"]


TIE_EDGE, TIE_SEEDS = 0.02, 20  # the tie rule (TIE_RULE)
TIE_RULE = (
    f"Tie rule: a CI bound within {TIE_EDGE} of a verdict's threshold (0.5, or 0.25 and 0.75 for \"equal "
    f"performance\") can fall on either side of it with the resampling seed, so such a CI is the union of the CIs at "
    f"{TIE_SEEDS} resampling seeds (the stated seed and the {TIE_SEEDS - 1} after it), and the verdict reads it: a "
    "verdict near its threshold stands only where it holds at all of them.")


def poi(x, y):
    """P(X > Y) per rliable (Mann-Whitney over seeds) with its stratified-bootstrap CI; x, y: [seeds, tasks]. Near a
    threshold, the CI is the union over TIE_SEEDS resampling seeds (TIE_RULE)."""
    point, ci = bootstrap((x, y), probability_of_improvement)
    lo, hi = ci.ravel()
    if min(abs(b - t) for b in (lo, hi) for t in (0.25, 0.5, 0.75)) < TIE_EDGE:
        cis = [bootstrap((x, y), probability_of_improvement, seed=SEED + k)[1].ravel() for k in range(1, TIE_SEEDS)]
        lo, hi = min(lo, *(c[0] for c in cis)), max(hi, *(c[1] for c in cis))
    return float(point), np.array([lo, hi])


def probability_of_improvement(x, y):
    """rliable's metrics.probability_of_improvement, the same numbers: per task the share of seed pairs where x is
    ahead (ties half; it is the Mann-Whitney U over n * m), averaged over tasks. Counted directly, as rliable's one
    scipy.stats.mannwhitneyu call per task and bootstrap replicate made it most of plot.py's time."""
    wins = (x[:, None] > y[None]).sum((0, 1)) + 0.5 * (x[:, None] == y[None]).sum((0, 1))
    per_task = wins / (len(x) * len(y))
    per_task[np.isnan(x).any(0) | np.isnan(y).any(0)] = np.nan  # as scipy propagates a NaN
    return np.mean(per_task)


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


MIN_SEEDS = 3  # below this a bootstrap over seeds is degenerate (one seed: a zero-width CI)
PLANNED_SEEDS = len(study_args([]).seeds)  # the study's seeds; a firm verdict before all of them is interim


ANCHOR = ("hjbppo's PPO", "SB3")  # the names in a verdict on P(hjbppo's PPO > SB3's)
DETECTABLE_NOTE = (
    "*Detectable effect*: the smallest |P(X > Y) - 0.5| that the comparison detects at 80% power with the rule's "
    "two-sided 95% test, (z_0.975 + z_0.8) sd0 in the normal approximation, sd0 the standard deviation of P(X > Y) "
    "over 2000 random relabellings of the comparison's own runs (fixed seed; ties kept). At 10 seeds an arm without "
    "ties gives 0.37: an inconclusive verdict leaves any P between about 0.13 and 0.87 possible.")


def verdict(lo, hi, n, names=None, equivalence=False, planned=None):
    """The verdict on the claim "X > Y" from the CI [lo, hi] of P(X > Y); names = (X, Y): which is higher, or
    neither (the SB3 anchor, the clip's own effect)."""
    if n < MIN_SEEDS:
        return f"too few seeds ({n}) for a verdict"
    if names:
        word = f"{names[0]} higher" if lo > 0.5 else f"{names[1]} higher" if hi < 0.5 else None
    elif equivalence:  # "equal performance": the CI inside the band supports it, one that excludes 0.5 contradicts it
        word = "supported" if EQUIVALENCE[0] <= lo and hi <= EQUIVALENCE[1] else \
            "contradicted" if lo > 0.5 or hi < 0.5 else None
    else:
        word = "supported" if lo > 0.5 else "contradicted" if hi < 0.5 else None
    if word is None:
        return f"{'indistinguishable' if names else 'inconclusive'} at {n} seeds"
    planned = planned or PLANNED_SEEDS
    return word if n >= planned else f"{word} (interim: {n} of {planned} seeds)"


def curves(runs, key, tasks, ylabel, log=False, variants=VARIANTS, zoom=False):
    """Per task, the mean over seeds of `key` against env steps, with a 95% bootstrap band over seeds; zoom: an
    inset with the means over the last 500k steps on their own y-range. Returns the figure."""
    cols = min(3, len(tasks))
    rows = (len(tasks) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.6 * rows), squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        inset = ax.inset_axes([0.5, 0.08, 0.47, 0.42]) if zoom else None
        for variant in variants:
            group = [r for r in runs.get((task, variant), []) if key in r["progress"]]
            if not group:
                continue
            n = min(len(r["progress"][key]) for r in group)
            y = np.stack([r["progress"][key][:n] for r in group])[:, None, :]  # [seeds, 1 task, points]
            steps = group[0]["progress"]["global_step"][:n]
            mean, ci = bootstrap(y, lambda s: np.nanmean(s, axis=(0, 1)))
            ax.plot(steps, mean, **{**STYLE[variant], "label": f"{STYLE[variant]['label']} (n={len(group)})"})
            ax.fill_between(steps, ci[0], ci[1], color=STYLE[variant]["color"], alpha=0.2, lw=0)
            if inset is not None:
                late = steps > steps[-1] - ZOOM_STEPS
                inset.plot(steps[late], mean[late], color=STYLE[variant]["color"], ls=STYLE[variant]["ls"], lw=1)
        ax.set(title=task, xlabel="environment steps", ylabel=ylabel, yscale="log" if log else "linear")
        ax.legend(fontsize=7, loc="upper left")
        if inset is not None:
            inset.tick_params(labelsize=6)
            inset.set_title("last 500k steps", fontsize=6, pad=2)
            inset.xaxis.get_offset_text().set_fontsize(6)
    for ax in axes.flat[len(tasks):]:
        ax.axis("off")
    fig.tight_layout()
    return fig


def clip_apart_figure(joint, apart, tasks, ylabel):
    """Per task, each variant's reward curve with the clip joint (the study's runs) and apart, side by side."""
    arms = {(t, f"{v}-{clip}"): arm[t, v] for clip, arm in (("joint", joint), ("apart", apart)) for t, v in arm
            if v in VARIANTS[:3]}
    return curves(arms, "episodic_return", tasks, ylabel, variants=[f"{v}-{clip}" for v in VARIANTS[:3]
                                                                     for clip in ("joint", "apart")])


FOREST = {("hjbppo", "joint"): "eq. (6), clip joint", ("hjbppo-consistent", "joint"): "consistent, clip joint",
          ("hjbppo", "apart"): "eq. (6), clip apart", ("hjbppo-consistent", "apart"): "consistent, clip apart"}


def forest_rows(summary):
    """From summary.md's text, per (task, form, clip): P(X > PPO) [CI] on the task's claim metric, PPO with the same
    clip: the study's verdict table (joint) and the clip-apart one (apart)."""
    rows, metric = {}, r"(final|auc)"
    num = r"([\d.]+) \[([\d.]+), ([\d.]+)\]"
    for line in summary.splitlines():
        if m := re.match(rf"\| ([\w-]+) \| [^|]+ \| {metric} \| (hjbppo|hjbppo-consistent) > ppo \| {num} \|", line):
            rows[m[1], m[3], "joint"] = tuple(map(float, m.groups()[3:]))
        elif m := re.match(rf"\| ([\w-]+) \| {metric} \| (hjbppo|hjbppo-consistent)-apart > ppo-apart \| {num} \|",
                           line):
            rows[m[1], m[3], "apart"] = tuple(map(float, m.groups()[3:]))
    return rows


def forest_figure(summary):
    """The verdict at a glance: per task, P(HJBPPO > PPO) with its 95% CI on the claim's metric, both forms, the
    clip joint and apart, as summary.md has them; below 0.5 HJBPPO is behind."""
    rows = forest_rows(summary)
    tasks = [t for t in TASKS if any(k[0] == t for k in rows)]
    fig, ax = plt.subplots(figsize=(7.5, 0.55 * len(tasks) + 1.2))
    for i, ((form, clip), label) in enumerate(FOREST.items()):
        pts = [(tasks.index(t), p, lo, hi) for (t, f, c), (p, lo, hi) in rows.items() if (f, c) == (form, clip)]
        if pts:
            y, p, lo, hi = (np.array(v) for v in zip(*pts))
            ax.errorbar(p, y + 0.3 - 0.2 * i, xerr=[p - lo, hi - p], fmt="o" if clip == "joint" else "s", ms=4,
                        capsize=2, color=STYLE[form]["color"], mfc=STYLE[form]["color"] if clip == "joint" else "white",
                        label=label)
    ax.axvline(0.5, color="k", lw=0.8, ls="--")
    ax.set_yticks(range(len(tasks)), [f"{t} ({CLAIMS[t][1]})" for t in tasks], fontsize=8)
    ax.invert_yaxis()
    ax.set(xlim=(-0.02, 1.02), xlabel="P(HJBPPO > PPO), 95% CI (PPO with the same clip; 10 seeds each)")
    ax.legend(fontsize=7, loc="lower right", ncol=2)
    fig.tight_layout()
    return fig


def lambda_figure(tasks, study, sweep):
    """Per task a row: final return and area under the curve against lambda (log axis), per form, mean and 95% CI
    over the lambda seeds; Table 2's lambda from the study's runs at the same seeds; PPO's mean and CI as a band."""
    fig, axes = plt.subplots(len(tasks), 2, figsize=(10, 3.6 * len(tasks)), squeeze=False)
    for task, row in zip(tasks, axes):
        for ax, metric in zip(row, ("final", "auc")):
            for variant, (lam, m, lo, hi) in lambda_points(task, study, sweep, metric).items():
                nudge = 0.94 if variant == "hjbppo" else 1.06  # side by side at the same lambda (log axis)
                ax.errorbar(lam * nudge, m, yerr=[m - lo, hi - m], marker="o", capsize=3,
                            color=STYLE[variant]["color"], ls=STYLE[variant]["ls"], label=STYLE[variant]["label"])
            ppo = seed_scores(study.get((task, "ppo"), []), metric, LAMBDA_SEEDS)
            if len(ppo):
                m, ci = bootstrap(ppo[:, None], lambda x: np.array([np.mean(x)]))
                ax.axhspan(ci[0][0], ci[1][0], color=STYLE["ppo"]["color"], alpha=0.15, lw=0)
                ax.axhline(m[0], **{**STYLE["ppo"], "label": f"PPO (n={len(ppo)})"})
            ax.axvline(PAPER_LAMBDA_HJB[task], color="k", lw=0.5, ls=":")
            ax.set(xscale="log", xlabel="lambda_HJB (dotted: Table 2)", title=f"{task}: {METRIC_NAMES[metric]}")
            ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


LAMBDA_SEEDS = study_args([]).lambda_seeds
METRIC_NAMES = {"final": "final return", "auc": "area under curve"}


def seed_scores(group, metric, seeds):
    return np.array([scores(r)[metric] for r in group if r["seed"] in seeds])


def lambda_points(task, study, sweep, metric):
    """{variant: (lambdas, means, CI lows, CI highs)} over the lambdas with finished runs (Table 2's included)."""
    out = {}
    for variant in VARIANTS[1:3]:
        cells = {lam: g for (t, v, lam), g in sweep.items() if (t, v) == (task, variant)}
        cells[PAPER_LAMBDA_HJB[task]] = study.get((task, variant), [])
        rows = []
        for lam in sorted(cells):
            x = seed_scores(cells[lam], metric, LAMBDA_SEEDS)
            if len(x):
                m, ci = bootstrap(x[:, None], lambda z: np.array([np.mean(z)]))
                rows.append((lam, m[0], ci[0][0], ci[1][0]))
        if rows:
            out[variant] = tuple(np.array(c) for c in zip(*rows))
    return out


def means_table(s):
    """Per task and variant, the mean over seeds [95% CI] of the final return, the area under the curve and the
    deterministic evaluation."""
    lines = ["| task | variant | seeds | final return | area under curve | deterministic eval |",
             "|---|---|---|---|---|---|"]
    for (task, variant), group in sorted(s.items(), key=lambda kv: (TASKS.index(kv[0][0]),
                                                                      VARIANTS.index(kv[0][1]))):
        cells = []
        for metric in ("final", "auc", "eval"):
            m, ci = bootstrap(np.array([[g[metric]] for g in group]), lambda x: np.array([np.mean(x)]))
            cells.append(f"{m[0]:.1f} [{ci[0][0]:.1f}, {ci[1][0]:.1f}]")
        lines.append(f"| {task} | {variant} | {len(group)} | " + " | ".join(cells) + " |")
    return lines


def table(runs, missing):
    s = {k: [scores(r) for r in v] for k, v in runs.items()}
    lines = means_table(s)
    out = ["## Results per task and variant", "",
           "Mean over seeds, [95% stratified-bootstrap CI]. final return: episodes ending in the last 100k steps; "
           "area under curve: mean of the 50-episode running return over all updates.", "", *lines, "",
           "## Probability of improvement and verdicts", "",
           "Rule: a claim is *supported* where the 95% CI of P(variant > baseline) on the claim's metric lies "
           "above 0.5, *contradicted* where it lies below 0.5, otherwise *inconclusive* at that many seeds. For the SB3 "
           "anchor rows the same rule says which PPO scores higher, or that they are indistinguishable. No verdict below "
           f"{MIN_SEEDS} seeds per arm: with 3 seeds per arm, all "
           "three of one arm below all three of the other happens by chance 1 time in 20 where the arms do not differ "
           "(and again 1 in 20 the other way round), and gives a zero-width CI."
           + (f" A verdict below the study's {PLANNED_SEEDS} seeds is interim." if missing else "")
           + " For \"equal performance\" the claim is "
           f"*supported* where the CI lies inside [{EQUIVALENCE[0]}, {EQUIVALENCE[1]}], *contradicted* where it "
           "excludes 0.5 without lying inside it, otherwise inconclusive.", "", TIE_RULE, "", DETECTABLE_NOTE, "",
           "| task | paper's claim | metric | comparison | P(X > Y) [95% CI] | verdict | detectable effect |",
           "|---|---|---|---|---|---|---|"]
    pairs = [(t, x, "ppo", *CLAIMS[t]) for t in TASKS for x in ("hjbppo", "hjbppo-consistent")]
    pairs += [(t, "ppo", "sb3-ppo", "hjbppo's PPO is SB3's PPO", m) for t in SB3_TASKS for m in ("final", "auc")]
    for task, x, y, claim, metric in pairs:
        if (task, x) in s and (task, y) in s:
            p, (lo, hi) = poi(np.array([[g[metric]] for g in s[task, x]]), np.array([[g[metric]] for g in s[task, y]]))
            n = min(len(s[task, x]), len(s[task, y]))
            word = verdict(lo, hi, n, names=ANCHOR if y == "sb3-ppo" else None,
                           equivalence=claim == "equal performance")
            mde = detectable(*(np.array([g[metric] for g in s[task, v]]) for v in (x, y)))
            out.append(f"| {task} | {claim} | {metric} | {x} > {y} | {p:.2f} [{lo:.2f}, {hi:.2f}] | {word} | "
                       f"{mde:.2f} |")
    out += stability_section(s) + policy_step_section(s) + across_tasks_section(s)
    return out + missing_line("runs", missing)


def stability_section(s):
    out = ["", "## Stability", "",
           f"Per run: *spread*, the mean over the episodes ending in the second half of training of the standard "
           f"deviation of the last {WINDOW} episode returns (the paper's shaded band), and *drawdown*, the largest "
           f"fall of the {WINDOW}-episode running mean below its running maximum. P(X more stable) = P(X's value < "
           "PPO's), rliable's probability of improvement on the negated values; the verdict on \"X is more stable "
           "than PPO\" follows the rule above. Spread grows with the return's scale, so on a task where one arm "
           "scores higher its spread may be larger for that reason alone: read it with the return table.", "",
           "| task | comparison | spread X / PPO | P(X more stable), spread [95% CI] | verdict | drawdown X / PPO | "
           "P(X more stable), drawdown [95% CI] | verdict |", "|---|---|---|---|---|---|---|---|"]
    for task in TASKS:
        for x in ("hjbppo", "hjbppo-consistent"):
            if (task, x) not in s or (task, "ppo") not in s:
                continue
            n = min(len(s[task, x]), len(s[task, "ppo"]))
            cells = []
            for metric in ("spread", "drawdown"):
                a, b = (np.array([[g[metric]] for g in s[task, v]]) for v in (x, "ppo"))
                p, (lo, hi) = poi(-a, -b)  # more stable: the smaller value
                cells.append(f"{a.mean():.3g} / {b.mean():.3g} | {p:.2f} [{lo:.2f}, {hi:.2f}] | "
                             f"{verdict(lo, hi, n)}")
            out.append(f"| {task} | {x} vs ppo | " + " | ".join(cells) + " |")
    return out


def policy_step_section(s):
    """How far each update moves the policy: per run the median over its updates of approx_kl."""
    out = ["", "## How far an update moves the policy", "",
           "Per run, the median over its updates of approx_kl (the KL divergence from the rollout's policy after the "
           "update epochs); mean over seeds [95% CI]. The one joint gradient clip shrinks the actor's gradient with "
           "the critic's, which the HJB term makes large; far below Adam's eps (1e-5) the actor's step shrinks with it "
           "(`benchmarks/actor_share.py`, results/README.md).", "",
           "| task | lambda | ppo | hjbppo | hjbppo-consistent |", "|---|---|---|---|---|"]
    for task in TASKS:
        if not any((task, v) in s for v in VARIANTS[:3]):
            continue
        cells = []
        for v in VARIANTS[:3]:
            if (task, v) not in s:
                cells.append("")
                continue
            m, ci = bootstrap(np.array([[g["kl"]] for g in s[task, v]]), lambda x: np.array([np.mean(x)]))
            cells.append(f"{m[0]:.2g} [{ci[0][0]:.2g}, {ci[1][0]:.2g}]")
        out.append(f"| {task} | {PAPER_LAMBDA_HJB[task]:g} | " + " | ".join(cells) + " |")
    return out


def across_tasks_section(s):
    """rliable's probability of improvement averaged over the tasks (stratified bootstrap over seeds within tasks),
    and the IQM of normalised scores; both over the tasks that have every variant, at the seeds all of them have."""
    tasks = [t for t in TASKS if all((t, v) in s for v in VARIANTS[:3])]
    partial = len(tasks) < len(TASKS) or min(len(s[t, v]) for t in tasks for v in VARIANTS[:3]) < PLANNED_SEEDS
    out = ["", "## Across all tasks", "",
           "P(X > PPO) averaged over the tasks: rliable's probability of improvement with X and PPO as [seeds, tasks] "
           "score matrices, its CI from the bootstrap stratified by task; the verdict rule above"
           + (f", interim until all {len(TASKS)} tasks have all {PLANNED_SEEDS} seeds" if partial else "")
           + ". Only the seeds every task has count (the lowest seed numbers first). This is the test of the "
           "abstract's \"improved performance\" (the introduction's \"superior performance\") in general.", "",
           "| comparison | tasks | seeds per task | metric | P(X > PPO) [95% CI] | verdict |", "|---|---|---|---|---|---|"]
    if not tasks:
        return out + ["", "(no task has finished runs of every variant yet)"]
    n = min(len(s[t, v]) for t in tasks for v in VARIANTS[:3])

    def matrix(variant, metric):  # [seeds, tasks]: each task's first n seeds
        return np.array([[g[metric] for g in sorted(s[t, variant], key=lambda g: g["seed"])[:n]] for t in tasks]).T

    for x in ("hjbppo", "hjbppo-consistent"):
        for metric in ("final", "auc"):
            p, (lo, hi) = poi(matrix(x, metric), matrix("ppo", metric))
            word = verdict(lo, hi, n)
            if len(tasks) < len(TASKS) and not word.startswith(("too few", "inconclusive")):
                tasks_note = f"{len(tasks)} of {len(TASKS)} tasks"
                word = word.replace("(interim: ", f"(interim: {tasks_note}, ") if "interim" in word else \
                    f"{word} (interim: {tasks_note})"
            out.append(f"| {x} vs ppo | {len(tasks)} | {n} | {metric} | {p:.2f} [{lo:.2f}, {hi:.2f}] | {word} |")
    out += ["", "IQM of normalised scores: (score - initial-policy score) / (PPO's mean final score - initial-policy "
            "score), per task (PPO's final = 1; the initial-policy score is the mean first-update return of all runs "
            "of the task), interquartile mean over all seeds x tasks, CI from the stratified bootstrap.", "",
            "| variant | tasks | seeds per task | IQM final [95% CI] | IQM auc [95% CI] |", "|---|---|---|---|---|"]
    for variant in VARIANTS[:3]:
        cells = []
        for metric in ("final", "auc"):
            init = np.array([np.mean([g["init"] for v in VARIANTS[:3] for g in s[t, v]]) for t in tasks])
            ppo_final = np.array([np.mean([g["final"] for g in s[t, "ppo"]]) for t in tasks])
            m, ci = bootstrap((matrix(variant, metric) - init) / (ppo_final - init),
                              lambda x: np.array([metrics.aggregate_iqm(x)]))
            cells.append(f"{m[0]:.2f} [{ci[0][0]:.2f}, {ci[1][0]:.2f}]")
        out.append(f"| {variant} | {len(tasks)} | {n} | " + " | ".join(cells) + " |")
    return out


def lambda_section(study, sweep, missing):
    out = ["", "## Lambda sensitivity", "",
           f"Both forms at Table 2's lambda times {', '.join(f'{f:g}' for f in study_args([]).lambda_factors)}, seeds "
           f"{LAMBDA_SEEDS[0]}-{LAMBDA_SEEDS[-1]}; "
           "Table 2's own lambda is the study's runs at the same seeds. Mean [95% CI] over seeds, and P(X > PPO) "
           "against PPO's runs at the same seeds, with the verdict rule above.", "",
           "| task | variant | lambda | seeds | final return | P(final > PPO) | area under curve | P(auc > PPO) |",
           "|---|---|---|---|---|---|---|---|"]
    for task in TASKS:
        if not any(k[0] == task for k in sweep):
            continue
        ppo = {m: seed_scores(study.get((task, "ppo"), []), m, LAMBDA_SEEDS) for m in ("final", "auc")}
        points = {m: lambda_points(task, study, sweep, m) for m in ("final", "auc")}
        if len(ppo["final"]):  # the baseline at the same seeds
            cells = [bootstrap(ppo[m][:, None], lambda z: np.array([np.mean(z)])) for m in ("final", "auc")]
            out.append(f"| {task} | ppo | 0 | {len(ppo['final'])} | " + " | | ".join(
                f"{m[0]:.1f} [{ci[0][0]:.1f}, {ci[1][0]:.1f}]" for m, ci in cells) + " | |")
        for variant, (lams, means, lows, highs) in points["final"].items():
            for i, lam in enumerate(lams):
                cells = []
                table2 = lam == PAPER_LAMBDA_HJB[task]
                group = study[task, variant] if table2 else sweep[task, variant, lam]
                for metric in ("final", "auc"):
                    _, m, lo, hi = (c[i] for c in points[metric][variant])
                    x = seed_scores(group, metric, LAMBDA_SEEDS)
                    p, (plo, phi) = poi(x[:, None], ppo[metric][:, None]) if len(ppo[metric]) else (np.nan, (0, 1))
                    cells.append(f"{m:.1f} [{lo:.1f}, {hi:.1f}] | {p:.2f} [{plo:.2f}, {phi:.2f}] "
                                 f"{verdict(plo, phi, min(len(x), len(ppo[metric])), planned=len(LAMBDA_SEEDS))}")
                out.append(f"| {task} | {variant} | {lam:g}{' (Table 2)' if table2 else ''} | "
                           f"{len(seed_scores(group, 'final', LAMBDA_SEEDS))} | " + " | ".join(cells) + " |")
    return out + missing_line("lambda runs", missing)


def score_matrix(s, variant, metric, tasks, n):
    """[seeds, tasks]: each task's first n seeds (the lowest seed numbers) of the variant's scores."""
    return np.array([[g[metric] for g in sorted(s[t, variant], key=lambda g: g["seed"])[:n]] for t in tasks]).T


def normaliser(joint, tasks):
    """Per task (initial-policy score, PPO's mean final score) of the study (the joint clip), as the IQM's."""
    init = np.array([np.mean([g["init"] for v in VARIANTS[:3] for g in joint[t, v]]) for t in tasks])
    return init, np.array([np.mean([g["final"] for g in joint[t, "ppo"]]) for t in tasks])


APART_RULES = [
    "Rules (fixed before any clip-apart run was read). The arm: the study's 300 runs again with `--clip-grad apart` "
    "(Algorithm 1's two steps: the actor's and the critic's gradients each clipped to 0.5 on its own), in "
    "results/clip-apart/. *-apart* and *-joint* name a variant's runs with the clip apart and the study's (joint) "
    "runs.",
    "1. Per task, on the claim's metric (above), P(X-apart > PPO-apart) and P(X-apart > PPO-joint) for both forms, "
    "with the study's verdict rule (the equivalence band for \"equal performance\"); across tasks the same on final "
    "return and area under the curve.",
    "2. The clip's own effect on each variant: P(X-apart > X-joint) per task on the claim's metric and across tasks; "
    "*apart higher* or *joint higher* where the CI excludes 0.5, otherwise indistinguishable.",
    "3. The deficit, per form: with N the IQM of normalised final scores (as above: PPO-joint's mean = 1), "
    "D_joint = N(PPO-joint) - N(X-joint) and D_apart = N(PPO-apart) - N(X-apart). The joint clip's part of the "
    "deficit is D_joint - D_apart, its share (D_joint - D_apart) / D_joint; D_apart stays with the HJB term. CIs "
    "from the stratified bootstrap of all four arms. \"The clip explains part of the deficit\" is supported where "
    "the CI of D_joint - D_apart lies above 0; \"the HJB term keeps a deficit with the clip apart\" where the CI of "
    "D_apart lies above 0.",
    "4. The mechanism: per (task, form) cell and clip mode, the return (X's mean final return normalised by the same "
    "clip's PPO: (X - init) / (PPO - init)), the actor's KL ratio (mean over seeds of each run's median approx_kl, "
    "X / PPO of the same clip) and the critic's explained-variance gap (PPO's mean minus X's, each run's mean over the "
    "second half of training). Spearman's rho across the cells between the return and each of the two, with a 95% "
    "CI from 2000 bootstrap resamples of the cells (fixed seed), per clip mode and pooled. A quantity *tracks the "
    "return* where its CI excludes 0 in the expected direction (KL ratio: positive; explained-variance gap: "
    "negative); one tracks it *better* than the other where the CI of |rho_KL| - |rho_EV| (the same resamples) "
    "excludes 0."]


def clip_apart_section(joint, apart, missing):
    """The clip-apart arm against the study: the verdicts, the clip's own effect, the deficit and the mechanism."""
    out = ["", "## The gradient clip apart (Algorithm 1, lines 7 and 9)", "", *"\n\n".join(APART_RULES).split("\n"),
           "", "The clip apart per task and variant: mean over seeds [95% CI], as the study's table above.", "",
           *means_table(apart), "", DETECTABLE_NOTE, "",
           "| task | claim metric | comparison | P(X > Y) [95% CI] | verdict | detectable effect |",
           "|---|---|---|---|---|---|"]
    rows = [(t, f"{x}-apart", f"{y}-{c}", (t, x), (t, y), a, b) for t in TASKS for x in VARIANTS[1:3]
            for y, c, a, b in (("ppo", "apart", apart, apart), ("ppo", "joint", apart, joint))]
    rows += [(t, f"{x}-apart", f"{x}-joint", (t, x), (t, x), apart, joint) for t in TASKS for x in VARIANTS[:3]]
    for task, xname, yname, xkey, ykey, xs, ys in rows:
        if xkey not in xs or ykey not in ys:
            continue
        claim, metric = CLAIMS[task]
        p, (lo, hi) = poi(*(np.array([[g[metric]] for g in grp[key]]) for grp, key in ((xs, xkey), (ys, ykey))))
        n = min(len(xs[xkey]), len(ys[ykey]))
        own = xkey == ykey  # the clip's own effect on a variant
        word = verdict(lo, hi, n, names=("apart", "joint") if own else None,
                       equivalence=claim == "equal performance" and not own)
        mde = detectable(*(np.array([g[metric] for g in grp[key]]) for grp, key in ((xs, xkey), (ys, ykey))))
        out.append(f"| {task} | {metric} | {xname} > {yname} | {p:.2f} [{lo:.2f}, {hi:.2f}] | {word} | {mde:.2f} |")
    tasks = [t for t in TASKS if all((t, v) in arm for v in VARIANTS[:3] for arm in (joint, apart))]
    if not tasks:
        return out + ["", "(no task has finished clip-apart runs of every variant yet)"] + missing_line(
            "clip-apart runs", missing)
    n = min(len(arm[t, v]) for t in tasks for v in VARIANTS[:3] for arm in (joint, apart))
    interim = f" (interim: {len(tasks)} of {len(TASKS)} tasks)" if len(tasks) < len(TASKS) else ""
    out += ["", f"Across tasks ({len(tasks)} tasks, the first {n} seeds of each):", "",
            "| comparison | metric | P(X > Y) [95% CI] | verdict |", "|---|---|---|---|"]
    pairs = [(f"{x}-apart", f"ppo-{c}", (apart, x), (apart if c == "apart" else joint, "ppo"), None)
             for x in VARIANTS[1:3] for c in ("apart", "joint")]
    pairs += [(f"{x}-apart", f"{x}-joint", (apart, x), (joint, x), ("apart", "joint")) for x in VARIANTS[:3]]
    for xname, yname, (xs, x), (ys, y), names in pairs:
        for metric in ("final", "auc"):
            p, (lo, hi) = poi(score_matrix(xs, x, metric, tasks, n), score_matrix(ys, y, metric, tasks, n))
            out.append(f"| {xname} > {yname} | {metric} | {p:.2f} [{lo:.2f}, {hi:.2f}] | "
                       f"{verdict(lo, hi, n, names=names)}{interim} |")
    init, ppo_final = normaliser(joint, tasks)

    def deficits(pj, xj, pa, xa):  # rule 3 on normalised [seeds, tasks] scores
        iqm = [metrics.aggregate_iqm((m - init) / (ppo_final - init)) for m in (pj, xj, pa, xa)]
        d_joint, d_apart = iqm[0] - iqm[1], iqm[2] - iqm[3]
        return np.array([d_joint, d_apart, d_joint - d_apart, (d_joint - d_apart) / d_joint])

    out += ["", "The deficit (rule 3), IQM of normalised final scores, [95% CI]:", "",
            "| form | D_joint | D_apart (the HJB term's) | D_joint - D_apart (the clip's) | the clip's share |",
            "|---|---|---|---|---|"]
    for x in VARIANTS[1:3]:
        arms = [score_matrix(a, v, "final", tasks, n) for a, v in ((joint, "ppo"), (joint, x), (apart, "ppo"),
                                                                     (apart, x))]
        m, ci = bootstrap(tuple(arms), deficits)
        out.append(f"| {x} | " + " | ".join(f"{m[i]:.3f} [{ci[0][i]:.3f}, {ci[1][i]:.3f}]" for i in range(4)) + " |")
    return out + mechanism_section(joint, apart, tasks) + missing_line("clip-apart runs", missing)


def mechanism_cells(joint, apart, tasks):
    """Rule 4's cells: (task, form, clip, normalised return, KL ratio, explained-variance gap, and, outside the rule,
    the entropy gaps X - PPO of the final entropy and of the second half's mean)."""
    init, _ = normaliser(joint, tasks)
    cells, keys = [], ("final", "kl", "ev", "entropy_final", "entropy_late")
    for i, task in enumerate(tasks):
        for clip, arm in (("joint", joint), ("apart", apart)):
            ppo = {k: np.mean([g[k] for g in arm[task, "ppo"]]) for k in keys}
            for x in VARIANTS[1:3]:
                mine = {k: np.mean([g[k] for g in arm[task, x]]) for k in keys}
                cells.append((task, x, clip, (mine["final"] - init[i]) / (ppo["final"] - init[i]),
                              mine["kl"] / ppo["kl"], ppo["ev"] - mine["ev"],
                              mine["entropy_final"] - ppo["entropy_final"], mine["entropy_late"] - ppo["entropy_late"]))
    return cells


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


SENSITIVITY_DROP = ("InvertedPendulum-v4", "InvertedDoublePendulum-v4")  # where explained variance says little
MECHANISM_SENSITIVITY = (
    "Sensitivity check (outside rule 4, added after its result): the same test without "
    f"{' and '.join(SENSITIVITY_DROP)}, where the explained-variance gap is not a measure of the critic's fit: on "
    "InvertedPendulum-v4 every variant's return sits at the ceiling (1000), and on InvertedDoublePendulum-v4 single "
    "updates' explained variance falls to -422, -469 and -1988 (in three PPO runs).")
ENTROPY_NOTE = (
    "Exploratory, outside the pre-registered rules: the policy's entropy. Per cell the entropy gap X - PPO (the same "
    "clip's), of the final entropy and of its mean over the second half of training (means over seeds), and "
    "Spearman's rho of the normalised return against each gap, with rule 4's resampling; *tracks the return* where "
    "the CI excludes 0 (no direction was fixed beforehand).")


def mechanism_verdicts(sel, names=("the KL ratio", "the EV gap"), signs=(1, -1)):
    """Rule 4's verdict words on rho(return, a) and rho(return, b) for the cells sel [(return, a, b)]."""
    point, lo, hi = spearman_ci(*np.asarray(sel, dtype=float).T)
    words = [f"{name} tracks the return" for i, (name, sign) in enumerate(zip(names, signs))
             if (lo[i] > 0 if sign > 0 else hi[i] < 0 if sign < 0 else lo[i] > 0 or hi[i] < 0)]
    if signs == (1, -1):
        words += [f"{names[0]} tracks it better"] if lo[2] > 0 else [f"{names[1]} tracks it better"] if hi[2] < 0 \
            else []
    cells = " | ".join(f"{point[i]:.2f} [{lo[i]:.2f}, {hi[i]:.2f}]" for i in range(3 if signs == (1, -1) else 2))
    return f"{len(sel)} | {cells} | {'; '.join(words) or 'neither is shown to track the return'}"


def mechanism_section(joint, apart, tasks):
    cells = mechanism_cells(joint, apart, tasks)
    out = ["", "The mechanism (rule 4): per cell the normalised return, the actor's KL ratio and the critic's "
           "explained-variance gap, against the same clip's PPO:", "",
           "| task | form | return joint | return apart | KL ratio joint | KL ratio apart | EV gap joint | "
           "EV gap apart |", "|---|---|---|---|---|---|---|---|"]
    by = {(t, x, c): rest for t, x, c, *rest in cells}
    for task in tasks:
        for x in VARIANTS[1:3]:
            j, a = by[task, x, "joint"], by[task, x, "apart"]
            out.append(f"| {task} | {x} | {j[0]:.2f} | {a[0]:.2f} | {j[1]:.2f} | {a[1]:.2f} | {j[2]:.3f} | "
                       f"{a[2]:.3f} |")
    head = ["| cells | n | rho(return, KL ratio) [95% CI] | rho(return, EV gap) [95% CI] | "
            "abs(rho_KL) - abs(rho_EV) [95% CI] | verdict |", "|---|---|---|---|---|---|"]
    pools = (("joint", ("joint",)), ("apart", ("apart",)), ("pooled", ("joint", "apart")))
    out += ["", *head]
    out += [f"| {name} | " + mechanism_verdicts([c[3:6] for c in cells if c[2] in clips]) + " |"
            for name, clips in pools]
    out += ["", MECHANISM_SENSITIVITY, "", *head]
    out += [f"| {name}, without the two | " + mechanism_verdicts(
        [c[3:6] for c in cells if c[2] in clips and c[0] not in SENSITIVITY_DROP]) + " |" for name, clips in pools]
    out += ["", "### The policy's entropy beside the mechanism (exploratory)", "", ENTROPY_NOTE, "",
            "| task | form | entropy gap joint, final | joint, second half | apart, final | apart, second half |",
            "|---|---|---|---|---|---|"]
    for task in tasks:
        for x in VARIANTS[1:3]:
            j, a = by[task, x, "joint"], by[task, x, "apart"]
            out.append(f"| {task} | {x} | {j[3]:.2f} | {j[4]:.2f} | {a[3]:.2f} | {a[4]:.2f} |")
    out += ["", "| cells | n | rho(return, entropy gap, final) [95% CI] | rho(return, entropy gap, second half) "
            "[95% CI] | reading |", "|---|---|---|---|---|"]
    out += [f"| {name} | " + mechanism_verdicts([(c[3], c[6], c[7]) for c in cells if c[2] in clips],
                                                 names=("the final entropy gap", "the second half's gap"),
                                                 signs=(0, 0)) + " |" for name, clips in pools]
    return out


FRESH_SEEDS = study_args([]).fresh_seeds
FRESH_RULES = (
    "Rule (fixed before the runs): on HalfCheetah-v4, seeds "
    f"{FRESH_SEEDS[0]}-{FRESH_SEEDS[-1]} (none of them seen before) of `ppo` (hjbppo.py's `--lambda-hjb 0`, through "
    "the batched engine) and `sb3-ppo` (benchmarks/sb3_ppo.py), 999,424 steps each, the paper's settings; "
    "P(ppo > sb3-ppo) on final return and on area under the curve with the anchor's verdict rule, on these "
    f"{len(FRESH_SEEDS)} seeds alone (not pooled with seeds 1-10). What each outcome means: where the final-return "
    "CI lies below 0.5 (SB3 higher) the 10-seed gap holds, and some piece of hjbppo's PPO differs from SB3's in "
    "effect; where it lies above 0.5, hjbppo's PPO is the higher one; where it holds 0.5, the 10-seed gap did not "
    "replicate on fresh seeds.")


def fresh_section(fresh, missing):
    out = ["", "## The SB3 anchor on fresh seeds", "", FRESH_RULES, "",
           "| task | metric | seeds | ppo [95% CI] | sb3-ppo [95% CI] | P(ppo > sb3-ppo) [95% CI] | verdict |",
           "|---|---|---|---|---|---|---|"]
    key = ("HalfCheetah-v4", "ppo"), ("HalfCheetah-v4", "sb3-ppo")
    if all(k in fresh for k in key):
        s = {k: [scores(r) for r in fresh[k]] for k in key}
        n = min(len(v) for v in s.values())
        for metric in ("final", "auc"):
            x, y = (np.array([[g[metric]] for g in s[k]]) for k in key)
            means = [bootstrap(v, lambda z: np.array([np.mean(z)])) for v in (x, y)]
            p, (lo, hi) = poi(x, y)
            out.append(f"| HalfCheetah-v4 | {metric} | {n} | " + " | ".join(
                f"{m[0]:.1f} [{ci[0][0]:.1f}, {ci[1][0]:.1f}]" for m, ci in means) +
                f" | {p:.2f} [{lo:.2f}, {hi:.2f}] | {verdict(lo, hi, n, names=ANCHOR, planned=len(FRESH_SEEDS))} |")
    return out + missing_line("fresh-seed runs", missing)


STEP_SEEDS, PILOT_SEEDS, STEP_UPDATES = tuple(range(41, 71)), tuple(range(101, 111)), 40
STEP_GRID = {"lr": ("2.5e-4", "2e-4", "1.5e-4", "1e-4"), "clip": ("0.15", "0.1", "0.05")}  # the pilot's values
STEP_ARMS = ("ppo-lr2e-4", "ppo-lr1.5e-4", "ppo-clip0.15", "ppo-clip0.1")  # rule 3 on the pilot
STEP_DIP = 5.0  # the dip test's threshold (results/README.md, "The Reacher dip on fresh seeds")
STEP_RULES = [
    "Rules (fixed before any run of the arm, and rule 3's pick from the pilot before its first run at seeds "
    f"{STEP_SEEDS[0]}-{STEP_SEEDS[-1]}). On Reacher-v4 no HJBPPO run dips early and most PPO runs do; HJBPPO's "
    "actor also takes smaller steps there. The question: does PPO with its actor's step cut to HJBPPO's size stop "
    "dipping too?",
    f"1. Arms, on Reacher-v4 for 81,920 steps ({STEP_UPDATES} updates of 2048: the dip window), with the study's "
    "settings and the clip joint, as in the dip test (HJBPPO's smaller step on Reacher-v4 is as small with the clip "
    "apart, so the joint clip is not what sets it): `ppo`, `hjbppo` (eq. 6) and `hjbppo-consistent` at Table 2's "
    "lambda, and four PPO arms with a smaller actor step: two with a lower actor learning rate, `ppo-lr<alpha_1>` "
    "(the critic keeps 3e-4, as HJBPPO's does), and two with a smaller clip range, `ppo-clip<epsilon>`. Runs in "
    "results/reacher-step/Reacher-v4/<arm>/seed<k>/.",
    f"2. A run's step: the median of its approx_kl over updates 1-{STEP_UPDATES}; an arm's step: the median over its "
    "seeds.",
    f"3. The pilot, seeds {PILOT_SEEDS[0]}-{PILOT_SEEDS[-1]} (outside the test), in results/reacher-step-pilot/: "
    "`ppo`, `hjbppo`, `ppo-lr` at " + ", ".join(STEP_GRID["lr"]) + " and `ppo-clip` at " + ", ".join(
        STEP_GRID["clip"]) + ". For each knob the two arms are the grid values whose steps lie nearest to hjbppo's "
    "pilot step on either side (the smallest step above it and the largest below it), so that they bracket it. A "
    "knob whose grid does not bracket it gets one more value in that direction, run in the pilot.",
    f"4. The test: every arm on seeds {STEP_SEEDS[0]}-{STEP_SEEDS[-1]} ({len(STEP_SEEDS)} seeds, none of them run "
    f"before). A run dips if its drawdown (the dip test's) exceeds {STEP_DIP:g}.",
    "5. Verdicts: Fisher's exact test (two-sided, alpha 0.05) of the dip counts of each smaller-step arm against "
    "`ppo` and against `hjbppo`. An arm is *like HJBPPO* where it dips significantly less often than `ppo` and not "
    "significantly more often than `hjbppo`; *like PPO* where it does not dip significantly less often than `ppo` "
    "and dips significantly more often than `hjbppo`. The README's one-gain line then says: **the step explains "
    "it** where all four arms are like HJBPPO; **not the step** where all four are like PPO; **partly** otherwise.",
    f"6. Reported with the verdict, per arm: dips, the Fisher p values, the step (rule 2), the area under the curve "
    f"over the {STEP_UPDATES} updates (the mean 50-episode running return, as the study's) and the return at update "
    f"{STEP_UPDATES} (the 50-episode running return), means with 95% bootstrap CIs."]


def update_curve(global_step, returns, updates=STEP_UPDATES, n_steps=2048):
    """Mean return of the episodes that end in each update; an episode ending at step s is in update ceil(s / n).
    NaN for an update in which no episode ends."""
    update = (np.asarray(global_step, dtype=int) - 1) // n_steps + 1
    return np.array([np.mean(returns[update == k]) if (update == k).any() else np.nan for k in range(1, updates + 1)])


def early_drawdown(run):
    """The dip test's drawdown: the largest fall of the per-update curve over the first 40 updates below its
    running maximum (updates in which no episode ends left out)."""
    curve = update_curve(run["episodes"]["global_step"], run["episodes"]["episodic_return"])
    return drawdown(curve[~np.isnan(curve)])


def step_scores(run):
    """Rule 2's step, rule 4's drawdown, and rule 6's area under the curve and return at the last update."""
    ret = run["progress"]["episodic_return"][:STEP_UPDATES]
    return {"step": float(np.median(run["progress"]["approx_kl"][:STEP_UPDATES])), "drawdown": early_drawdown(run),
            "auc": float(np.nanmean(ret)), "last": float(ret[-1]), "seed": run["seed"]}


def load_step(results, arm, variants, seeds):
    planned = [("Reacher-v4", v, seeds) for v in variants]
    return load_cells(results, [(("Reacher-v4", v), os.path.join(results, arm, "Reacher-v4", v)) for v in variants],
                      planned)


def arm_step_and_dips(group):
    """An arm's step (rule 2: the median over its runs' steps) and its dips (rule 4), from step_scores."""
    return float(np.median([g["step"] for g in group])), sum(g["drawdown"] > STEP_DIP for g in group)


def fisher(a, b, n_a, n_b):
    from scipy.stats import fisher_exact

    return float(fisher_exact([[a, n_a - a], [b, n_b - b]])[1])


def step_pilot_table(results):
    variants = ["ppo", "hjbppo", *(f"ppo-{k}{v}" for k in STEP_GRID for v in STEP_GRID[k])]
    runs, missing = load_step(results, "reacher-step-pilot", variants, PILOT_SEEDS)
    out = ["", f"The pilot (rule 3; seeds {PILOT_SEEDS[0]}-{PILOT_SEEDS[-1]}): each arm's step, and its ratio to "
           "hjbppo's.", "", "| arm | seeds | step (median approx_kl) | step / hjbppo's | dips |",
           "|---|---|---|---|---|"]
    s = {v: [step_scores(r) for r in runs.get(("Reacher-v4", v), [])] for v in variants}
    ref = arm_step_and_dips(s["hjbppo"])[0] if s["hjbppo"] else np.nan
    for v in variants:
        if s[v]:
            step, dips = arm_step_and_dips(s[v])
            out.append(f"| {v} | {len(s[v])} | {step:.2g} | {step / ref:.2f} | {dips} of {len(s[v])} |")
    return out + missing_line("pilot runs", missing)


def step_section(results):
    """The Reacher-v4 step test: its rules, the pilot, and per arm the dips, Fisher's tests and what the step costs."""
    out = ["", "## The Reacher-v4 dip and the policy's step", "", *"\n\n".join(STEP_RULES).split("\n")]
    out += step_pilot_table(results)
    variants = ["ppo", "hjbppo", "hjbppo-consistent", *STEP_ARMS]
    runs, missing = load_step(results, "reacher-step", variants, STEP_SEEDS)
    s = {v: [step_scores(r) for r in runs.get(("Reacher-v4", v), [])] for v in variants}
    if not STEP_ARMS or not all(s.values()):
        return out + ["", "(the test's arms have not all finished yet)"] + missing_line("step-test runs", missing)
    steps, dips = (dict(zip(variants, c)) for c in zip(*(arm_step_and_dips(s[v]) for v in variants)))
    out += ["", f"The test (rules 4-6; seeds {STEP_SEEDS[0]}-{STEP_SEEDS[-1]}):", "",
            "| arm | seeds | dips | Fisher p vs ppo | Fisher p vs hjbppo | step (median approx_kl) | step / hjbppo's | "
            f"area under curve [95% CI] | return at update {STEP_UPDATES} [95% CI] | reading |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    ref = steps["hjbppo"]
    readings = []
    for v in variants:
        n = len(s[v])
        p_ppo = fisher(dips[v], dips["ppo"], n, len(s["ppo"]))
        p_hjb = fisher(dips[v], dips["hjbppo"], n, len(s["hjbppo"]))
        fewer, more = dips[v] / n < dips["ppo"] / len(s["ppo"]), dips[v] / n > dips["hjbppo"] / len(s["hjbppo"])
        reading = ""
        if v in STEP_ARMS:
            like_hjb = fewer and p_ppo < 0.05 and not (more and p_hjb < 0.05)
            like_ppo = not (fewer and p_ppo < 0.05) and more and p_hjb < 0.05
            reading = "like HJBPPO" if like_hjb else "like PPO" if like_ppo else "between"
            readings.append(reading)
        cells = []
        for metric in ("auc", "last"):
            m, ci = bootstrap(np.array([[g[metric]] for g in s[v]]), lambda x: np.array([np.mean(x)]))
            cells.append(f"{m[0]:.1f} [{ci[0][0]:.1f}, {ci[1][0]:.1f}]")
        step = steps[v]
        out.append(f"| {v} | {n} | {dips[v]} of {n} | " + (f"{p_ppo:.2g}" if v != "ppo" else "") + " | " +
                   (f"{p_hjb:.2g}" if v != "hjbppo" else "") + f" | {step:.2g} | {step / ref:.2f} | " +
                   " | ".join(cells) + f" | {reading} |")
    word = "the step explains it" if all(r == "like HJBPPO" for r in readings) else \
        "not the step" if all(r == "like PPO" for r in readings) else "partly"
    return out + ["", f"Verdict (rule 5): **{word}**."] + missing_line("step-test runs", missing)


EARLY_DIP_RULE = (
    "Rule (fixed before it was computed on any task but Reacher-v4): a run's relative drawdown is the dip test's "
    "drawdown (the largest fall of the per-update mean return below its running maximum over updates "
    f"1-{STEP_UPDATES}, "
    "updates in which no episode ends left out) divided by the task's range, PPO's mean final return minus the "
    "initial-policy score (the study's, as the IQM's). A run dips if its relative drawdown exceeds "
    f"{STEP_DIP:g} / (Reacher-v4's range), so that on Reacher-v4 the rule is the dip test's (drawdown > {STEP_DIP:g}) "
    "exactly. Per task, for the study's runs and the clip-apart arm's: dips per variant and Fisher's exact test "
    "(two-sided) against PPO of the same clip; *fewer dips* or *more dips* where p < 0.05.")


def early_dip_section(study, apart, joint_scores, results):
    """The scale-free early-dip rule on every task, both clips; and its agreement with the dip test on Reacher-v4."""
    tasks = [t for t in TASKS if all((t, v) in joint_scores for v in VARIANTS[:3])]
    out = ["", "## Early dips on every task (exploratory)", "", EARLY_DIP_RULE]
    if "Reacher-v4" not in tasks:
        return out + ["", "(Reacher-v4 has not finished runs of every variant yet)"]
    init, ppo_final = normaliser(joint_scores, tasks)
    scale = dict(zip(tasks, ppo_final - init))
    threshold = STEP_DIP / scale["Reacher-v4"]
    dip_runs, _ = load_cells(results, [(("Reacher-v4", v), os.path.join(results, "reacher-dip", "Reacher-v4", v))
                                       for v in ("ppo", "hjbppo", "sb3-ppo")], [])
    falls = [early_drawdown(r) for group in dip_runs.values() for r in group]
    pairs = [(fall / scale["Reacher-v4"] > threshold, fall > STEP_DIP) for fall in falls]
    out += ["", f"Threshold: {threshold:.4f} of the range (Reacher-v4's range {scale['Reacher-v4']:.1f}). On the dip "
            f"test's {len(pairs)} runs the two rules agree on {sum(a == b for a, b in pairs)}.", "",
            "| task | clip | ppo dips | hjbppo dips | Fisher p | hjbppo-consistent dips | Fisher p |",
            "|---|---|---|---|---|---|---|"]
    for task in tasks:
        for clip, arm in (("joint", study), ("apart", apart)):
            if not all((task, v) in arm for v in VARIANTS[:3]):
                continue
            d = {v: [early_drawdown(r) / scale[task] > threshold for r in arm[task, v]] for v in VARIANTS[:3]}
            cells = [f"{sum(d['ppo'])} of {len(d['ppo'])}"]
            for v in VARIANTS[1:3]:
                p = fisher(sum(d[v]), sum(d["ppo"]), len(d[v]), len(d["ppo"]))
                word = "" if p >= 0.05 else " fewer dips" if sum(d[v]) / len(d[v]) < sum(d["ppo"]) / len(d["ppo"]) \
                    else " more dips"
                cells += [f"{sum(d[v])} of {len(d[v])}", f"{p:.2g}{word}"]
            out.append(f"| {task} | {clip} | " + " | ".join(cells) + " |")
    return out


def missing_line(what, missing):
    """One line listing the unfinished runs, grouped by cell: 'Hopper-v4/ppo seeds 1 2 3'."""
    cells = {}
    for *key, seed in missing:
        cells.setdefault("/".join(k if isinstance(k, str) else f"lambda{k:g}" for k in key), []).append(seed)
    names = "; ".join(f"{cell} seed{'s' * (len(seeds) > 1)} {' '.join(map(str, seeds))}"
                      for cell, seeds in cells.items())
    return ["", f"Unfinished or missing {what} ({len(missing)}): {names}"] if missing else []


def draw_figures(figures, runs, sweep, apart, fresh):
    """Every figure but the forest plot (drawn from the summary's text): reward curves, losses, lambda, the arms."""
    os.makedirs(figures, exist_ok=True)
    tasks = [t for t in TASKS if any((t, v) in runs for v in VARIANTS)]
    reward = "return (50-episode mean)"
    drawn = {"rewards_grid.png": curves(runs, "episodic_return", tasks, reward, zoom=True)}
    drawn.update({f"rewards_{t}.png": curves(runs, "episodic_return", [t], reward, zoom=True) for t in tasks})
    drawn.update({f"hjb_loss_{form}.png": curves(runs, f"mse_f_{form}", tasks, f"MSE_f ({form} form)", log=True,
                                                 variants=VARIANTS[:3]) for form in ("paper", "consistent")})
    drawn["bellman_loss.png"] = curves(runs, "mse_u", tasks, "MSE_u", log=True)
    apart_tasks = [t for t in TASKS if any((t, v) in apart for v in VARIANTS[:3])]
    if apart_tasks:
        drawn["rewards_clip_apart.png"] = clip_apart_figure(runs, apart, apart_tasks, reward)
    if fresh:
        drawn["rewards_sb3_fresh.png"] = curves(fresh, "episodic_return", sorted({t for t, _ in fresh}), reward,
                                                variants=("ppo", "sb3-ppo"))
    lambda_tasks = [t for t in TASKS if any(k[0] == t for k in sweep)]
    drawn.update({f"lambda_{t}.png": lambda_figure([t], runs, sweep) for t in lambda_tasks})
    if lambda_tasks:
        drawn["lambda_grid.png"] = lambda_figure(lambda_tasks, runs, sweep)
    for name, fig in drawn.items():
        fig.savefig(os.path.join(figures, name), dpi=110)
        plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", default="results")
    p.add_argument("--seed", type=int, default=SEED, help="the bootstrap's resampling seed (summary.md's: 0)")
    p.add_argument("--summary", default=None, help="where the summary goes (default: <results>/summary.md)")
    p.add_argument("--no-figures", action="store_true", help="the summary alone")
    args = p.parse_args(argv)
    globals()["SEED"] = args.seed
    runs, missing = load(args.results)
    sweep, sweep_missing = load_lambda(args.results)
    if not runs:
        raise SystemExit(f"plot.py: error: no finished runs under {args.results}; run benchmarks/replicate.py first")
    figures = os.path.join(args.results, "figures")
    apart, apart_missing = load_arm(args.results, "clip-apart")
    fresh, fresh_missing = load_arm(args.results, "sb3-fresh")
    if not args.no_figures:
        draw_figures(figures, runs, sweep, apart, fresh)
    joint = {k: [scores(r) for r in v] for k, v in runs.items()}
    summary = "\n".join(table(runs, missing) + lambda_section(runs, sweep, sweep_missing) + clip_apart_section(
        joint, {k: [scores(r) for r in v] for k, v in apart.items()}, apart_missing) + fresh_section(
        fresh, fresh_missing) + step_section(args.results) + early_dip_section(runs, apart, joint, args.results))
    summary += "\n"
    with open(args.summary or os.path.join(args.results, "summary.md"), "w") as f:
        f.write(summary)
    if not args.no_figures:
        forest_figure(summary).savefig(os.path.join(figures, "forest.png"), dpi=110)
    done = [sum(len(v) for k, v in runs.items() if (k[1] == "sb3-ppo") == anchor) for anchor in (False, True)]
    left = [sum((m[1] == "sb3-ppo") == anchor for m in missing) for anchor in (False, True)]
    print(f"figures in {figures}; finished (unfinished) runs: study {done[0]} ({left[0]}), SB3 anchor {done[1]} "
          f"({left[1]}), lambda {sum(map(len, sweep.values()))} ({len(sweep_missing)}), clip-apart "
          f"{sum(map(len, apart.values()))} ({len(apart_missing)}), sb3-fresh {sum(map(len, fresh.values()))} "
          f"({len(fresh_missing)})")


if __name__ == "__main__":
    main()
