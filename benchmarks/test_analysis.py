"""The study's analysis (benchmarks/analysis/): each statistic against an independent computation (rliable, scipy, a
slow loop, by hand), each section's numbers against its rule computed by hand, and summary.md against the runs."""
import itertools
import os
import re
import sys

import numpy as np
import pytest
from rliable import metrics

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))
from analysis import arms, figures, report, rules, runs, stats  # noqa: E402
from replicate import TASKS, VARIANTS  # noqa: E402


def test_probability_of_improvement_and_verdicts():
    x, y = np.array([[3.0], [5.0], [1.0], [4.0], [9.0]]), np.array([[2.0], [4.0], [6.0], [0.0], [4.0]])
    by_hand = np.mean([1.0 if a > b else 0.5 if a == b else 0.0 for a, b in itertools.product(x[:, 0], y[:, 0])])
    p, (lo, hi) = stats.poi(x, y)
    assert p == pytest.approx(by_hand) and lo <= p <= hi
    assert stats.poi(y + 100, y)[1][0] > 0.5 and stats.poi(y - 100, y)[1][1] < 0.5  # disjoint samples
    rng = np.random.default_rng(0)  # the counted replacement gives rliable's own numbers, ties and NaNs included
    for n, m, tasks in itertools.product((1, 3, 10), (2, 10), (1, 4)):
        a, b = rng.integers(0, 4, (n, tasks)).astype(float), rng.integers(0, 4, (m, tasks)).astype(float)
        b[0, 0] = np.nan if n == 3 else b[0, 0]
        ours, theirs = stats.probability_of_improvement(a, b), metrics.probability_of_improvement(a, b)
        assert ours == theirs or np.isnan(ours) and np.isnan(theirs), (n, m, tasks)
    assert rules.verdict(0.6, 0.9, 10) == "supported" and rules.verdict(0.1, 0.4, 10) == "contradicted"
    assert rules.verdict(0.3, 0.8, 10) == "inconclusive at 10 seeds"
    assert rules.verdict(0.3, 0.8, 10, names=rules.ANCHOR) == "indistinguishable at 10 seeds"
    assert rules.verdict(0.0, 0.0, 1) == "too few seeds (1) for a verdict"
    assert rules.verdict(0.0, 0.4, 3) == "contradicted (interim: 3 of 10 seeds)"
    assert rules.verdict(0.6, 1.0, 4, names=rules.ANCHOR) == "hjbppo's PPO higher (interim: 4 of 10 seeds)"
    assert rules.verdict(0.3, 0.8, 3) == "inconclusive at 3 seeds"
    assert rules.verdict(0.0, 0.4, 5, planned=5) == "contradicted"  # the lambda runs plan 5 seeds, not 10
    assert rules.verdict(0.0, 0.4, 4, planned=5) == "contradicted (interim: 4 of 5 seeds)"
    # "equal performance": inside [0.25, 0.75] supports, excluding 0.5 contradicts, straddling 0.25 or 0.75 is open
    assert rules.verdict(0.3, 0.7, 10, equivalence=True) == "supported"
    assert rules.verdict(0.55, 0.7, 10, equivalence=True) == "supported"  # a difference, but inside the band
    assert rules.verdict(0.55, 0.8, 10, equivalence=True) == "contradicted"
    assert rules.verdict(0.2, 0.7, 10, equivalence=True) == "inconclusive at 10 seeds"


def test_bootstrap_cis_do_not_depend_on_numpys_global_state():
    x, y = np.random.default_rng(1).normal(size=(2, 10, 1))
    np.random.seed(123)
    first = stats.poi(x + 0.5, y), stats.bootstrap(x, stats.mean)
    np.random.seed(456)
    again = stats.poi(x + 0.5, y), stats.bootstrap(x, stats.mean)
    assert np.array_equal(first[0][1], again[0][1]) and np.array_equal(first[1][1], again[1][1])
    assert first[1][1][0, 0] < np.mean(x) < first[1][1][1, 0]


