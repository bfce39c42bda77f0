"""The study's figures: reward curves with bootstrap bands, the losses, lambda sensitivity, the arms, and the forest
plot of the verdicts (drawn from summary.md's own tables)."""
import os
import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from replicate import TASKS, VARIANTS  # noqa: E402

from hjbppo import PAPER_LAMBDA_HJB  # noqa: E402

from .rules import CLAIMS, LAMBDA_SEEDS, VARIANT_ARMS, VARIANT_TASKS  # noqa: E402
from .report import lambda_points  # noqa: E402
from .runs import seed_scores  # noqa: E402
from .stats import bootstrap, mean  # noqa: E402

STYLE = {"ppo": dict(color="tab:red", ls="--", label="PPO (lambda 0)"),
         "hjbppo": dict(color="tab:blue", ls="-", label="HJBPPO (eq. 6 as printed)"),
         "hjbppo-consistent": dict(color="tab:green", ls="-", label="HJBPPO, consistent form"),
         "sb3-ppo": dict(color="grey", ls="-", label="SB3 PPO (anchor)")}
STYLE.update({f"{v}-{clip}": {**STYLE[v], "ls": STYLE[v]["ls"] if clip == "joint" else ":",
                              "label": f"{STYLE[v]['label']}, clip {clip}"} for v in VARIANTS[:3]
              for clip in ("joint", "apart")})  # the clip-apart figure's two arms
STYLE.update({"simulator-drift": dict(color="tab:purple", ls="-", label="simulator-drift"),
              "two-sample": dict(color="tab:orange", ls="-", label="two-sample"),
              "smooth-steps": dict(color="tab:brown", ls="-", label="smooth-steps")})  # the HJB term's variants
ZOOM_STEPS = 500_000  # the reward grid's insets: the last 500k steps, where the late differences are
METRIC_NAMES = {"final": "final return", "auc": "area under curve"}


BANDS = {}  # band() per (runs, key): the reward grid, the per-task figures and the clip-apart figure share them


def band(group, key):
    """The steps, the mean over the group's runs of `key` at each, and its 95% bootstrap band over seeds (rliable's
    per-point stratified bootstrap); computed once per group and key."""
    cache = (tuple(id(r) for r in group), key)
    if cache not in BANDS:
        n = min(len(r["progress"][key]) for r in group)
        y = np.stack([r["progress"][key][:n] for r in group])[:, None, :]  # [seeds, 1 task, points]
        average = np.nanmean if np.isnan(y).any() else np.mean  # the same numbers where nothing is NaN, faster
        BANDS[cache] = (group[0]["progress"]["global_step"][:n], *bootstrap(y, lambda s: average(s, axis=(-3, -2))))
    return BANDS[cache]


def curves(runs, key, tasks, ylabel, log=False, variants=VARIANTS, zoom=False, cols=3):
    """Per task, the mean over seeds of `key` against env steps, with a 95% bootstrap band over seeds, in rows of
    `cols` panels; zoom: an inset with the means over the last 500k steps on their own y-range. Returns the figure."""
    cols = min(cols, len(tasks))
    rows = (len(tasks) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.6 * rows), squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        inset = ax.inset_axes([0.5, 0.08, 0.47, 0.42]) if zoom else None
        for variant in variants:
            group = [r for r in runs.get((task, variant), []) if key in r["progress"]]
            if not group:
                continue
            steps, centre, ci = band(group, key)
            ax.plot(steps, centre, **{**STYLE[variant], "label": f"{STYLE[variant]['label']} (n={len(group)})"})
            ax.fill_between(steps, ci[0], ci[1], color=STYLE[variant]["color"], alpha=0.2, lw=0)
            if inset is not None:
                late = steps > steps[-1] - ZOOM_STEPS
                inset.plot(steps[late], centre[late], color=STYLE[variant]["color"], ls=STYLE[variant]["ls"], lw=1)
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


def variants_figure(apart, hjb, ylabel):
    """Per task of the arm, each HJB-term variant's reward curve beside its comparators, the clip-apart arm's
    consistent form (the finite difference) and PPO."""
    arms = {**{(t, f"{v}-apart"): apart[t, v] for t in VARIANT_TASKS for v in ("ppo", "hjbppo-consistent")
               if (t, v) in apart}, **hjb}
    tasks = [t for t in VARIANT_TASKS if any((t, a) in hjb for a in VARIANT_ARMS)]
    return curves(arms, "episodic_return", tasks, ylabel,
                  variants=["ppo-apart", "hjbppo-consistent-apart", *VARIANT_ARMS], zoom=True, cols=2)


FOREST = {("hjbppo", "joint"): "eq. (6), clip joint", ("hjbppo-consistent", "joint"): "consistent, clip joint",
          ("hjbppo", "apart"): "eq. (6), clip apart", ("hjbppo-consistent", "apart"): "consistent, clip apart"}
ACROSS = "across tasks"  # the forest's last row: P averaged over the ten tasks, on final return


