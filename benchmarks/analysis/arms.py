"""The arms' sections of summary.md, each from tables of scores and the statistics, never from files: the gradient
clip apart (with the mechanism and the entropy), the SB3 anchor on fresh seeds, the Reacher-v4 step test, and
early dips on every task."""
import numpy as np

from replicate import TASKS, VARIANTS

from .report import means_table, missing_line
from .rules import (ANCHOR, APART_RULES, CLAIMS, DETECTABLE_NOTE, DIP_OVERLAP, DIP_RULE, DIP_SEEDS, DIP_VARIANTS,
                    EARLY_DIP_RULE, ENTROPY_NOTE, FRESH_RULES,
                    FRESH_SEEDS, MECHANISM_SENSITIVITY, PILOT_SEEDS, SENSITIVITY_DROP, STEP_ARMS, STEP_DIP,
                    STEP_RULES, STEP_SEEDS, STEP_UPDATES, verdict)
from .runs import arm_step_and_dips, normaliser, score_matrix
from .stats import bootstrap, detectable, fisher, iqm, mean, poi, spearman_ci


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

    def deficits(pj, xj, pa, xa):  # rule 3 on normalised [..., seeds, tasks] scores
        n_pj, n_xj, n_pa, n_xa = (iqm((m - init) / (ppo_final - init)) for m in (pj, xj, pa, xa))
        d_joint, d_apart = n_pj - n_xj, n_pa - n_xa
        return np.stack([d_joint, d_apart, d_joint - d_apart, (d_joint - d_apart) / d_joint], -1)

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


def fresh_section(fresh, missing):
    out = ["", "## The SB3 anchor on fresh seeds", "", FRESH_RULES, "",
           "| task | metric | seeds | ppo [95% CI] | sb3-ppo [95% CI] | P(ppo > sb3-ppo) [95% CI] | verdict |",
           "|---|---|---|---|---|---|---|"]
    key = ("HalfCheetah-v4", "ppo"), ("HalfCheetah-v4", "sb3-ppo")
    if all(k in fresh for k in key):
        s = fresh
        n = min(len(v) for v in s.values())
        for metric in ("final", "auc"):
            x, y = (np.array([[g[metric]] for g in s[k]]) for k in key)
            means = [bootstrap(v, mean) for v in (x, y)]
            p, (lo, hi) = poi(x, y)
            out.append(f"| HalfCheetah-v4 | {metric} | {n} | " + " | ".join(
                f"{m[0]:.1f} [{ci[0][0]:.1f}, {ci[1][0]:.1f}]" for m, ci in means) +
                f" | {p:.2f} [{lo:.2f}, {hi:.2f}] | {verdict(lo, hi, n, names=ANCHOR, planned=len(FRESH_SEEDS))} |")
    return out + missing_line("fresh-seed runs", missing)


def early_by_seed(table, variant):
    """{seed: the dip test's drawdown} of a variant's Reacher-v4 runs in a scored table."""
    return {g["seed"]: g["early"] for g in table.get(("Reacher-v4", variant), [])}


def dip_test_section(study, dip):
    """The Reacher dip test: its rule, the seeds it shares with the study, and per variant the dips, Fisher's test
    and P(drawdown > PPO's), on the study's seeds 1-10, on seeds 8-27 and on 11-27; then pooled over seeds 1-27,
    each seed once. study, dip: scored runs (their "early" score is the dip test's drawdown)."""
    out = ["", "## The Reacher dip test on seeds 8-27", "", DIP_RULE, "", DIP_OVERLAP]
    falls = {v: early_by_seed(dip, v) for v in DIP_VARIANTS}
    if not all(set(falls[v]) == set(DIP_SEEDS) for v in DIP_VARIANTS):
        return out + ["", "(the dip test's runs have not all finished yet)"]
    out += ["", "The study's runs at seeds 1-10 (their first 40 updates) by the same rule, then the test:", "",
            "| seeds | variant | dips | median drawdown | Fisher p vs ppo | P(drawdown > ppo's) [95% CI] |",
            "|---|---|---|---|---|---|"]
    ours = {v: early_by_seed(study, v) for v in DIP_VARIANTS}
    for seeds, source in ((tuple(sorted(ours["ppo"])), ours), (DIP_SEEDS, falls),
                          (tuple(s for s in DIP_SEEDS if s > 10), falls)):
        if not all(set(seeds) <= set(source[v]) for v in DIP_VARIANTS):
            continue
        x = {v: np.array([source[v][s] for s in seeds]) for v in DIP_VARIANTS}
        n, ppo_dips = len(seeds), int((x["ppo"] > STEP_DIP).sum())
        for v in DIP_VARIANTS:
            dips, cells = int((x[v] > STEP_DIP).sum()), ["", ""]
            if v != "ppo":
                p, (lo, hi) = poi(x[v][:, None], x["ppo"][:, None])
                cells = [f"{fisher(dips, ppo_dips, n, n):.2g}", f"{p:.2f} [{lo:.2f}, {hi:.2f}]"]
            out.append(f"| {seeds[0]}-{seeds[-1]} | {v} | {dips} of {n} | {np.median(x[v]):.1f} | " + " | ".join(cells)
                       + " |")
    pooled = {v: {**{s: d for s, d in ours[v].items() if s < DIP_SEEDS[0]}, **falls[v]} for v in DIP_VARIANTS}
    pooled["hjbppo-consistent"] = early_by_seed(study, "hjbppo-consistent")
    out += ["", "Pooled, each seed once:", "", "| variant | seeds | dips |", "|---|---|---|"]
    for v, f in pooled.items():
        if f:
            out.append(f"| {v} | {min(f)}-{max(f)} | {sum(d > STEP_DIP for d in f.values())} of {len(f)} |")
    return out


