"""The study's rules as data: the claims and the verdict rule, the tie rule, and each arm's rules, fixed before its
runs, with the text summary.md quotes (a rule keeps the text it was committed with). Also the constants they name."""
from replicate import ARMS
from replicate import parse_args as study_args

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
LAST_STEPS = 100_000  # "final return": the mean episodic return over the last 100k training steps
WINDOW = 50  # the paper's curves and bands: 50 consecutive episodes
MIN_SEEDS = 3  # below this a bootstrap over seeds is degenerate (one seed: a zero-width CI)
PLANNED_SEEDS = len(study_args([]).seeds)  # the study's seeds; a firm verdict before all of them is interim
LAMBDA_SEEDS = study_args([]).lambda_seeds
FRESH_SEEDS = study_args([]).fresh_seeds


TIE_EDGE, TIE_SEEDS = 0.02, 20  # the tie rule (TIE_RULE)
TIE_RULE = (
    f"Tie rule: a CI bound within {TIE_EDGE} of a verdict's threshold (0.5, or 0.25 and 0.75 for \"equal "
    f"performance\") can fall on either side of it with the resampling seed, so such a CI is the union of the CIs at "
    f"{TIE_SEEDS} resampling seeds (the stated seed and the {TIE_SEEDS - 1} after it), and the verdict reads it: a "
    "verdict near its threshold stands only where it holds at all of them.")

THRESHOLDS = (0.25, 0.5, 0.75)  # the thresholds a verdict reads: 0.5, and the equivalence band


ANCHOR = ("hjbppo's PPO", "SB3")  # the names in a verdict on P(hjbppo's PPO > SB3's)
DETECTABLE_NOTE = (
    "*Detectable effect*: the smallest |P(X > Y) - 0.5| that the comparison detects at 80% power with the rule's "
    "two-sided 95% test, (z_0.975 + z_0.8) sd0 in the normal approximation, sd0 the standard deviation of P(X > Y) "
    "over 2000 random relabellings of the comparison's own runs (fixed seed; ties kept). At 10 seeds an arm without "
    "ties it is 0.37: a true P of 0.13 or 0.87, or further from 0.5, gives a verdict 80% of the time. It is the "
    "design's resolution, not a bound on the effect: what a comparison leaves possible is its own CI.")


def verdict_rule(partial):
    """The verdict rule as summary.md states it; partial: runs are missing, so a verdict below the planned seeds
    is interim."""
    return ("Rule: a claim is *supported* where the 95% CI of P(variant > baseline) on the claim's metric lies "
            "above 0.5, *contradicted* where it lies below 0.5, otherwise *inconclusive* at that many seeds. For the "
            "SB3 anchor rows the same rule says which PPO scores higher, or that they are indistinguishable. No "
            f"verdict below {MIN_SEEDS} seeds per arm: with 3 seeds per arm, all three of one arm below all three of "
            "the other happens by chance 1 time in 20 where the arms do not differ (and again 1 in 20 the other way "
            "round), and gives a zero-width CI."
            + (f" A verdict below the study's {PLANNED_SEEDS} seeds is interim." if partial else "")
            + " For \"equal performance\" the claim is "
            f"*supported* where the CI lies inside [{EQUIVALENCE[0]}, {EQUIVALENCE[1]}], *contradicted* where it "
            "excludes 0.5 without lying inside it, otherwise inconclusive.")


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


SENSITIVITY_DROP = ("InvertedPendulum-v4", "InvertedDoublePendulum-v4")  # where explained variance says little
MECHANISM_SENSITIVITY = (
    "Sensitivity check (outside rule 4, fixed after rule 4's result was known): the same test without "
    f"{' and '.join(SENSITIVITY_DROP)}, where the explained-variance gap is not a measure of the critic's fit: on "
    "InvertedPendulum-v4 every variant's return sits at the ceiling (1000), and on InvertedDoublePendulum-v4 single "
    "updates' explained variance falls to -422, -469 and -1988 (in three PPO runs).")
