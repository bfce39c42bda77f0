"""Reading runs into tables: a run's files into arrays, a run into its scores, scores into [seeds, tasks] matrices.
Only finished runs (eval.json written) count; the planned ones that have not finished are listed as missing."""
import json
import os

import numpy as np
import pandas as pd

from replicate import ARMS, TASKS, VARIANTS, grid
from replicate import parse_args as study_args

from .rules import LAST_STEPS, STEP_DIP, STEP_UPDATES, VARIANT_ARMS, VARIANT_SEEDS, VARIANT_TASKS, WINDOW
from .stats import drawdown


MECHANISM_COLUMNS = ("variance_share", "kept_fraction", "drift_gap")  # rules.VARIANT_RULES, rule 4


def read_csv(path):
    """{column: float array} of a run's CSV, empty cells NaN. pandas' parser with Python's own float conversion
    (round_trip: the same doubles as float()), as csv.DictReader's row loop was half of plot.py's time."""
    table = pd.read_csv(path, float_precision="round_trip")
    return {k: table[k].to_numpy(dtype=float) for k in table.columns}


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


def load_variants(results):
    """{(task, arm): [run, ...]} of the HJB-term variants' finished runs (results/hjb-variants/), and the missing."""
    cells = [((t, a), os.path.join(results, "hjb-variants", t, a)) for t in VARIANT_TASKS for a in VARIANT_ARMS]
    return load_cells(results, cells, [(t, a, VARIANT_SEEDS) for t in VARIANT_TASKS for a in VARIANT_ARMS])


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
            if os.path.exists(sensitivity := os.path.join(d, "action_sensitivity.json")):  # rule 4 of VARIANT_RULES
                with open(sensitivity) as f:
                    runs[key][-1]["sensitivity"] = json.load(f)["relative"]
    order = {key: i for i, (key, _) in enumerate(cells)}
    missing.sort(key=lambda m: (order[m[:-1]], m[-1]))
    return runs, missing


def scores(run):
    """final: mean return of the episodes that ended in the last 100k steps; auc: mean of the learning curve
    (the 50-episode running return at every update), i.e. the area under it over its length; init: its first point;
    kl: the median over updates of approx_kl; ev: the mean explained variance of the second half of training;
    entropy_final, entropy_late: the policy's entropy at the last update and its mean over the second half;
    early: the dip test's drawdown over the first 40 updates (early_drawdown); and the mean over updates of each of
    the HJB-term variants' mechanism columns a run logs (MECHANISM_COLUMNS), and its action sensitivity relative to
    PPO's critic where it has one (hjb_variants.py)."""
    ep, progress = run["episodes"], run["progress"]
    last = ep["global_step"] > progress["global_step"][-1] - LAST_STEPS
    late = progress["global_step"] > progress["global_step"][-1] / 2
    return {"final": float(np.mean(ep["episodic_return"][last])), "auc": float(np.nanmean(progress["episodic_return"])),
            "init": float(progress["episodic_return"][0]), "eval": run["eval"], "seed": run["seed"], **stability(run),
            "kl": float(np.nanmedian(progress["approx_kl"])),
            "ev": float(np.nanmean(progress["explained_variance"][late])),
            "entropy_final": float(progress["entropy"][-1]), "entropy_late": float(np.mean(progress["entropy"][late])),
            "early": early_drawdown(run),
            **{k: float(np.nanmean(progress[k])) for k in MECHANISM_COLUMNS if k in progress},
            **{k: run[k] for k in ("sensitivity",) if k in run}}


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
    """Rule 2's step (and, outside the rules, its 90th percentile), rule 4's drawdown, and rule 6's area under the
    curve and return at the last update."""
    ret = run["progress"]["episodic_return"][:STEP_UPDATES]
    kl = run["progress"]["approx_kl"][:STEP_UPDATES]
    return {"step": float(np.median(kl)), "step_p90": float(np.percentile(kl, 90)), "drawdown": early_drawdown(run),
            "auc": float(np.nanmean(ret)), "last": float(ret[-1]), "seed": run["seed"]}


def load_step(results, arm, variants, seeds):
    planned = [("Reacher-v4", v, seeds) for v in variants]
    return load_cells(results, [(("Reacher-v4", v), os.path.join(results, arm, "Reacher-v4", v)) for v in variants],
                      planned)


def arm_step_and_dips(group):
    """An arm's step (rule 2: the median over its runs' steps) and its dips (rule 4), from step_scores."""
    return float(np.median([g["step"] for g in group])), sum(g["drawdown"] > STEP_DIP for g in group)


def seed_scores(group, metric, seeds):
    """A cell's scored runs (scores) at the given seeds, one metric."""
    return np.array([g[metric] for g in group if g["seed"] in seeds])


def score_matrix(s, variant, metric, tasks, n):
    """[seeds, tasks]: each task's first n seeds (the lowest seed numbers) of the variant's scores."""
    return np.array([[g[metric] for g in sorted(s[t, variant], key=lambda g: g["seed"])[:n]] for t in tasks]).T


def normaliser(joint, tasks):
    """Per task (initial-policy score, PPO's mean final score) of the study (the joint clip), as the IQM's."""
    init = np.array([np.mean([g["init"] for v in VARIANTS[:3] for g in joint[t, v]]) for t in tasks])
    return init, np.array([np.mean([g["final"] for g in joint[t, "ppo"]]) for t in tasks])