def step_pilot_table(s, missing):
    """Rule 3's pilot: s {arm: [runs.step_scores]}, in the pilot's order."""
    out = ["", f"The pilot (rule 3; seeds {PILOT_SEEDS[0]}-{PILOT_SEEDS[-1]}): each arm's step, and its ratio to "
           "hjbppo's.", "", "| arm | seeds | step (median approx_kl) | step / hjbppo's | dips |",
           "|---|---|---|---|---|"]
    ref = arm_step_and_dips(s["hjbppo"])[0] if s["hjbppo"] else np.nan
    for v in s:
        if s[v]:
            step, dips = arm_step_and_dips(s[v])
            out.append(f"| {v} | {len(s[v])} | {step:.2g} | {step / ref:.2f} | {dips} of {len(s[v])} |")
    return out + missing_line("pilot runs", missing)


def step_section(pilot, pilot_missing, s, missing):
    """The Reacher-v4 step test: its rules, the pilot, and per arm the dips, Fisher's tests and what the step costs;
    pilot and s: {arm: [runs.step_scores]} of the pilot and of the test (STEP_VARIANTS)."""
    out = ["", "## The Reacher-v4 dip and the policy's step", "", *"\n\n".join(STEP_RULES).split("\n")]
    out += step_pilot_table(pilot, pilot_missing)
    variants = list(s)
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
            m, ci = bootstrap(np.array([[g[metric]] for g in s[v]]), mean)
            cells.append(f"{m[0]:.1f} [{ci[0][0]:.1f}, {ci[1][0]:.1f}]")
        step = steps[v]
        out.append(f"| {v} | {n} | {dips[v]} of {n} | " + (f"{p_ppo:.2g}" if v != "ppo" else "") + " | " +
                   (f"{p_hjb:.2g}" if v != "hjbppo" else "") + f" | {step:.2g} | {step / ref:.2f} | " +
                   " | ".join(cells) + f" | {reading} |")
    word = "the step explains it" if all(r == "like HJBPPO" for r in readings) else \
        "not the step" if all(r == "like PPO" for r in readings) else "partly"
    tails = {v: float(np.median([g["step_p90"] for g in s[v]])) for v in variants}
    out += ["", f"Verdict (rule 5): **{word}**.", "",
            f"The step's tail (descriptive, outside the rules): per arm the median over seeds of each run's 90th "
            f"percentile of approx_kl over updates 1-{STEP_UPDATES}, beside rule 2's median.", "",
            "| arm | step (median approx_kl) | 90th percentile | 90th percentile / hjbppo's |", "|---|---|---|---|"]
    out += [f"| {v} | {steps[v]:.2g} | {tails[v]:.2g} | {tails[v] / tails['hjbppo']:.2f} |" for v in variants]
    return out + missing_line("step-test runs", missing)


def early_dip_section(study, apart, dip):
    """The scale-free early-dip rule on every task, both clips; and its agreement with the dip test (dip: its scored
    runs) on Reacher-v4. Each run's "early" score is the dip test's drawdown."""
    tasks = [t for t in TASKS if all((t, v) in study for v in VARIANTS[:3])]
    out = ["", "## Early dips on every task (exploratory)", "", EARLY_DIP_RULE]
    if "Reacher-v4" not in tasks:
        return out + ["", "(Reacher-v4 has not finished runs of every variant yet)"]
    init, ppo_final = normaliser(study, tasks)
    scale = dict(zip(tasks, ppo_final - init))
    threshold = STEP_DIP / scale["Reacher-v4"]
    falls = [g["early"] for group in dip.values() for g in group]
    pairs = [(fall / scale["Reacher-v4"] > threshold, fall > STEP_DIP) for fall in falls]
    out += ["", f"Threshold: {threshold:.4f} of the range (Reacher-v4's range {scale['Reacher-v4']:.1f}). On the dip "
            f"test's {len(pairs)} runs the two rules agree on {sum(a == b for a, b in pairs)}.", "",
            "| task | clip | ppo dips | hjbppo dips | Fisher p | hjbppo-consistent dips | Fisher p |",
            "|---|---|---|---|---|---|---|"]
    for task in tasks:
        for clip, arm in (("joint", study), ("apart", apart)):
            if not all((task, v) in arm for v in VARIANTS[:3]):
                continue
            d = {v: [g["early"] / scale[task] > threshold for g in arm[task, v]] for v in VARIANTS[:3]}
            cells = [f"{sum(d['ppo'])} of {len(d['ppo'])}"]
            for v in VARIANTS[1:3]:
                p = fisher(sum(d[v]), sum(d["ppo"]), len(d[v]), len(d["ppo"]))
                word = "" if p >= 0.05 else " fewer dips" if sum(d[v]) / len(d[v]) < sum(d["ppo"]) / len(d["ppo"]) \
                    else " more dips"
                cells += [f"{sum(d[v])} of {len(d[v])}", f"{p:.2g}{word}"]
            out.append(f"| {task} | {clip} | " + " | ".join(cells) + " |")
    return out