ENTROPY_NOTE = (
    "Exploratory, outside the pre-registered rules: the policy's entropy. Per cell the entropy gap X - PPO (the same "
    "clip's), of the final entropy and of its mean over the second half of training (means over seeds), and "
    "Spearman's rho of the normalised return against each gap, with rule 4's resampling; *tracks the return* where "
    "the CI excludes 0 (no direction was fixed beforehand).")

FRESH_RULES = (
    "Rule (fixed before the runs): on HalfCheetah-v4, seeds "
    f"{FRESH_SEEDS[0]}-{FRESH_SEEDS[-1]} (none of them seen before) of `ppo` (hjbppo.py's `--lambda-hjb 0`, through "
    "the batched engine) and `sb3-ppo` (benchmarks/sb3_ppo.py), 999,424 steps each, the paper's settings; "
    "P(ppo > sb3-ppo) on final return and on area under the curve with the anchor's verdict rule, on these "
    f"{len(FRESH_SEEDS)} seeds alone (not pooled with seeds 1-10). What each outcome means: where the final-return "
    "CI lies below 0.5 (SB3 higher) the 10-seed gap holds, and some piece of hjbppo's PPO differs from SB3's in "
    "effect; where it lies above 0.5, hjbppo's PPO is the higher one; where it holds 0.5, the 10-seed gap did not "
    "replicate on fresh seeds.")


DIP_SEEDS, DIP_VARIANTS = tuple(range(8, 28)), ("ppo", "hjbppo", "sb3-ppo")
DIP_RULE = (
    "Rule (fixed before the runs): on Reacher-v4, seeds 8-27 of `ppo`, `hjbppo` (eq. 6, Table 2's lambda) and "
    "`sb3-ppo` (benchmarks/sb3_ppo.py), 81,920 steps (40 updates of 2048) each, the study's settings, in "
    "results/reacher-dip/. A run's curve is the mean return of the episodes that end in each of its first 40 "
    "updates; its drawdown is the largest fall of that curve below its own running maximum; it dips if the drawdown "
    "exceeds 5 (on the study's seeds 1-4 the runs that did not dip fell 0.2-1.6, those that did 9-16). Per variant: "
    "the dips, Fisher's exact test (two-sided) against `ppo`, and P(drawdown > PPO's) with the study's bootstrap. "
    "Seeds 1-7 (the study's and side runs) raised the question, so they are not in the test.")
DIP_OVERLAP = (
    "Seeds 8-10 are also the study's: SB3's runs there are the study's own (the same program and seed, identical "
    "over these 40 updates), hjbppo's the same seeds trained again by hjbppo.py alone (the study's came from the "
    "seed-batched engine, another rounding). So each count is also given on seeds 11-27, outside the study's seeds, "
    "and a pooled count takes each seed once: the study's runs at seeds 1-7 and the dip test's at 8-27 (the "
    "consistent form, not in the dip test: the study's seeds 1-10).")


STEP_SEEDS, PILOT_SEEDS, STEP_UPDATES = tuple(range(41, 71)), tuple(range(101, 111)), 40
STEP_GRID = {"lr": ("2.5e-4", "2e-4", "1.5e-4", "1e-4"), "clip": ("0.15", "0.1", "0.05")}  # the pilot's values
STEP_ARMS = ("ppo-lr2e-4", "ppo-lr1.5e-4", "ppo-clip0.15", "ppo-clip0.1")  # rule 3 on the pilot
PILOT_VARIANTS = ("ppo", "hjbppo", *(f"ppo-{k}{v}" for k in STEP_GRID for v in STEP_GRID[k]))
STEP_VARIANTS = ("ppo", "hjbppo", "hjbppo-consistent", *STEP_ARMS)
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


