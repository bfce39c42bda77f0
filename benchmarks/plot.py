"""The study's figures and summary from results/: one command, works on a partial sweep.

    python benchmarks/plot.py [--results results] [--seed 0] [--summary PATH] [--no-figures]

Writes results/summary.md (every table, CI and verdict, with its rule) and results/figures/. The analysis lives in
the package benchmarks/analysis/, a room for each kind of thing:

    rules.py    the claims, the verdict and tie rules, each arm's rules (the text summary.md quotes)
    runs.py     a run's files into arrays, a run into its scores, scores into [seeds, tasks] matrices
    stats.py    the statistics: the stratified bootstrap, P(X > Y), IQM, detectable effects, Spearman, Fisher
    report.py   the study's sections of summary.md;  arms.py: the arms' sections
    figures.py  the figures

Only finished runs (eval.json present) count; missing ones are listed. Statistics use rliable's stratified bootstrap
(95% CIs, 10,000 resamples, resampling seed --seed: the same results and seed give the same numbers), with a tie
rule near a verdict's threshold (rules.TIE_RULE).
"""
import argparse
import multiprocessing
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))
from analysis import arms, figures, report, runs, stats, variants  # noqa: E402
from analysis.rules import DIP_VARIANTS, PILOT_SEEDS, PILOT_VARIANTS, STEP_SEEDS, STEP_VARIANTS  # noqa: E402


def load_tables(results):
    """Every table the summary reads, from results/: the runs' logs (for the figures) and their scores."""
    study, missing = runs.load(results)
    sweep, sweep_missing = runs.load_lambda(results)
    apart, apart_missing = runs.load_arm(results, "clip-apart")
    fresh, fresh_missing = runs.load_arm(results, "sb3-fresh")
    pilot, pilot_missing = runs.load_step(results, "reacher-step-pilot", PILOT_VARIANTS, PILOT_SEEDS)
    step, step_missing = runs.load_step(results, "reacher-step", STEP_VARIANTS, STEP_SEEDS)
    hjb, hjb_missing = runs.load_variants(results)
    dip, _ = runs.load_cells(results, [(("Reacher-v4", v), os.path.join(results, "reacher-dip", "Reacher-v4", v))
                                       for v in DIP_VARIANTS], [])

    def scored(table):
        return {k: [runs.scores(r) for r in v] for k, v in table.items()}

    def stepped(table, variants):
        return {v: [runs.step_scores(r) for r in table.get(("Reacher-v4", v), [])] for v in variants}

    return {"logs": (study, apart, fresh, hjb), "study": (scored(study), missing),
            "sweep": (scored(sweep), sweep_missing),
            "apart": (scored(apart), apart_missing), "fresh": (scored(fresh), fresh_missing),
            "pilot": (stepped(pilot, PILOT_VARIANTS), pilot_missing),
            "step": (stepped(step, STEP_VARIANTS), step_missing), "dip": scored(dip),
            "variants": (scored(hjb), hjb_missing)}


def summary(t):
    """summary.md's text from the tables, section by section."""
    (study, missing), (sweep, sweep_missing), (apart, apart_missing) = t["study"], t["sweep"], t["apart"]
    lines = (report.study_section(study, missing) + report.lambda_section(study, sweep, sweep_missing)
             + arms.clip_apart_section(study, apart, apart_missing) + arms.fresh_section(*t["fresh"])
             + arms.dip_test_section(study, t["dip"])
             + arms.step_section(*t["pilot"], *t["step"]) + arms.early_dip_section(study, apart, t["dip"])
             + variants.variants_section(t["variants"][0], apart, t["variants"][1]))
    return "\n".join(lines) + "\n"


TABLES = {}  # what the forked processes read: the tables, loaded once before the fork


def job(what):
    """One process's share: the summary's text, or one part of the figures (figures.draw_figures)."""
    t = TABLES["tables"]
    if what == "summary":
        return summary(t)
    figures.draw_figures(TABLES["figures"], what, *t["logs"], t["study"][0], t["sweep"][0])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", default="results")
    p.add_argument("--seed", type=int, default=stats.SEED, help="the bootstrap's resampling seed (summary.md's: 0)")
    p.add_argument("--summary", default=None, help="where the summary goes (default: <results>/summary.md)")
    p.add_argument("--no-figures", action="store_true", help="the summary alone")
    args = p.parse_args(argv)
    stats.SEED = args.seed
    t = load_tables(args.results)
    if not t["study"][0]:
        raise SystemExit(f"plot.py: error: no finished runs under {args.results}; run benchmarks/replicate.py first")
    fig_dir = os.path.join(args.results, "figures")
    if args.no_figures:
        text = summary(t)
    else:  # the summary and the two parts of the figures in two processes (2 cores): the same output, sooner
        TABLES.update(tables=t, figures=fig_dir)
        with multiprocessing.get_context("fork").Pool(2) as pool:
            text = pool.map(job, ["summary", "returns", "losses"], chunksize=1)[0]
    with open(args.summary or os.path.join(args.results, "summary.md"), "w") as f:
        f.write(text)
    if not args.no_figures:
        figures.forest_figure(text).savefig(os.path.join(fig_dir, "forest.png"), dpi=110)
    (study, missing), (sweep, sweep_missing) = t["study"], t["sweep"]
    (apart, apart_missing), (fresh, fresh_missing), (hjb, hjb_missing) = t["apart"], t["fresh"], t["variants"]
    done = [sum(len(v) for k, v in study.items() if (k[1] == "sb3-ppo") == anchor) for anchor in (False, True)]
    left = [sum((m[1] == "sb3-ppo") == anchor for m in missing) for anchor in (False, True)]
    print(f"figures in {fig_dir}; finished (unfinished) runs: study {done[0]} ({left[0]}), SB3 anchor {done[1]} "
          f"({left[1]}), lambda {sum(map(len, sweep.values()))} ({len(sweep_missing)}), clip-apart "
          f"{sum(map(len, apart.values()))} ({len(apart_missing)}), sb3-fresh {sum(map(len, fresh.values()))} "
          f"({len(fresh_missing)}), hjb-variants {sum(map(len, hjb.values()))} ({len(hjb_missing)})")


if __name__ == "__main__":
    main()