def test_reacher_dip_curve_and_drawdown_by_hand():
    # episodes ending at steps 50, 2048 (update 1), 2049, 4000 (update 2) and 4097 (update 3)
    curve = runs.update_curve([50, 2048, 2049, 4000, 4097], np.array([-60.0, -40, -70, -50, -30]), updates=3)
    assert curve.tolist() == [-50.0, -60.0, -30.0]
    assert stats.drawdown(np.array([-60.0, -50, -65, -55, -40, -48])) == 15.0  # from -50 down to -65
    assert stats.drawdown(np.array([-60.0, -50, -40])) == 0.0


def synthetic_run(steps, returns, last_step, seed=1):
    """A run as runs.load returns it, from hand-made episode ends and returns (progress: one row at the end)."""
    return {"seed": seed, "eval": 0.0, "episodes": {"global_step": np.asarray(steps, float),
                                                    "episodic_return": np.asarray(returns, float)},
            "progress": {"global_step": np.array([last_step], float), "episodic_return": np.array([returns[0]], float),
                         "approx_kl": np.array([0.01]), "explained_variance": np.array([0.9]),
                         "entropy": np.array([1.0])}}


def test_final_return_counts_only_the_episodes_of_the_last_100k_steps():
    steps = np.arange(1000, 300_001, 1000)  # an episode every 1000 steps, return = its end step / 1000
    got = runs.scores(synthetic_run(steps, steps / 1000, last_step=300_000))["final"]
    assert got == pytest.approx(np.mean(np.arange(201, 301)))  # steps 201k..300k; the one at exactly 200k is out


def test_stability_metrics_by_a_slow_loop():
    rng = np.random.default_rng(0)
    returns = np.cumsum(rng.normal(size=300))
    steps = np.arange(1, 301) * 1000
    got = runs.stability(synthetic_run(steps, returns, last_step=300_000))
    spreads = [np.std(returns[i - 49:i + 1]) for i in range(49, 300) if steps[i] > 150_000]
    means = [np.mean(returns[i - 49:i + 1]) for i in range(49, 300)]
    falls = [max(means[:j + 1]) - means[j] for j in range(len(means))]
    assert got["spread"] == pytest.approx(np.mean(spreads)) and got["drawdown"] == pytest.approx(max(falls))
    assert stats.drawdown(np.array([1.0, 3.0, 2.0, 5.0, 1.5, 4.0])) == 3.5  # 5 down to 1.5


def test_policy_step_is_each_runs_median_approx_kl_averaged_over_seeds():
    steps = np.arange(1000, 100_001, 1000)
    scored = []
    for seed, kl in ((1, [0.02, 0.5, 0.01, 0.03]), (2, [0.0, 0.0, 0.04, 0.0])):  # medians 0.025 and 0
        run = synthetic_run(steps, steps / 1000, last_step=100_000, seed=seed)
        scored.append(runs.scores({**run, "progress": {**run["progress"], "approx_kl": np.array(kl)}}))
    assert [r["kl"] for r in scored] == [pytest.approx(0.025), 0.0]
    (row,) = [line for line in report.policy_step_section({("Reacher-v4", "hjbppo"): scored}) if "Reacher" in line]
    assert row.startswith("| Reacher-v4 | 1 |  | 0.013 [") and row.endswith(" |  |")  # mean 0.0125; no ppo runs


def test_across_task_probability_is_the_mean_of_the_per_task_ones():
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(6, 4)) + [0, 1, 2, 0], rng.normal(size=(6, 4))  # [seeds, tasks]
    by_hand = np.mean([np.mean([1.0 if a > b else 0.5 if a == b else 0.0 for a in x[:, t] for b in y[:, t]])
                       for t in range(4)])
    p, (lo, hi) = stats.poi(x, y)
    assert p == pytest.approx(by_hand) and lo < p < hi


def synthetic_scores(rng, shift, seeds=4):
    """{(task, variant): [scores]} for every study cell, random but fixed: shift[variant] moves its returns."""
    return {(t, v): [{"seed": k, "final": 10.0 + shift.get(v, 0.0) + rng.normal(), "auc": 5.0 + rng.normal(),
                      "init": rng.normal(), "kl": rng.uniform(0.01, 0.05), "ev": rng.uniform(0.5, 1.0),
                      "entropy_final": rng.normal(), "entropy_late": rng.normal(), "eval": rng.normal()}
                     for k in range(1, seeds + 1)] for t in TASKS for v in VARIANTS[:3]}