EARLY_DIP_RULE = (
    "Rule (fixed before it was computed on any task but Reacher-v4): a run's relative drawdown is the dip test's "
    "drawdown (the largest fall of the per-update mean return below its running maximum over updates "
    f"1-{STEP_UPDATES}, "
    "updates in which no episode ends left out) divided by the task's range, PPO's mean final return minus the "
    "initial-policy score (the study's, as the IQM's). A run dips if its relative drawdown exceeds "
    f"{STEP_DIP:g} / (Reacher-v4's range), so that on Reacher-v4 the rule is the dip test's (drawdown > {STEP_DIP:g}) "
    "exactly. Per task, for the study's runs and the clip-apart arm's: dips per variant and Fisher's exact test "
    "(two-sided) against PPO of the same clip; *fewer dips* or *more dips* where p < 0.05.")


VARIANT_TASKS, VARIANT_ARMS = ARMS["hjb-variants"]["tasks"], ARMS["hjb-variants"]["variants"]
VARIANT_SEEDS = tuple(range(1, 11))
VARIANT_RULES = [
    "Rules (fixed before any run of the arm). The question: with the gradient clip apart, HJBPPO still ends below "
    "PPO. Eq. (6) departs from the HJB equation it stands for (eq. 3) in three ways, each a variant of the HJB term: "
    "*simulator-drift* replaces the finite difference (x_{t+1} - x_t) / dt by the simulator's own f(x_t, u_t) "
    "(d(obs)/dt from MuJoCo's accelerations, benchmarks/hjb_variants.py); *two-sample* replaces the squared residual "
    "of one sampled action by res * res', res' the residual of a second action drawn from the policy at the same "
    "state and stepped from a copy of its state, an unbiased estimate of the policy's squared residual (E_u res)^2 "
    "without the variance Var_u res; *smooth-steps* averages MSE_f over the steps where Theorem 1's assumptions hold "
    "(no contact begins or ends within the step, no joint at a limit, no velocity at its clip).",
    "1. Arms: each variant on the consistent form (the form whose zero is, to first order, the fixed point of the TD "
    "target MSE_u aims at, so that a variant is judged on the term's physics and not on eq. (6)'s per-second reading "
    "of gamma and R), with the gradient clip apart (Algorithm 1's two steps) and Table 2's lambda, on "
    f"{', '.join(VARIANT_TASKS)} at 1M steps, seeds {VARIANT_SEEDS[0]}-{VARIANT_SEEDS[-1]}, in "
    "results/hjb-variants/<task>/<arm>/seed<k>/. The comparators are the committed clip-apart runs of the same seeds: "
    "`hjbppo-consistent` (the finite difference, *FD*) and `ppo`.",
    "2. Verdicts: per task on the claim's metric and across the four tasks on final return, P(variant > FD) and "
    "P(variant > PPO), with the study's verdict rule and the tie rule.",
    "3. What each outcome means, per variant, across the four tasks: where the CI of P(variant > FD) lies above 0.5 "
    "and that of P(variant > PPO) does not lie below 0.5, **that piece explains the deficit**; where P(variant > FD) "
    "lies above 0.5 and P(variant > PPO) below, **it explains part of it**; otherwise it is **not shown to explain "
    "it**. Where no variant explains any part, the README says the deficit is **the HJB term itself**, as far as "
    "these seeds resolve.",
    "4. The mechanism, reported beside the verdicts (no verdict of its own): two-sample, the share of the "
    "single-sample MSE_f that is variance, 1 - mean(res res') / mean(res^2), per update; smooth-steps, the fraction "
    "of steps kept, per update; simulator-drift, |f_simulator - f_difference| / |f_simulator| (Euclidean norms) per "
    "transition, its median over each update; each as the mean over a run's updates and over seeds. And for every run"
    " of the arms and its comparators, at the end of training, the critic's action sensitivity: on 100 states of the "
    "run's own policy (every 10th state of a 1000-step rollout of its final policy from seed 0), 32 actions each "
    "sampled from that policy, each next state simulated from the saved state; per state the standard deviation of "
    "V(x') over the 32, its mean over the states, relative to the PPO critic of the same seed on the same next "
    "states.",
    "5. The LQR: each variant (simulator-drift: A x + B u; two-sample; smooth-steps, which keeps every step there), 5 "
    "seeds, in the LQR study's table: each critic against V^pi and V*_step."]
