"""The study's sections of summary.md: one function per section, each from tables of scores (runs.scores) and the
statistics, never from files. The arms' sections are in arms.py."""
import numpy as np

from replicate import SB3_TASKS, TASKS, VARIANTS
from replicate import parse_args as study_args

from hjbppo import PAPER_LAMBDA_HJB

from .rules import (ANCHOR, CLAIMS, DETECTABLE_NOTE, LAMBDA_SEEDS, PLANNED_SEEDS, TIE_RULE, WINDOW, verdict,
                    verdict_rule)
from .runs import seed_scores
from .stats import bootstrap, detectable, iqm, mean, poi


def means_table(s):
    """Per task and variant, the mean over seeds [95% CI] of the final return, the area under the curve and the
    deterministic evaluation."""
    lines = ["| task | variant | seeds | final return | area under curve | deterministic eval |",
             "|---|---|---|---|---|---|"]
    for (task, variant), group in sorted(s.items(), key=lambda kv: (TASKS.index(kv[0][0]),
                                                                      VARIANTS.index(kv[0][1]))):
        cells = []
        for metric in ("final", "auc", "eval"):
            m, ci = bootstrap(np.array([[g[metric]] for g in group]), mean)
            cells.append(f"{m[0]:.1f} [{ci[0][0]:.1f}, {ci[1][0]:.1f}]")
        lines.append(f"| {task} | {variant} | {len(group)} | " + " | ".join(cells) + " |")
    return lines


def study_section(s, missing):
    """The study's per-task means and verdicts, then its stability, policy-step and across-task sections."""
    lines = means_table(s)
    out = ["## Results per task and variant", "",
           "Mean over seeds, [95% stratified-bootstrap CI]. final return: episodes ending in the last 100k steps; "
           "area under curve: mean of the 50-episode running return over all updates.", "", *lines, "",
           "## Probability of improvement and verdicts", "", verdict_rule(bool(missing)), "", TIE_RULE, "",
           DETECTABLE_NOTE, "",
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
            m, ci = bootstrap(np.array([[g["kl"]] for g in s[task, v]]), mean)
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
           "| comparison | tasks | seeds per task | metric | P(X > PPO) [95% CI] | verdict |",
           "|---|---|---|---|---|---|"]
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
                              iqm)
            cells.append(f"{m[0]:.2f} [{ci[0][0]:.2f}, {ci[1][0]:.2f}]")
        out.append(f"| {variant} | {len(tasks)} | {n} | " + " | ".join(cells) + " |")
    return out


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
                m, ci = bootstrap(x[:, None], mean)
                rows.append((lam, m[0], ci[0][0], ci[1][0]))
        if rows:
            out[variant] = tuple(np.array(c) for c in zip(*rows))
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
            cells = [bootstrap(ppo[m][:, None], mean) for m in ("final", "auc")]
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


def missing_line(what, missing):
    """One line listing the unfinished runs, grouped by cell: 'Hopper-v4/ppo seeds 1 2 3'."""
    cells = {}
    for *key, seed in missing:
        cells.setdefault("/".join(k if isinstance(k, str) else f"lambda{k:g}" for k in key), []).append(seed)
    names = "; ".join(f"{cell} seed{'s' * (len(seeds) > 1)} {' '.join(map(str, seeds))}"
                      for cell, seeds in cells.items())
    return ["", f"Unfinished or missing {what} ({len(missing)}): {names}"] if missing else []