def test_clip_apart_deficit_and_mechanism_by_hand(monkeypatch):
    from scipy.stats import spearmanr, trim_mean
    monkeypatch.setattr(stats, "REPS", 50)  # the point estimates are checked; the CIs' width does not matter here
    rng = np.random.default_rng(3)
    joint = synthetic_scores(rng, {"hjbppo": -4.0, "hjbppo-consistent": -6.0})
    apart = synthetic_scores(rng, {"ppo": 5.0, "hjbppo": -1.0, "hjbppo-consistent": -5.0})
    out = "\n".join(arms.clip_apart_section(joint, apart, []))
    init = {t: np.mean([g["init"] for v in VARIANTS[:3] for g in joint[t, v]]) for t in TASKS}
    ppo = {t: np.mean([g["final"] for g in joint[t, "ppo"]]) for t in TASKS}

    def iqm(arm, v):  # the interquartile mean of all seeds x tasks of normalised final scores
        return trim_mean([(g["final"] - init[t]) / (ppo[t] - init[t]) for t in TASKS for g in arm[t, v]], 0.25)
    for x in ("hjbppo", "hjbppo-consistent"):
        d_joint, d_apart = iqm(joint, "ppo") - iqm(joint, x), iqm(apart, "ppo") - iqm(apart, x)
        cell = r"([-\d.]+) \[.*?\]"
        row = re.search(rf"\n\| {x} \| {cell} \| {cell} \| {cell} \| ([-\d.]+) \[", out)
        assert [float(g) for g in row.groups()] == pytest.approx(
            [d_joint, d_apart, d_joint - d_apart, (d_joint - d_apart) / d_joint], abs=6e-4)
    cells = []  # (task, return, KL ratio, EV gap, entropy gaps) per (task, form) of the joint clip, by a slow loop
    keys = ("final", "kl", "ev", "entropy_final", "entropy_late")
    for t in TASKS:
        mean = {(v, k): np.mean([g[k] for g in joint[t, v]]) for v in VARIANTS[:3] for k in keys}
        for x in ("hjbppo", "hjbppo-consistent"):
            cells.append((t, (mean[x, "final"] - init[t]) / (mean["ppo", "final"] - init[t]),
                          mean[x, "kl"] / mean["ppo", "kl"], mean["ppo", "ev"] - mean[x, "ev"],
                          mean[x, "entropy_final"] - mean["ppo", "entropy_final"],
                          mean[x, "entropy_late"] - mean["ppo", "entropy_late"]))
    ret, kl, ev, ent_final, ent_late = np.array([c[1:] for c in cells]).T
    row = re.search(r"\n\| joint \| 20 \| ([-\d.]+) \[.*?\] \| ([-\d.]+) \[", out)
    assert [float(g) for g in row.groups()] == pytest.approx([spearmanr(ret, kl)[0], spearmanr(ret, ev)[0]], abs=6e-3)
    keep = np.array([c[0] not in rules.SENSITIVITY_DROP for c in cells])  # the sensitivity check: 16 cells
    row = re.search(r"\n\| joint, without the two \| 16 \| ([-\d.]+) \[.*?\] \| ([-\d.]+) \[", out)
    assert [float(g) for g in row.groups()] == pytest.approx([spearmanr(ret[keep], kl[keep])[0],
                                                              spearmanr(ret[keep], ev[keep])[0]], abs=6e-3)
    row = re.search(r"\n\| joint \| 20 \| ([-\d.]+) \[[-\d., ]+\] \| ([-\d.]+) \[[-\d., ]+\] \| (neither|the)", out)
    assert [float(g) for g in row.groups()[:2]] == pytest.approx([spearmanr(ret, ent_final)[0],
                                                                 spearmanr(ret, ent_late)[0]], abs=6e-3)
    first = re.search(r"\| HalfCheetah-v4 \| hjbppo \| ([-\d.]+) \| ([-\d.]+) \| [-\d.]+ \| [-\d.]+ \|\n", out)
    assert [float(g) for g in first.groups()] == pytest.approx([ent_final[0], ent_late[0]], abs=6e-3)
    assert re.search(r"\| Hopper-v4 \| final \| ppo-apart > ppo-joint \| [\d.]+ \[[\d.]+, [\d.]+\] \| apart higher",
                     out)
    assert "| hjbppo-consistent-apart > hjbppo-consistent-joint | final |" in out  # across tasks, each variant


