"""The study's figures and table from results/: one command, works on a partial sweep.

    python benchmarks/plot.py [--results results]

Writes results/figures/ (reward curves: a grid and one PNG per task; HJB losses in both forms; the Bellman loss)
and results/summary.md (the table, the probabilities of improvement, the IQM and the verdicts). Only finished
runs (eval.json present) count; missing ones are listed. Statistics use rliable's stratified bootstrap
(95% CIs, 2000 replications, a fixed random state, so the same results give the same numbers).
"""
import argparse
import csv
import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from rliable import library as rly  # noqa: E402
from rliable import metrics  # noqa: E402

from replicate import SB3_TASKS, TASKS, VARIANTS, grid  # noqa: E402
from replicate import parse_args as study_args  # noqa: E402

STYLE = {"ppo": dict(color="tab:red", ls="--", label="PPO (lambda 0)"),
         "hjbppo": dict(color="tab:blue", ls="-", label="HJBPPO (eq. 6 as printed)"),
         "hjbppo-consistent": dict(color="tab:green", ls="-", label="HJBPPO, consistent form"),
         "sb3-ppo": dict(color="grey", ls="-", label="SB3 PPO (anchor)")}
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
REPS, CI = 2000, 0.95
LAST_STEPS = 100_000  # "final return": the mean episodic return over the last 100k training steps


def read_csv(path):
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) if r[k] != "" else np.nan for r in rows]) for k in (rows[0] if rows else {})}


def load(results):
    """{(task, variant): [run, ...]} of finished runs, and the study's runs that have not finished, in its order."""
    runs, missing = {}, [(task, variant, seed) for task, variant, seeds in grid(study_args(["--results", results]))
                         for seed in seeds if not os.path.exists(os.path.join(results, task, variant, f"seed{seed}",
                                                                              "eval.json"))]
    for task in TASKS:
        for variant in VARIANTS:
            base = os.path.join(results, task, variant)
            seeds = sorted(int(d[4:]) for d in os.listdir(base) if d.startswith("seed")) if os.path.isdir(base) else []
            for seed in seeds:
                d = os.path.join(base, f"seed{seed}")
                if not os.path.exists(os.path.join(d, "eval.json")):
                    missing += [] if (task, variant, seed) in missing else [(task, variant, seed)]
                    continue
                with open(os.path.join(d, "eval.json")) as f:
                    ev = json.load(f)
                runs.setdefault((task, variant), []).append(
                    {"seed": seed, "progress": read_csv(os.path.join(d, "progress.csv")),
                     "episodes": read_csv(os.path.join(d, "episodes.csv")), "eval": ev["mean"]})
    return runs, missing


def scores(run):
    """final: mean return of the episodes that ended in the last 100k steps; auc: mean of the learning curve
    (the 50-episode running return at every update), i.e. the area under it over its length; init: its first point."""
    ep, curve = run["episodes"], run["progress"]["episodic_return"]
    last = ep["global_step"] > run["progress"]["global_step"][-1] - LAST_STEPS
    return {"final": float(np.mean(ep["episodic_return"][last])), "auc": float(np.nanmean(curve)),
            "init": float(curve[0]), "eval": run["eval"]}


def bootstrap(scores, func):
    """rliable's point estimate and 95% stratified-bootstrap CI. rliable 1.2 resamples with NumPy's global
    generator whatever random_state it is given, so that generator is seeded here: the same data, the same CI."""
    np.random.seed(0)
    point, ci = rly.get_interval_estimates({"x": scores}, func, reps=REPS, confidence_interval_size=CI)
    return point["x"], ci["x"]


def poi(x, y):
    """P(X > Y) per rliable (Mann-Whitney over seeds) with its stratified-bootstrap CI; x, y: [seeds, tasks]."""
    point, ci = bootstrap((x, y), metrics.probability_of_improvement)
    return float(point), ci.ravel()