def forest_rows(summary):
    """From summary.md's text, per (task, form, clip): P(X > PPO) [CI] on the task's claim metric, PPO with the same
    clip: the study's verdict table (joint) and the clip-apart one (apart); and across the tasks (ACROSS), on final
    return, from the two across-task tables."""
    rows, metric = {}, r"(final|auc)"
    num = r"([\d.]+) \[([\d.]+), ([\d.]+)\]"
    for line in summary.splitlines():
        if m := re.match(rf"\| ([\w-]+) \| [^|]+ \| {metric} \| (hjbppo|hjbppo-consistent) > ppo \| {num} \|", line):
            rows[m[1], m[3], "joint"] = tuple(map(float, m.groups()[3:]))
        elif m := re.match(rf"\| ([\w-]+) \| {metric} \| (hjbppo|hjbppo-consistent)-apart > ppo-apart \| {num} \|",
                           line):
            rows[m[1], m[3], "apart"] = tuple(map(float, m.groups()[3:]))
        elif m := re.match(rf"\| (hjbppo|hjbppo-consistent) vs ppo \| \d+ \| \d+ \| final \| {num} \|", line):
            rows[ACROSS, m[1], "joint"] = tuple(map(float, m.groups()[1:]))
        elif m := re.match(rf"\| (hjbppo|hjbppo-consistent)-apart > ppo-apart \| final \| {num} \|", line):
            rows[ACROSS, m[1], "apart"] = tuple(map(float, m.groups()[1:]))
    return rows


def forest_figure(summary):
    """The verdict at a glance: per task, P(HJBPPO > PPO) with its 95% CI on the claim's metric, both forms, the
    clip joint and apart, and the same across the tasks on final return, as summary.md has them; below 0.5 HJBPPO
    is behind."""
    rows = forest_rows(summary)
    tasks = [t for t in (*TASKS, ACROSS) if any(k[0] == t for k in rows)]
    fig, ax = plt.subplots(figsize=(7.5, 0.55 * len(tasks) + 1.2))
    for i, ((form, clip), label) in enumerate(FOREST.items()):
        pts = [(tasks.index(t), p, lo, hi) for (t, f, c), (p, lo, hi) in rows.items() if (f, c) == (form, clip)]
        if pts:
            y, p, lo, hi = (np.array(v) for v in zip(*pts))
            ax.errorbar(p, y + 0.3 - 0.2 * i, xerr=[p - lo, hi - p], fmt="o" if clip == "joint" else "s", ms=4,
                        capsize=2, color=STYLE[form]["color"], mfc=STYLE[form]["color"] if clip == "joint" else "white",
                        label=label)
    ax.axvline(0.5, color="k", lw=0.8, ls="--")
    if ACROSS in tasks:
        ax.axhline(tasks.index(ACROSS) - 0.5, color="grey", lw=0.5)
    ax.set_yticks(range(len(tasks)), [f"{t} ({CLAIMS[t][1] if t in CLAIMS else 'final'})" for t in tasks], fontsize=8)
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
                m, ci = bootstrap(ppo[:, None], mean)
                ax.axhspan(ci[0][0], ci[1][0], color=STYLE["ppo"]["color"], alpha=0.15, lw=0)
                ax.axhline(m[0], **{**STYLE["ppo"], "label": f"PPO (n={len(ppo)})"})
            ax.axvline(PAPER_LAMBDA_HJB[task], color="k", lw=0.5, ls=":")
            ax.set(xscale="log", xlabel="lambda_HJB (dotted: Table 2)", title=f"{task}: {METRIC_NAMES[metric]}")
            ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def draw_figures(figures, part, runs, apart, fresh, hjb, study, sweep):
    """Every figure but the forest plot (drawn from the summary's text), in two parts that share no band (so that
    two processes draw them): "returns", the reward curves of the study and the arms, from the runs' logs (runs,
    apart, fresh, hjb: the HJB term's variants); "losses", the logged losses and lambda (from the scored study and
    lambda runs: study, sweep)."""
    os.makedirs(figures, exist_ok=True)
    tasks = [t for t in TASKS if any((t, v) in runs for v in VARIANTS)]
    reward = "return (50-episode mean)"
    drawn = {}
    if part == "returns":
        drawn["rewards_grid.png"] = curves(runs, "episodic_return", tasks, reward, zoom=True)
        drawn.update({f"rewards_{t}.png": curves(runs, "episodic_return", [t], reward, zoom=True) for t in tasks})
        apart_tasks = [t for t in TASKS if any((t, v) in apart for v in VARIANTS[:3])]
        if apart_tasks:
            drawn["rewards_clip_apart.png"] = clip_apart_figure(runs, apart, apart_tasks, reward)
        if fresh:
            drawn["rewards_sb3_fresh.png"] = curves(fresh, "episodic_return", sorted({t for t, _ in fresh}), reward,
                                                    variants=("ppo", "sb3-ppo"))
        if hjb:
            drawn["rewards_hjb_variants.png"] = variants_figure(apart, hjb, reward)
    else:
        drawn.update({f"hjb_loss_{form}.png": curves(runs, f"mse_f_{form}", tasks, f"MSE_f ({form} form)", log=True,
                                                     variants=VARIANTS[:3]) for form in ("paper", "consistent")})
        drawn["bellman_loss.png"] = curves(runs, "mse_u", tasks, "MSE_u", log=True)
        lambda_tasks = [t for t in TASKS if any(k[0] == t for k in sweep)]
        drawn.update({f"lambda_{t}.png": lambda_figure([t], study, sweep) for t in lambda_tasks})
        if lambda_tasks:
            drawn["lambda_grid.png"] = lambda_figure(lambda_tasks, study, sweep)
    for name, fig in drawn.items():
        fig.savefig(os.path.join(figures, name), dpi=110)
        plt.close(fig)