def test_tie_rule_takes_the_union_of_the_cis_at_twenty_seeds_near_a_threshold(monkeypatch):
    """Near a threshold poi's CI is the union of rliable's CIs at resampling seeds SEED..SEED+19 (recomputed here
    seed by seed); away from every threshold it is the one seed's CI."""
    monkeypatch.setattr(stats, "REPS", 500)
    rng = np.random.default_rng(4)
    x, y = rng.normal(size=(10, 1)), rng.normal(size=(10, 1))
    cis = {}
    for shift in np.linspace(0, 1.5, 61):  # a comparison whose seed-0 lower bound lies near 0.5, and one far away
        ci = stats.bootstrap((x + shift, y), stats.probability_of_improvement)[1].ravel()
        near = min(abs(b - t) for b in ci for t in (0.25, 0.5, 0.75)) < rules.TIE_EDGE
        cis.setdefault(near, (shift, ci))
    shift, ci = cis[True]
    union = [stats.bootstrap((x + shift, y), stats.probability_of_improvement, seed=k)[1].ravel() for k in range(20)]
    assert list(stats.poi(x + shift, y)[1]) == [min(c[0] for c in union), max(c[1] for c in union)]
    shift, ci = cis[False]
    assert list(stats.poi(x + shift, y)[1]) == list(ci)


def test_spearman_ci_resamples_are_scipys_rho_and_the_detectable_effect_is_the_analytic_one():
    """The vectorised rho of every resample is scipy's spearmanr of that resample (ties included); without ties the
    permutation standard deviation of P(X > Y) is sqrt((n + m + 1) / (12 n m)) (Mann-Whitney's null variance)."""
    from scipy.stats import norm, spearmanr
    rng = np.random.default_rng(5)
    ret, a, b = rng.normal(size=(3, 12))
    a[:4] = 1.0  # ties
    point, lo, hi = stats.spearman_ci(ret, a, b)
    assert point == pytest.approx([spearmanr(ret, a)[0], spearmanr(ret, b)[0],
                                   abs(spearmanr(ret, a)[0]) - abs(spearmanr(ret, b)[0])])
    idx = np.random.default_rng(0).integers(0, 12, (300, 12))  # resamples, as the CI draws them
    slow = np.array([spearmanr(ret[i], a[i])[0] for i in idx])
    np.testing.assert_allclose(stats.spearman_rows(ret[idx], a[idx]), slow, rtol=1e-12, atol=1e-12)
    assert lo[0] < point[0] < hi[0] and lo[2] < hi[2]
    x, y = rng.normal(size=10), rng.normal(size=10) + 5
    analytic = (norm.ppf(0.975) + norm.ppf(0.8)) * np.sqrt(21 / 1200)
    assert stats.detectable(x, y, reps=20000) == pytest.approx(analytic, rel=0.02)
    assert stats.detectable(np.zeros(10), np.zeros(10)) == 0.0  # all tied: no comparison can detect anything


def step_run(seed, dips, kl):
    """A 40-update Reacher-v4 run: one episode ending in each update, return -10, or falling to -20 from update 20
    on where it dips (drawdown 10); approx_kl constant."""
    steps = np.arange(1, 41) * 2048.0
    returns = np.where((np.arange(1, 41) >= 20) & dips, -20.0, -10.0)
    return {"seed": seed, "eval": 0.0, "episodes": {"global_step": steps, "episodic_return": returns},
            "progress": {"global_step": steps, "episodic_return": returns, "approx_kl": np.full(40, kl)}}


