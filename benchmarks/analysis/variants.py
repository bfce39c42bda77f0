"""summary.md's section on the HJB term's three variants (rules.VARIANT_RULES): each variant against the finite
difference (the clip-apart arm's consistent form) and against PPO (the clip-apart arm's), per task and across the four
tasks, rule 3's reading, and rule 4's mechanism columns where the runs log them. From scored tables, never files."""
import numpy as np

from .report import missing_line
from .rules import CLAIMS, DETECTABLE_NOTE, VARIANT_ARMS, VARIANT_RULES, VARIANT_SEEDS, VARIANT_TASKS, verdict
from .runs import score_matrix
from .stats import detectable, poi

MECHANISM = {"two-sample": ("variance_share", "share of the one-sample MSE_f that is variance"),
             "smooth-steps": ("kept_fraction", "fraction of steps kept"),
             "simulator-drift": ("drift_gap", "median norm(f_sim - f_diff) / norm(f_sim)")}  # runs.MECHANISM_COLUMNS


def reading(vs_fd, vs_ppo):
    """Rule 3 on the across-task CIs (lo, hi) of P(variant > FD) and P(variant > PPO)."""
    if vs_fd[0] > 0.5:
        return "that piece explains the deficit" if vs_ppo[1] >= 0.5 else "it explains part of it"
    return "not shown to explain it"


def variants_section(variants, apart, missing):
    """variants: {(task, arm): [scores]} of results/hjb-variants/; apart: the clip-apart arm's scored runs."""
    out = ["", "## Why HJBPPO loses: three variants of the HJB term", "", *"\n\n".join(VARIANT_RULES).split("\n")]
    if not variants:
        return out + ["", "(no run of the arm has finished yet)"] + missing_line("hjb-variant runs", missing)
    out += ["", DETECTABLE_NOTE, "", "| task | metric | comparison | P(X > Y) [95% CI] | verdict | detectable effect |",
            "|---|---|---|---|---|---|"]
    comparators = (("FD", "hjbppo-consistent"), ("PPO", "ppo"))
    for task in VARIANT_TASKS:
        metric = CLAIMS[task][1]
        for arm in VARIANT_ARMS:
            for name, other in comparators:
                x, y = variants.get((task, arm), []), apart.get((task, other), [])
                if x and y:
                    p, (lo, hi) = poi(*(np.array([[g[metric]] for g in grp]) for grp in (x, y)))
                    mde = detectable(*(np.array([g[metric] for g in grp]) for grp in (x, y)))
                    out.append(f"| {task} | {metric} | {arm} > {name} | {p:.2f} [{lo:.2f}, {hi:.2f}] | "
                               f"{verdict(lo, hi, min(len(x), len(y)), planned=len(VARIANT_SEEDS))} | {mde:.2f} |")
    done = [a for a in VARIANT_ARMS if all(len(variants.get((t, a), [])) == len(VARIANT_SEEDS) for t in VARIANT_TASKS)]
    out += ["", "Across the four tasks (final return), and rule 3's reading:", ""]
    out += ["| arm | P(arm > FD) [95% CI] | verdict | P(arm > PPO) [95% CI] | verdict | reading |",
            "|---|---|---|---|---|---|"] if done else ["(no arm has finished all four tasks yet)"]
    readings = {}
    for arm in done:
        cells, cis = [], []
        for _, other in comparators:
            p, ci = poi(score_matrix(variants, arm, "final", VARIANT_TASKS, len(VARIANT_SEEDS)),
                        score_matrix(apart, other, "final", VARIANT_TASKS, len(VARIANT_SEEDS)))
            cells.append(f"{p:.2f} [{ci[0]:.2f}, {ci[1]:.2f}] | {verdict(*ci, len(VARIANT_SEEDS))}")
            cis.append(ci)
        readings[arm] = reading(*cis)
        out.append(f"| {arm} | " + " | ".join(cells) + f" | {readings[arm]} |")
    if len(done) == len(VARIANT_ARMS):
        explained = [a for a, r in readings.items() if r != "not shown to explain it"]
        out += ["", "Reading (rule 3): " + ("; ".join(f"{a}: {readings[a]}" for a in explained) if explained else
                                            "no variant explains any part of it: **the HJB term itself**") + "."]
    rows = [(arm, task, np.mean([g[MECHANISM[arm][0]] for g in variants[task, arm]]))
            for arm in VARIANT_ARMS for task in VARIANT_TASKS
            if variants.get((task, arm)) and all(MECHANISM[arm][0] in g for g in variants[task, arm])]
    if rows:
        out += ["", "The mechanism (rule 4), the mean over updates and seeds:", "", "| arm | task | quantity | value |",
                "|---|---|---|---|"]
        out += [f"| {arm} | {task} | {MECHANISM[arm][1]} | {value:.3g} |" for arm, task, value in rows]
    critics = [(arm, variants, (arm,)) for arm in VARIANT_ARMS] + [("FD", apart, ("hjbppo-consistent",))]
    cells = [(task, name, grp) for task in VARIANT_TASKS for name, table, key in critics
             if (grp := table.get((task, *key), [])) and all("sensitivity" in g for g in grp)]
    if cells:
        out += ["", "The critic's action sensitivity (rule 4) relative to PPO's critic of the same seed, the mean over "
                "seeds [min, max]:", "", "| task | critic | seeds | relative sensitivity |", "|---|---|---|---|"]
        out += [f"| {task} | {name} | {len(grp)} | {np.mean([g['sensitivity'] for g in grp]):.3g} "
                f"[{min(g['sensitivity'] for g in grp):.3g}, {max(g['sensitivity'] for g in grp):.3g}] |"
                for task, name, grp in cells]
    return out + missing_line("hjb-variant runs", missing)
