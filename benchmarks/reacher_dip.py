"""Does SB3's PPO dip early on Reacher-v4 more often than hjbppo's PPO? A test on fresh seeds.

    python benchmarks/replicate.py --tasks Reacher-v4 --variants ppo sb3-ppo --seeds $(seq 8 27) \
        --total-timesteps 81920 --results results/reacher-dip
    python benchmarks/reacher_dip.py results/reacher-dip

In the study (and in side runs at seeds 1-7) SB3's Reacher return often falls from about -50 back to -65 in
updates 10-40 before it recovers, which costs it area under the curve. Seeds 1-7 raised the question, so they
cannot answer it; seeds 8-27 do, with this rule fixed before they ran: a run's curve is the mean return of the
episodes that end in each of its first 40 updates (2048 steps each), its drawdown is the largest fall of that
curve below its own running maximum, and it dips if the drawdown exceeds 5 (seeds 1-4 of the study: non-dipping
runs 0.2-1.6, dipping ones 9-16). Reports dips per variant with Fisher's exact test, and
P(SB3's drawdown > hjbppo's) with rliable's CI.
"""
import os
import sys

import numpy as np
from scipy import stats

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from plot import poi, read_csv  # noqa: E402

N_STEPS, UPDATES, DIP = 2048, 40, 5.0


def update_curve(global_step, returns, updates=UPDATES, n_steps=N_STEPS):
    """Mean return of the episodes that end in each update; an episode ending at step s is in update ceil(s / n)."""
    update = (np.asarray(global_step, dtype=int) - 1) // n_steps + 1
    return np.array([np.mean(returns[update == k]) for k in range(1, updates + 1)])


def drawdown(curve):
    """The largest fall of the curve below its running maximum."""
    return float(np.max(np.maximum.accumulate(curve) - curve))


def main(results):
    base = os.path.join(results, "Reacher-v4")
    falls = {}
    for variant in ("ppo", "sb3-ppo"):
        seeds = sorted(int(d[4:]) for d in os.listdir(os.path.join(base, variant)) if d.startswith("seed"))
        for seed in seeds:
            ep = read_csv(os.path.join(base, variant, f"seed{seed}", "episodes.csv"))
            falls.setdefault(variant, {})[seed] = drawdown(update_curve(ep["global_step"], ep["episodic_return"]))
    if set(falls["ppo"]) != set(falls["sb3-ppo"]):
        sys.exit(f"reacher_dip.py: the two variants have different seeds in {base}; finish the sweep first")
    ours, sb3 = (np.array(list(falls[v].values())) for v in ("ppo", "sb3-ppo"))
    dips = [int((x > DIP).sum()) for x in (ours, sb3)]
    n = len(ours)
    _, p = stats.fisher_exact([[dips[0], n - dips[0]], [dips[1], n - dips[1]]])
    point, (lo, hi) = poi(sb3[:, None], ours[:, None])
    print(f"Reacher-v4, seeds {min(falls['ppo'])}-{max(falls['ppo'])}, first {UPDATES} updates")
    for name, x, d in (("hjbppo --lambda-hjb 0", ours, dips[0]), ("SB3 PPO", sb3, dips[1])):
        print(f"  {name:22s} dips {d:2d}/{n}  drawdown median {np.median(x):5.1f}  "
              f"[{', '.join(f'{v:.1f}' for v in x)}]")
    print(f"  Fisher's exact test on the dip counts: p = {p:.3f} (two-sided)")
    print(f"  P(SB3's drawdown > hjbppo's) = {point:.2f} [{lo:.2f}, {hi:.2f}] (rliable, 95%)")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "results/reacher-dip")