@pytest.mark.parametrize("arm_dips,word", [(20, "not the step"), (1, "the step explains it"), (8, "partly")])
def test_step_test_counts_dips_and_reads_them_by_its_rule(monkeypatch, arm_dips, word):
    """ppo dips in 20 of 30 runs, hjbppo in none; the smaller-step arms in arm_dips: Fisher's test (scipy's) and rule
    5's reading, by hand: like PPO, like HJBPPO, or in between."""
    from scipy.stats import fisher_exact
    dips = {"ppo": 20, "hjbppo": 0, "hjbppo-consistent": 0, **{a: arm_dips for a in rules.STEP_ARMS}}
    kls = {"ppo": 0.008, "hjbppo": 0.004, "hjbppo-consistent": 0.006, **{a: 0.005 for a in rules.STEP_ARMS}}
    test = {v: [runs.step_scores(step_run(41 + k, k < dips[v], kls[v])) for k in range(30)] for v in dips}
    monkeypatch.setattr(stats, "REPS", 50)
    out = "\n".join(arms.step_section({v: [] for v in rules.PILOT_VARIANTS}, [], test, []))
    for arm in rules.STEP_ARMS:
        row = [c.strip() for c in next(line for line in out.splitlines() if line.startswith(f"| {arm} |")).split("|")]
        assert row[3] == f"{arm_dips} of 30" and row[6] == "0.005" and row[7] == "1.25"
        assert row[4] == f"{fisher_exact([[arm_dips, 30 - arm_dips], [20, 10]])[1]:.2g}"  # as printed: 2 digits
        assert row[5] == f"{fisher_exact([[arm_dips, 30 - arm_dips], [0, 30]])[1]:.2g}"
        assert row[10] == {"not the step": "like PPO", "the step explains it": "like HJBPPO", "partly": "between"}[word]
    assert f"Verdict (rule 5): **{word}**." in out


def test_early_dip_rule_is_the_absolute_one_on_reacher_and_scales_with_the_range():
    """Rule 4 of the early dips: the threshold is 5 / Reacher-v4's range, so a Reacher-v4 run dips exactly when its
    drawdown exceeds 5; on a task with ten times the range, ten times the fall."""
    rng = np.random.default_rng(2)
    joint = {(t, v): [{"seed": k, "init": -5.0, "final": 40.0 if t == "Reacher-v4" else 445.0}
                      for k in range(1, 4)] for t in TASKS for v in VARIANTS[:3]}
    init, ppo_final = runs.normaliser(joint, TASKS)
    scale = dict(zip(TASKS, ppo_final - init))
    threshold = rules.STEP_DIP / scale["Reacher-v4"]
    for fall in rng.uniform(0, 10, 50):
        run = step_run(1, True, 0.01)
        run["episodes"]["episodic_return"] = np.where(run["episodes"]["episodic_return"] < -15, -10 - fall, -10.0)
        assert runs.early_drawdown(run) == pytest.approx(fall)
        assert (runs.early_drawdown(run) / scale["Reacher-v4"] > threshold) == (fall > 5)
        run["episodes"]["episodic_return"] *= 10  # ten times the fall, on Ant-v4's ten times larger range
        assert (runs.early_drawdown(run) / scale["Ant-v4"] > threshold) == (fall > 5)
    curve = runs.update_curve([2048, 3 * 2048], np.array([-1.0, -3.0]), updates=4)
    assert np.isnan(curve[1]) and np.isnan(curve[3]) and curve[0] == -1 and curve[2] == -3


