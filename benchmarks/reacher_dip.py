"""Does SB3's PPO dip early on Reacher-v4 more often than hjbppo's PPO, and does HJBPPO dip less? Fresh seeds.

    python benchmarks/replicate.py --tasks Reacher-v4 --variants ppo hjbppo sb3-ppo --seeds $(seq 8 27) \
        --total-timesteps 81920 --results results/reacher-dip --lambda-tasks --arms
    python benchmarks/reacher_dip.py results/reacher-dip

In the study (and in side runs at seeds 1-7) SB3's Reacher return often falls from about -50 back to -65 in
updates 10-40 before it recovers, which costs it area under the curve. Seeds 1-7 raised the question, so they
cannot answer it; seeds 8-27 do, with this rule fixed before they ran: a run's curve is the mean return of the
episodes that end in each of its first 40 updates (2048 steps each), its drawdown is the largest fall of that
curve below its own running maximum, and it dips if the drawdown exceeds 5 (seeds 1-4 of the study: non-dipping
runs 0.2-1.6, dipping ones 9-16). The study's 5 seeds then showed dips in 5 of 5 SB3 runs, 2 of 5 PPO runs and
none of the 10 HJBPPO runs (both forms), so the paper-form `hjbppo` variant joined the fresh seeds, same rule,
before its runs were read: the paper claims "stability" on Reacher. Reports dips per variant, Fisher's exact test
against hjbppo's PPO, and P(drawdown > PPO's drawdown) with rliable's CI.
"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from analysis.rules import STEP_DIP as DIP, STEP_UPDATES as UPDATES  # noqa: E402
from analysis.runs import early_drawdown, load  # noqa: E402
from analysis.stats import fisher, poi  # noqa: E402

VARIANTS = ("ppo", "hjbppo", "sb3-ppo")


def main(results):
    runs, _ = load(results)  # finished runs only (eval.json written)
    falls = {v: {r["seed"]: early_drawdown(r) for r in runs.get(("Reacher-v4", v), [])} for v in VARIANTS}
    if not all(falls.values()) or len({tuple(sorted(f)) for f in falls.values()}) > 1:
        sys.exit(f"reacher_dip.py: {results} lacks finished runs of {', '.join(VARIANTS)} at the same seeds; "
                 "run the sweep in this script's docstring first")
    seeds = sorted(falls["ppo"])
    x = {v: np.array([falls[v][s] for s in seeds]) for v in VARIANTS}
    n, ppo_dips = len(seeds), int((x["ppo"] > DIP).sum())
    print(f"Reacher-v4, seeds {seeds[0]}-{seeds[-1]}, first {UPDATES} updates; a dip: drawdown > {DIP:g}")
    for v in VARIANTS:
        dips = int((x[v] > DIP).sum())
        line = f"  {v:8s} dips {dips:2d}/{n}  drawdown median {np.median(x[v]):5.1f}"
        if v != "ppo":
            p = fisher(dips, ppo_dips, n, n)
            point, (lo, hi) = poi(x[v][:, None], x["ppo"][:, None])
            line += f" | vs ppo: Fisher p = {p:.2g}, P(drawdown > ppo's) = {point:.2f} [{lo:.2f}, {hi:.2f}]"
        print(line)
        print(f"           drawdowns {', '.join(f'{d:.1f}' for d in x[v])}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "results/reacher-dip")