MIN_SEEDS = 3  # below this a bootstrap over seeds is degenerate (one seed: a zero-width CI)
PLANNED_SEEDS = len(study_args([]).seeds)  # the study's seeds; a firm verdict before all of them is interim


def verdict(lo, hi, n, anchor=False, equivalence=False):
    if n < MIN_SEEDS:
        return f"too few seeds ({n}) for a verdict"
    if anchor:  # the SB3 row asks whether the two PPOs differ at all
        word = "hjbppo's PPO higher" if lo > 0.5 else "SB3 higher" if hi < 0.5 else None
    elif equivalence:  # "equal performance": the CI inside the band supports it, one that excludes 0.5 contradicts it
        word = "supported" if EQUIVALENCE[0] <= lo and hi <= EQUIVALENCE[1] else \
            "contradicted" if lo > 0.5 or hi < 0.5 else None
    else:
        word = "supported" if lo > 0.5 else "contradicted" if hi < 0.5 else None
    if word is None:
        return f"{'indistinguishable' if anchor else 'inconclusive'} at {n} seeds"
    return word if n >= PLANNED_SEEDS else f"{word} (interim: {n} of {PLANNED_SEEDS} seeds)"


def curves(runs, key, tasks, path, ylabel, log=False, variants=VARIANTS):
    """Per task, the mean over seeds of `key` against env steps, with a 95% bootstrap band over seeds."""
    cols = min(3, len(tasks))
    fig, axes = plt.subplots((len(tasks) + cols - 1) // cols, cols, figsize=(5 * cols, 3.6 * ((len(tasks) + cols - 1)
                                                                                                // cols)),
                             squeeze=False)
    for ax, task in zip(axes.flat, tasks):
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
        ax.set(title=task, xlabel="environment steps", ylabel=ylabel, yscale="log" if log else "linear")
        ax.legend(fontsize=7)
    for ax in axes.flat[len(tasks):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table(runs, missing):
    lines = ["| task | variant | seeds | final return | area under curve | deterministic eval |",
             "|---|---|---|---|---|---|"]
    s = {k: [scores(r) for r in v] for k, v in runs.items()}
    for (task, variant), group in sorted(s.items(), key=lambda kv: (TASKS.index(kv[0][0]),
                                                                      VARIANTS.index(kv[0][1]))):
        cells = []
        for metric in ("final", "auc", "eval"):
            m, ci = bootstrap(np.array([[g[metric]] for g in group]), lambda x: np.array([np.mean(x)]))
            cells.append(f"{m[0]:.1f} [{ci[0][0]:.1f}, {ci[1][0]:.1f}]")
        lines.append(f"| {task} | {variant} | {len(group)} | " + " | ".join(cells) + " |")
    out = ["## Results per task and variant", "",
           "Mean over seeds, [95% stratified-bootstrap CI]. final return: episodes ending in the last 100k steps; "
           "area under curve: mean of the 50-episode running return over all updates.", "", *lines, "",
           "## Probability of improvement and verdicts", "",
           "Rule: a claim is *supported* where the 95% CI of P(variant > baseline) on the claim's metric lies "
           "above 0.5, *contradicted* where it lies below 0.5, otherwise *inconclusive* at that many seeds. For the SB3 "
           "anchor rows the same rule says which PPO scores higher, or that they are indistinguishable. No verdict below "
           f"{MIN_SEEDS} seeds per arm, and one below the study's {PLANNED_SEEDS} is interim: with 3 seeds per arm, all "
           "three of one arm below all three of the other happens by chance 1 time in 20 where the arms do not differ "
           "(and again 1 in 20 the other way round), and gives a zero-width CI. For \"equal performance\" the claim is "
           f"*supported* where the CI lies inside [{EQUIVALENCE[0]}, {EQUIVALENCE[1]}], *contradicted* where it "
           "excludes 0.5 without lying inside it, otherwise inconclusive.", "",
           "| task | paper's claim | metric | comparison | P(X > Y) [95% CI] | verdict |", "|---|---|---|---|---|---|"]
    pairs = [(t, x, "ppo", *CLAIMS[t]) for t in TASKS for x in ("hjbppo", "hjbppo-consistent")]
    pairs += [(t, "ppo", "sb3-ppo", "hjbppo's PPO is SB3's PPO", m) for t in SB3_TASKS for m in ("final", "auc")]
    for task, x, y, claim, metric in pairs:
        if (task, x) in s and (task, y) in s:
            p, (lo, hi) = poi(np.array([[g[metric]] for g in s[task, x]]), np.array([[g[metric]] for g in s[task, y]]))
            n = min(len(s[task, x]), len(s[task, y]))
            out.append(f"| {task} | {claim} | {metric} | {x} > {y} | {p:.2f} [{lo:.2f}, {hi:.2f}] | "
                       f"{verdict(lo, hi, n, anchor=y == 'sb3-ppo', equivalence=claim == 'equal performance')} |")
    out += ["", "## IQM of normalised scores across tasks", "",
            "Normalised score = (score - initial-policy score) / (PPO's mean final score - initial-policy score), per "
            "task (PPO = 1; the initial-policy score is the mean first-update return of all runs of the task). "
            "Only seeds present for every task count.", "", "| variant | tasks | IQM final [95% CI] | IQM auc [95% CI] |",
            "|---|---|---|---|"]
    tasks = [t for t in TASKS if (t, "ppo") in s]
    for variant in VARIANTS[:3]:
        if not tasks or any((t, variant) not in s for t in tasks):
            continue
        n = min(len(s[t, variant]) for t in tasks)
        cells = []
        for metric in ("final", "auc"):
            cols = []
            for t in tasks:
                init = np.mean([g["init"] for v in VARIANTS[:3] for g in s.get((t, v), [])])
                ppo_final = np.mean([g["final"] for g in s[t, "ppo"]])
                cols.append([(g[metric] - init) / (ppo_final - init) for g in s[t, variant][:n]])
            m, ci = bootstrap(np.array(cols).T, lambda x: np.array([metrics.aggregate_iqm(x)]))
            cells.append(f"{m[0]:.2f} [{ci[0][0]:.2f}, {ci[1][0]:.2f}]")
        out.append(f"| {variant} | {len(tasks)} | " + " | ".join(cells) + " |")
    if missing:
        names = ", ".join(f"{t}/{v}/seed{k}" for t, v, k in missing)
        out += ["", f"Unfinished or missing runs ({len(missing)}): {names}"]
    return "\n".join(out) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", default="results")
    args = p.parse_args(argv)
    runs, missing = load(args.results)
    if not runs:
        raise SystemExit(f"plot.py: error: no finished runs under {args.results}; run benchmarks/replicate.py first")
    figures = os.path.join(args.results, "figures")
    os.makedirs(figures, exist_ok=True)
    tasks = [t for t in TASKS if any((t, v) in runs for v in VARIANTS)]
    curves(runs, "episodic_return", tasks, os.path.join(figures, "rewards_grid.png"), "return (50-episode mean)")
    for task in tasks:
        curves(runs, "episodic_return", [task], os.path.join(figures, f"rewards_{task}.png"),
               "return (50-episode mean)")
    for form in ("paper", "consistent"):
        curves(runs, f"mse_f_{form}", tasks, os.path.join(figures, f"hjb_loss_{form}.png"), f"MSE_f ({form} form)",
               log=True, variants=VARIANTS[:3])
    curves(runs, "mse_u", tasks, os.path.join(figures, "bellman_loss.png"), "MSE_u", log=True)
    summary = table(runs, missing)
    with open(os.path.join(args.results, "summary.md"), "w") as f:
        f.write(summary)
    print(summary)
    print(f"figures in {figures}; {sum(map(len, runs.values()))} finished runs, {len(missing)} unfinished")


if __name__ == "__main__":
    main()