def test_the_forest_figure_plots_summary_mds_verdict_numbers():
    """The README's figure, drawn from the committed summary.md: every plotted point and CI is the P(X > PPO) [CI] of
    that task, form and clip in summary.md's tables (read here cell by cell), 40 of them, and the 4 across-task P
    on final return."""
    text = open(os.path.join(os.path.dirname(HERE), "results", "summary.md")).read()
    expected = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        for col, clip in ((3, "joint"), (2, "apart")):  # the study's table has a claim column, the clip-apart's not
            if len(cells) > col + 1 and re.fullmatch(r"(hjbppo|hjbppo-consistent)(-apart)? > ppo(-apart)?", cells[col]):
                form = cells[col].split(" > ")[0].removesuffix("-apart")
                if cells[col].endswith("ppo-apart") == (clip == "apart") and cells[0] in TASKS:
                    p, lo, hi = map(float, re.findall(r"[\d.]+", cells[col + 1]))
                    expected[cells[0], figures.FOREST[form, clip]] = (p, lo, hi)
        across = {"joint": (0, 3, 4), "apart": (0, 1, 2)}  # (comparison, metric, P) columns of the two tables
        for clip, (c, m, v) in across.items():
            if len(cells) > v and cells[m] == "final" and re.fullmatch(
                    r"(hjbppo|hjbppo-consistent) vs ppo" if clip == "joint" else
                    r"(hjbppo|hjbppo-consistent)-apart > ppo-apart", cells[c]):
                form = re.split(r" vs | > |-apart", cells[c])[0]
                expected["across tasks", figures.FOREST[form, clip]] = tuple(map(float, re.findall(r"[\d.]+",
                                                                                                  cells[v])))
    ax = figures.forest_figure(text).axes[0]
    tasks = [label.get_text().split(" (")[0] for label in ax.get_yticklabels()]
    plotted = {}
    for container in ax.containers:
        line, _, (bars,) = container.lines
        for x, y, segment in zip(line.get_xdata(), line.get_ydata(), bars.get_segments()):
            plotted[tasks[round(y)], container.get_label()] = (x, segment[0][0], segment[1][0])
    assert len(expected) == 44 and plotted.keys() == expected.keys()
    for key, values in expected.items():
        assert plotted[key] == pytest.approx(values, abs=1e-9), key


def test_fresh_anchor_rows_are_the_two_arms_probability_of_improvement():
    fresh = {}
    for variant, base in (("ppo", 1400.0), ("sb3-ppo", 1500.0)):
        fresh["HalfCheetah-v4", variant] = [synthetic_run([1000, 999_000], [base + k, base + 2 * k], 999_424, seed=k)
                                            for k in range(21, 41)]
    out = "\n".join(arms.fresh_section({k: [runs.scores(r) for r in v] for k, v in fresh.items()}, []))
    row = next(line for line in out.splitlines() if line.startswith("| HalfCheetah-v4 | final | 20 |"))
    assert "| 0.00 [0.00, 0.00] | SB3 higher |" in row  # every fresh sb3 seed ends above every ppo seed
    assert "| 1461.0 [" in row and "| 1561.0 [" in row  # the last-100k episodes: base + 2k, k = 21..40, mean 61


# ----------------------------------------------------------------------------- the committed runs
RESULTS = os.path.join(os.path.dirname(HERE), "results")


@pytest.fixture(scope="module")
def committed():
    import plot
    return plot.load_tables(RESULTS)


def rliable_interval(scores, func, seed, reps):
    """rliable's own stratified bootstrap, as the analysis called it before: NumPy's global generator seeded."""
    from rliable import library as rly

    np.random.seed(seed)
    point, ci = rly.get_interval_estimates({"x": scores}, func, reps=reps, confidence_interval_size=0.95)
    return np.ravel(point["x"]), np.asarray(ci["x"]).reshape(2, -1)


@pytest.mark.xdist_group("committed")  # one worker loads the committed runs once
def test_the_vectorised_bootstrap_is_rliables_loop_on_every_verdict_tables_statistic(committed):
    """Each kind of comparison summary.md's verdict tables make, on the committed runs: stats.bootstrap's point and
    CI equal rliable.library.get_interval_estimates' (its per-resample loop) bit for bit, at two resampling seeds.
    The statistics stand in for rliable's metrics.probability_of_improvement, metrics.aggregate_iqm and the mean."""
    study, apart, fresh = committed["study"][0], committed["apart"][0], committed["fresh"][0]
    sweep, step = committed["sweep"][0], committed["step"][0]

    def col(group, metric):
        return np.array([[g[metric]] for g in group])

    tasks = list(TASKS)
    init, ppo_final = runs.normaliser(study, tasks)

    def matrix(s, v, metric="final"):
        return runs.score_matrix(s, v, metric, tasks, 10)

    def deficit(pj, xj, pa, xa):  # rule 3, as the loop computed it: rliable's IQM of each arm, one resample a call
        n = [metrics.aggregate_iqm((m - init) / (ppo_final - init)) for m in (pj, xj, pa, xa)]
        d_joint, d_apart = n[0] - n[1], n[2] - n[3]
        return np.array([d_joint, d_apart, d_joint - d_apart, (d_joint - d_apart) / d_joint])

    def poi(x, y):
        return metrics.probability_of_improvement(x, y)

    def mean_loop(x):
        return np.array([np.mean(x)])

    def iqm_loop(x):
        return np.array([metrics.aggregate_iqm(x)])

    cases = [  # (what, scores, rliable's statistic, ours)
        ("per-task P, study", (col(study["Hopper-v4", "hjbppo"], "final"), col(study["Hopper-v4", "ppo"], "final")),
         poi, stats.probability_of_improvement),
        ("stability, negated", (-col(study["Reacher-v4", "hjbppo"], "spread"),
                                -col(study["Reacher-v4", "ppo"], "spread")), poi, stats.probability_of_improvement),
        ("across tasks", (matrix(study, "hjbppo"), matrix(study, "ppo")), poi, stats.probability_of_improvement),
        ("clip apart against joint", (matrix(apart, "hjbppo", "auc"), matrix(study, "hjbppo", "auc")), poi,
         stats.probability_of_improvement),
        ("the anchor on fresh seeds", (col(fresh["HalfCheetah-v4", "ppo"], "final"),
                                       col(fresh["HalfCheetah-v4", "sb3-ppo"], "final")), poi,
         stats.probability_of_improvement),
        ("unequal seed counts", (col(study["Ant-v4", "hjbppo"], "final")[:7], col(study["Ant-v4", "ppo"], "final")),
         poi, stats.probability_of_improvement),
        ("a mean, the tables", col(study["HalfCheetah-v4", "ppo"], "final"), mean_loop, stats.mean),
        ("a mean, lambda", col(sweep["Hopper-v4", "hjbppo", 0.01], "auc"), mean_loop, stats.mean),
        ("a mean, the step test", np.array([[g["last"]] for g in step["ppo"]]), mean_loop, stats.mean),
        ("IQM of normalised scores", (matrix(study, "hjbppo-consistent") - init) / (ppo_final - init), iqm_loop,
         stats.iqm),
    ]
    for what, scores, theirs, ours in cases:
        for seed in (0, 7):
            want = rliable_interval(scores, theirs, seed, reps=300)
            got = stats.bootstrap(scores, ours, seed=seed, reps=300)
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1]), (what, seed, got, want)
    arms = (matrix(study, "ppo"), matrix(study, "hjbppo"), matrix(apart, "ppo"), matrix(apart, "hjbppo"))
    want = rliable_interval(arms, deficit, 0, reps=300)

    def deficit_ours(pj, xj, pa, xa):  # arms.clip_apart_section's, over all resamples at once
        n = [stats.iqm((m - init) / (ppo_final - init)) for m in (pj, xj, pa, xa)]
        d_joint, d_apart = n[0] - n[1], n[2] - n[3]
        return np.stack([d_joint, d_apart, d_joint - d_apart, (d_joint - d_apart) / d_joint], -1)
    got = stats.bootstrap(arms, deficit_ours, seed=0, reps=300)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


@pytest.mark.xdist_group("committed")
def test_summary_md_is_what_the_committed_runs_give(committed):
    """results/summary.md, regenerated from the committed runs (10,000 resamples, seed 0), byte for byte."""
    import plot

    with open(os.path.join(RESULTS, "summary.md")) as f:
        assert plot.summary(committed) == f.read()


def test_dip_test_counts_each_seed_once_when_pooled(monkeypatch):
    """Hand-made drawdowns: ppo dips on even seeds, sb3-ppo on seeds above 20, hjbppo never. The test's rows count
    seeds 8-27 and 11-27; the pooled row takes the study's seeds 1-7 and the test's 8-27, each once (the study's
    runs at seeds 8-10 do not count again; the consistent form, not in the test, is the study's seeds 1-10); Fisher's p
    is scipy's."""
    from scipy.stats import fisher_exact
    monkeypatch.setattr(stats, "REPS", 50)
    fall = {"ppo": lambda s: 9.0 if s % 2 == 0 else 1.0, "hjbppo": lambda s: 1.0,
            "sb3-ppo": lambda s: 9.0 if s > 20 else 1.0, "hjbppo-consistent": lambda s: 1.0}
    study = {("Reacher-v4", v): [{"seed": s, "early": fall[v](s) + 100 * (s > 7)} for s in range(1, 11)]
             for v in fall}  # at seeds 8-10 the study's runs would all dip: they must not be counted
    dip = {("Reacher-v4", v): [{"seed": s, "early": fall[v](s)} for s in rules.DIP_SEEDS] for v in rules.DIP_VARIANTS}
    out = "\n".join(arms.dip_test_section(study, dip))
    rows = {tuple(c.strip() for c in line.split("|")[1:3]): [c.strip() for c in line.split("|")[3:-1]]
            for line in out.splitlines() if re.match(r"\| \d+-\d+ \|", line)}
    assert rows["8-27", "ppo"][0] == "10 of 20" and rows["11-27", "ppo"][0] == "8 of 17"  # even seeds 12..26
    assert rows["8-27", "sb3-ppo"][0] == "7 of 20" and rows["8-27", "hjbppo"][0] == "0 of 20"
    assert rows["8-27", "sb3-ppo"][2] == f"{fisher_exact([[7, 13], [10, 10]])[1]:.2g}"
    assert rows["1-10", "ppo"][0] == "6 of 10"  # the study's own rows: seeds 2, 4, 6 and all of 8-10
    pooled = dict(re.findall(r"\| ([\w-]+) \| 1-\d+ \| (\d+ of \d+) \|", out))
    assert pooled == {"ppo": "13 of 27", "hjbppo": "0 of 27", "sb3-ppo": "7 of 27", "hjbppo-consistent": "3 of 10"}


@pytest.mark.parametrize("shift,word", [(0.0, "not shown to explain it"), (5.0, "it explains part of it"),
                                        (20.0, "that piece explains the deficit")])
def test_the_variants_reading_follows_its_rule(monkeypatch, shift, word):
    """FD (the clip-apart consistent form) ends at 0-9 by seed, PPO at 10-19; a variant at FD + shift: level with
    FD, between the two (above FD, below PPO), or above both. Rule 3's reading, per arm, and the section's verdicts."""
    from analysis import variants
    monkeypatch.setattr(stats, "REPS", 200)
    seeds = rules.VARIANT_SEEDS

    def cell(base):
        return [{"seed": k, "final": base + k - 1.0, "auc": base + k - 1.0} for k in seeds]
    apart = {(t, v): cell(b) for t in rules.VARIANT_TASKS for v, b in (("hjbppo-consistent", 0.0), ("ppo", 10.0))}
    hjb = {(t, a): cell(shift) for t in rules.VARIANT_TASKS for a in rules.VARIANT_ARMS}
    out = "\n".join(variants.variants_section(hjb, apart, []))
    for arm in rules.VARIANT_ARMS:
        assert re.search(rf"\| {arm} \| [\d.]+ \[[\d., ]+\] \| [^|]+ \| [\d.]+ \[[\d., ]+\] \| [^|]+ \| {word} \|", out)
    assert ("Reading (rule 3): no variant explains any part of it" in out) == (word == "not shown to explain it")
    assert variants.reading((0.6, 0.9), (0.4, 0.6)) == "that piece explains the deficit"
    assert variants.reading((0.6, 0.9), (0.1, 0.4)) == "it explains part of it"
    assert variants.reading((0.4, 0.9), (0.6, 0.9)) == "not shown to explain it"
    assert "(no run of the arm has finished yet)" in "\n".join(variants.variants_section({}, apart, []))
