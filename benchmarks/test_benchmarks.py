"""Tests of the sweep (local and a real SLURM), its restart after a kill, and the study's statistics."""
import contextlib
import csv
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import actor_share  # noqa: E402
from rliable import metrics  # noqa: E402
import plot  # noqa: E402

TINY = ["--tasks", "Reacher-v4", "--variants", "ppo", "hjbppo", "--seeds", "1", "--total-timesteps", "2048",
        "--lambda-tasks", "--arms"]
TIMING = {"sps", "rollout_s", "update_s"}


def sweep(*argv, **kwargs):
    return subprocess.run([sys.executable, os.path.join(HERE, "replicate.py"), *argv], capture_output=True, text=True,
                          check=False, **kwargs)


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def run_files(results, task, variant, seed):
    """What a run leaves that must not depend on where it ran: logs less timing, and the evaluation."""
    d = os.path.join(results, task, variant, f"seed{seed}")
    progress = [{k: v for k, v in r.items() if k not in TIMING} for r in read_csv(os.path.join(d, "progress.csv"))]
    with open(os.path.join(d, "eval.json")) as f:
        return progress, read_csv(os.path.join(d, "episodes.csv")), json.load(f)


@pytest.fixture(scope="module")
def local_results(tmp_path_factory):
    results = str(tmp_path_factory.mktemp("local"))
    proc = sweep(*TINY, "--results", results, "--launcher", "local", "--workers", "2")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return results


def slurm_available():
    if shutil.which("sbatch") is None:
        return False
    return subprocess.run(["sinfo", "-h"], capture_output=True, check=False).returncode == 0


@pytest.mark.skipif(not slurm_available(), reason="no SLURM here: sbatch/sinfo missing or no controller answers "
                                                  "(bash benchmarks/slurm_cluster.sh starts one)")
@pytest.mark.xdist_group("local_results")  # one worker sweeps it once
def test_slurm_launcher_gives_the_local_launchers_results(local_results, tmp_path):
    proc = sweep(*TINY, "--results", str(tmp_path), "--launcher", "slurm", "--time-min", "10", timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "SLURM job array" in proc.stdout and "2/2 jobs complete" in proc.stdout
    for variant in ("ppo", "hjbppo"):
        assert run_files(str(tmp_path), "Reacher-v4", variant, 1) == run_files(local_results, "Reacher-v4", variant, 1)


def children(pid):
    """The processes whose parent is `pid`, read from /proc (the sweep's jobs run in sessions of their own)."""
    kids = []
    for stat in os.listdir("/proc"):
        with contextlib.suppress(OSError, ValueError):
            with open(f"/proc/{stat}/stat") as f:
                if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                    kids.append(int(stat))
    return kids


def kill_tree(pid):
    """SIGKILL a process and all its descendants, out of its process group as they are."""
    os.kill(pid, signal.SIGSTOP)  # it starts nothing while its tree is read
    tree = [pid]
    for p in tree:
        tree += children(p)
    for p in tree:
        os.kill(p, signal.SIGKILL)


def killed_then_rerun(tmp_path, variants, **extra):
    """Start a sweep of `variants` on Reacher-v4 (6 updates, a checkpoint every 2), SIGKILL it and its runs once each
    has logged 4 updates, rerun it; each run's config.json records its resume (exact, but for SB3's fresh
    episodes). Returns the progress.csv paths."""
    argv = ["--tasks", "Reacher-v4", "--variants", *variants, "--sb3-tasks", "Reacher-v4", "--seeds", "1",
            "--lambda-tasks", "--arms", "--total-timesteps", "12288", "--checkpoint-every", "2", "--results", str(tmp_path),
            "--workers", str(len(variants))]
    proc = subprocess.Popen([sys.executable, os.path.join(HERE, "replicate.py"), *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    progress = [tmp_path / "Reacher-v4" / v / "seed1" / "progress.csv" for v in variants]
    deadline = time.time() + 300
    while time.time() < deadline and not all(p.exists() and len(p.read_text().splitlines()) > 4 for p in progress):
        time.sleep(0.05)
    kill_tree(proc.pid)  # the sweep and its runs, at once, as a machine going away would
    proc.wait()
    assert all(p.exists() and len(read_csv(p)) >= 4 for p in progress), "a run did not get past its second checkpoint"
    assert not any((p.parent / "eval.json").exists() for p in progress), "the kill came too late to test anything"
    rerun = sweep(*argv, timeout=600)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert f"{len(variants)}/{len(variants)} jobs complete, 0 failed" in rerun.stdout
    for p in progress:
        rows = read_csv(p)
        assert [int(r["update"]) for r in rows] == list(range(1, 7))  # every update once: 6 rollouts
        assert [int(r["global_step"]) for r in rows] == [2048 * k for k in range(1, 7)]
        steps = [int(r["global_step"]) for r in read_csv(p.parent / "episodes.csv")]
        assert steps == sorted(set(steps)) and steps[-1] <= 12288  # no episode logged twice
        assert (p.parent / "eval.json").exists()
        resumes = json.loads((p.parent / "config.json").read_text())["resumes"]  # a run started over has none
        exact = "fresh episodes" if p.parent.parent.name == "sb3-ppo" else "exact"
        assert resumes and all(r["env_state"] == exact and r["global_step"] >= 2048 for r in resumes), resumes
    again = sweep(*argv, timeout=120)  # a finished sweep is all skips
    assert again.returncode == 0 and again.stdout.count(": skipped") == len(variants)
    return progress


def test_killed_sweep_rerun_finishes_every_run_once(tmp_path):
    killed_then_rerun(tmp_path, ("ppo", "hjbppo"))


def test_killed_sb3_run_resumes_from_its_checkpoint(tmp_path):
    (progress,) = killed_then_rerun(tmp_path, ("sb3-ppo",))
    assert (progress.parent / "checkpoint.zip").exists()
    resumes = json.loads((progress.parent / "config.json").read_text())["resumes"]
    assert all(r["engine"] == "benchmarks/sb3_ppo.py" for r in resumes), resumes


def test_ctrl_c_checkpoints_the_running_job_and_starts_no_other(tmp_path):
    argv = ["--tasks", "Reacher-v4", "--variants", "ppo", "hjbppo", "--sb3-tasks", "--seeds", "1", "--lambda-tasks",
            "--arms", "--total-timesteps", "12288", "--checkpoint-every", "100", "--results", str(tmp_path), "--workers", "1"]
    proc = subprocess.Popen([sys.executable, os.path.join(HERE, "replicate.py"), *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,  # as a terminal's foreground job
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # pytest run under `&`
    progress = tmp_path / "Reacher-v4" / "ppo" / "seed1" / "progress.csv"
    deadline = time.time() + 300
    while time.time() < deadline and not (progress.exists() and len(progress.read_text().splitlines()) > 3):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C: the terminal signals its whole foreground process group
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, out + err
    assert "stopped by SIGINT: 0/2 jobs complete, 1 checkpointed, 0 failed" in out
    assert re.search(r"\[1/2\] Reacher-v4/ppo/seed1: stopped in [\d.]+ min \| failures 0 \| stopping\n", out), out
    assert not (tmp_path / "Reacher-v4" / "hjbppo").exists()  # no job started after the signal
    log = (tmp_path / ".jobs" / "Reacher-v4" / "ppo" / "seeds1.log").read_text()
    assert log.count("SIGINT: stopping after this step") == 1  # the signal reached the run once, not twice
    logged = len(read_csv(progress))  # no periodic checkpoint at --checkpoint-every 100: this one is the stop's
    assert f"interrupted at update {logged}/6" in log and logged < 6
    rerun = sweep(*argv, timeout=300)
    assert rerun.returncode == 0 and "2/2 jobs complete, 0 failed" in rerun.stdout, rerun.stdout + rerun.stderr
    assert [int(r["update"]) for r in read_csv(progress)] == list(range(1, 7))


def test_sb3_run_checkpoints_the_update_it_is_in_on_sigint(tmp_path):
    run = tmp_path / "run"
    argv = [sys.executable, os.path.join(HERE, "sb3_ppo.py"), "--env-id", "Reacher-v4", "--total-timesteps", "12288",
            "--checkpoint-every", "100", "--run-dir", str(run)]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline and not ((run / "progress.csv").exists() and
                                          len((run / "progress.csv").read_text().splitlines()) > 3):
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, out + err
    logged = len(read_csv(run / "progress.csv"))  # the update under way finishes, then the checkpoint: no periodic one
    assert f"interrupted at update {logged};" in err and 3 <= logged < 6 and (run / "checkpoint.zip").exists()
    config = json.loads((run / "config.json").read_text())
    assert config["versions"]["cpu"] == torch.backends.cpu.get_cpu_capability()
    resumed = subprocess.run(argv, capture_output=True, text=True, timeout=300, check=False)
    assert resumed.returncode == 0 and f"resuming {run} at update {logged}" in resumed.stdout, resumed.stderr
    assert [int(r["update"]) for r in read_csv(run / "progress.csv")] == list(range(1, 7))


def test_a_run_that_outlives_a_killed_sweep_finishes_and_is_not_trained_twice(tmp_path):
    argv = ["--tasks", "Reacher-v4", "--variants", "ppo", "--sb3-tasks", "--seeds", "1", "--lambda-tasks",
            "--arms", "--total-timesteps", "17000", "--checkpoint-every", "2", "--results", str(tmp_path), "--workers", "1"]
    proc = subprocess.Popen([sys.executable, os.path.join(HERE, "replicate.py"), *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    run = tmp_path / "Reacher-v4" / "ppo" / "seed1"
    deadline = time.time() + 300
    while time.time() < deadline and not ((run / "progress.csv").exists() and
                                          len((run / "progress.csv").read_text().splitlines()) > 3):
        time.sleep(0.05)
    (job,) = children(proc.pid)
    os.kill(job, signal.SIGSTOP)  # held until the rerun has looked, however fast this machine trains
    os.kill(proc.pid, signal.SIGKILL)  # the sweep alone; its run lives on
    proc.wait()
    rerun = sweep(*argv, timeout=120)
    os.kill(job, signal.SIGCONT)
    assert rerun.returncode == 1 and "0/1 jobs complete, 0 failed, 1 busy in another process" in rerun.stdout
    while time.time() < deadline and not (run / "eval.json").exists():
        time.sleep(0.2)
    rows = read_csv(run / "progress.csv")
    assert [int(r["update"]) for r in rows] == list(range(1, 9))  # one writer: every update once, none resumed
    final = sweep(*argv, timeout=120)
    assert final.returncode == 0 and ": skipped" in final.stdout


def test_a_run_locked_by_a_trainer_outside_the_sweep_is_busy_not_restarted_nor_failed(tmp_path):
    """A real process holds the run's own lock (as `hjbppo.py --resume` of it would): the sweep reports the run busy,
    naming the holder, leaves its directory as it was, and trains the other run; once the holder ends, it trains it."""
    argv = ["--tasks", "Reacher-v4", "--variants", "ppo", "hjbppo", "--sb3-tasks", "--seeds", "1", "--lambda-tasks",
            "--arms", "--total-timesteps", "2048", "--results", str(tmp_path), "--workers", "1", "--engine", "hjbppo"]
    run = tmp_path / "Reacher-v4" / "ppo" / "seed1"
    run.mkdir(parents=True)
    (run / "progress.csv").write_text("left as it is\n")
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; sys.path.insert(0, sys.argv[1]); import hjbppo; "
                               "lock = hjbppo.lock_run_dir(sys.argv[2]); print('locked', flush=True); time.sleep(300)",
                               os.path.dirname(HERE), str(run)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline() == "locked\n"
    try:
        busy = sweep(*argv, timeout=300)
    finally:
        holder.kill()
        holder.wait()
    assert busy.returncode == 1 and "1/2 jobs complete, 0 failed, 1 busy in another process" in busy.stdout, busy.stdout
    assert f"{run} is being trained by pid {holder.pid} on host {os.uname().nodename}" in busy.stdout
    assert (run / "progress.csv").read_text() == "left as it is\n" and not (run / "config.json").exists()
    assert (tmp_path / "Reacher-v4" / "hjbppo" / "seed1" / "eval.json").exists()
    shutil.rmtree(run)  # not a run: the sweep would start it over all the same (no checkpoint)
    after = sweep(*argv, timeout=300)
    assert after.returncode == 0 and (run / "eval.json").exists(), after.stdout


def test_a_failing_run_is_reported_and_the_sweep_goes_on(tmp_path):
    blocker = tmp_path / "Reacher-v4" / "hjbppo"
    blocker.mkdir(parents=True)
    (blocker / "seed1").write_text("a file where the run directory should go")
    proc = sweep(*TINY, "--results", str(tmp_path), timeout=300)
    assert proc.returncode == 1
    assert "Reacher-v4/hjbppo/seed1: failed" in proc.stdout and "1/2 jobs complete, 1 failed" in proc.stdout
    assert (tmp_path / "Reacher-v4" / "ppo" / "seed1" / "eval.json").exists()


# ----------------------------------------------------------------------------- statistics
@pytest.mark.xdist_group("local_results")  # one worker sweeps it once
def test_scores_match_the_logs_by_hand(local_results):
    d = os.path.join(local_results, "Reacher-v4", "ppo", "seed1")
    (run,) = plot.load(local_results)[0][("Reacher-v4", "ppo")]
    episodes, progress = read_csv(os.path.join(d, "episodes.csv")), read_csv(os.path.join(d, "progress.csv"))
    last_step = int(progress[-1]["global_step"])
    final = [float(e["episodic_return"]) for e in episodes if int(e["global_step"]) > last_step - 100_000]
    got = plot.scores(run)
    assert got["final"] == pytest.approx(sum(final) / len(final))
    assert got["auc"] == pytest.approx(sum(float(r["episodic_return"]) for r in progress) / len(progress))
    assert got["init"] == float(progress[0]["episodic_return"])
    with open(os.path.join(d, "eval.json")) as f:
        assert got["eval"] == json.load(f)["mean"]


def test_probability_of_improvement_and_verdicts():
    x, y = np.array([[3.0], [5.0], [1.0], [4.0], [9.0]]), np.array([[2.0], [4.0], [6.0], [0.0], [4.0]])
    by_hand = np.mean([1.0 if a > b else 0.5 if a == b else 0.0 for a, b in itertools.product(x[:, 0], y[:, 0])])
    p, (lo, hi) = plot.poi(x, y)
    assert p == pytest.approx(by_hand) and lo <= p <= hi
    assert plot.poi(y + 100, y)[1][0] > 0.5 and plot.poi(y - 100, y)[1][1] < 0.5  # disjoint samples
    rng = np.random.default_rng(0)  # the counted replacement gives rliable's own numbers, ties and NaNs included
    for n, m, tasks in itertools.product((1, 3, 10), (2, 10), (1, 4)):
        a, b = rng.integers(0, 4, (n, tasks)).astype(float), rng.integers(0, 4, (m, tasks)).astype(float)
        b[0, 0] = np.nan if n == 3 else b[0, 0]
        ours, theirs = plot.probability_of_improvement(a, b), metrics.probability_of_improvement(a, b)
        assert ours == theirs or np.isnan(ours) and np.isnan(theirs), (n, m, tasks)
    assert plot.verdict(0.6, 0.9, 10) == "supported" and plot.verdict(0.1, 0.4, 10) == "contradicted"
    assert plot.verdict(0.3, 0.8, 10) == "inconclusive at 10 seeds"
    assert plot.verdict(0.3, 0.8, 10, names=plot.ANCHOR) == "indistinguishable at 10 seeds"
    assert plot.verdict(0.0, 0.0, 1) == "too few seeds (1) for a verdict"
    assert plot.verdict(0.0, 0.4, 3) == "contradicted (interim: 3 of 10 seeds)"
    assert plot.verdict(0.6, 1.0, 4, names=plot.ANCHOR) == "hjbppo's PPO higher (interim: 4 of 10 seeds)"
    assert plot.verdict(0.3, 0.8, 3) == "inconclusive at 3 seeds"
    assert plot.verdict(0.0, 0.4, 5, planned=5) == "contradicted"  # the lambda runs plan 5 seeds, not 10
    assert plot.verdict(0.0, 0.4, 4, planned=5) == "contradicted (interim: 4 of 5 seeds)"
    # "equal performance": inside [0.25, 0.75] supports, excluding 0.5 contradicts, straddling 0.25 or 0.75 is open
    assert plot.verdict(0.3, 0.7, 10, equivalence=True) == "supported"
    assert plot.verdict(0.55, 0.7, 10, equivalence=True) == "supported"  # a difference, but inside the band
    assert plot.verdict(0.55, 0.8, 10, equivalence=True) == "contradicted"
    assert plot.verdict(0.2, 0.7, 10, equivalence=True) == "inconclusive at 10 seeds"


def test_bootstrap_cis_do_not_depend_on_numpys_global_state():
    x, y = np.random.default_rng(1).normal(size=(2, 10, 1))
    np.random.seed(123)
    first = plot.poi(x + 0.5, y), plot.bootstrap(x, lambda s: np.array([np.mean(s)]))
    np.random.seed(456)
    again = plot.poi(x + 0.5, y), plot.bootstrap(x, lambda s: np.array([np.mean(s)]))
    assert np.array_equal(first[0][1], again[0][1]) and np.array_equal(first[1][1], again[1][1])
    assert first[1][1][0, 0] < np.mean(x) < first[1][1][1, 0]


def test_reacher_dip_curve_and_drawdown_by_hand():
    # episodes ending at steps 50, 2048 (update 1), 2049, 4000 (update 2) and 4097 (update 3)
    curve = plot.update_curve([50, 2048, 2049, 4000, 4097], np.array([-60.0, -40, -70, -50, -30]), updates=3)
    assert curve.tolist() == [-50.0, -60.0, -30.0]
    assert plot.drawdown(np.array([-60.0, -50, -65, -55, -40, -48])) == 15.0  # from -50 down to -65
    assert plot.drawdown(np.array([-60.0, -50, -40])) == 0.0


@pytest.mark.xdist_group("local_results")  # one worker sweeps it once
def test_plot_draws_a_partial_sweep_and_lists_what_is_missing(local_results, tmp_path):
    results = tmp_path / "results"
    shutil.copytree(local_results, results)
    unfinished = results / "Reacher-v4" / "hjbppo" / "seed2"
    shutil.copytree(results / "Reacher-v4" / "hjbppo" / "seed1", unfinished)
    (unfinished / "eval.json").unlink()
    for arm, task, variant, seed in (("clip-apart", "Reacher-v4", "ppo", 1),
                                     ("sb3-fresh", "HalfCheetah-v4", "ppo", 21)):
        shutil.copytree(results / "Reacher-v4" / "ppo" / "seed1", results / arm / task / variant / f"seed{seed}")
    proc = subprocess.run([sys.executable, os.path.join(HERE, "plot.py"), "--results", str(results)],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    figures = sorted(os.listdir(results / "figures"))
    assert figures == ["bellman_loss.png", "forest.png", "hjb_loss_consistent.png", "hjb_loss_paper.png", "rewards_Reacher-v4.png",
                       "rewards_clip_apart.png", "rewards_grid.png", "rewards_sb3_fresh.png"]
    assert all((results / "figures" / f).stat().st_size > 10_000 for f in figures)
    summary = (results / "summary.md").read_text()
    missing = next(line for line in summary.splitlines() if line.startswith("Unfinished or missing runs"))
    assert "Reacher-v4/hjbppo seeds 2 3 4" in missing and "HalfCheetah-v4/ppo seeds 1 2 3" in missing  # unfinished
    assert "Reacher-v4/hjbppo seeds 1 " not in missing and "Reacher-v4/ppo seeds 2 " in missing  # never run
    assert "| Reacher-v4 | hjbppo | 1 |" in summary  # the unfinished seed does not count


def synthetic_run(steps, returns, last_step, seed=1):
    """A run as plot.load returns it, from hand-made episode ends and returns (progress: one row at the end)."""
    return {"seed": seed, "eval": 0.0, "episodes": {"global_step": np.asarray(steps, float),
                                                    "episodic_return": np.asarray(returns, float)},
            "progress": {"global_step": np.array([last_step], float), "episodic_return": np.array([returns[0]], float),
                         "approx_kl": np.array([0.01]), "explained_variance": np.array([0.9]),
                         "entropy": np.array([1.0])}}


def test_final_return_counts_only_the_episodes_of_the_last_100k_steps():
    steps = np.arange(1000, 300_001, 1000)  # an episode every 1000 steps, return = its end step / 1000
    got = plot.scores(synthetic_run(steps, steps / 1000, last_step=300_000))["final"]
    assert got == pytest.approx(np.mean(np.arange(201, 301)))  # steps 201k..300k; the one at exactly 200k is out


def test_stability_metrics_by_a_slow_loop():
    rng = np.random.default_rng(0)
    returns = np.cumsum(rng.normal(size=300))
    steps = np.arange(1, 301) * 1000
    got = plot.stability(synthetic_run(steps, returns, last_step=300_000))
    spreads = [np.std(returns[i - 49:i + 1]) for i in range(49, 300) if steps[i] > 150_000]
    means = [np.mean(returns[i - 49:i + 1]) for i in range(49, 300)]
    falls = [max(means[:j + 1]) - means[j] for j in range(len(means))]
    assert got["spread"] == pytest.approx(np.mean(spreads)) and got["drawdown"] == pytest.approx(max(falls))
    assert plot.drawdown(np.array([1.0, 3.0, 2.0, 5.0, 1.5, 4.0])) == 3.5  # 5 down to 1.5


def test_policy_step_is_each_runs_median_approx_kl_averaged_over_seeds():
    steps = np.arange(1000, 100_001, 1000)
    runs = []
    for seed, kl in ((1, [0.02, 0.5, 0.01, 0.03]), (2, [0.0, 0.0, 0.04, 0.0])):  # medians 0.025 and 0
        run = synthetic_run(steps, steps / 1000, last_step=100_000, seed=seed)
        runs.append(plot.scores({**run, "progress": {**run["progress"], "approx_kl": np.array(kl)}}))
    assert [r["kl"] for r in runs] == [pytest.approx(0.025), 0.0]
    (row,) = [line for line in plot.policy_step_section({("Reacher-v4", "hjbppo"): runs}) if "Reacher" in line]
    assert row.startswith("| Reacher-v4 | 1 |  | 0.013 [") and row.endswith(" |  |")  # mean 0.0125; no ppo runs


def test_across_task_probability_is_the_mean_of_the_per_task_ones():
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(6, 4)) + [0, 1, 2, 0], rng.normal(size=(6, 4))  # [seeds, tasks]
    by_hand = np.mean([np.mean([1.0 if a > b else 0.5 if a == b else 0.0 for a in x[:, t] for b in y[:, t]])
                       for t in range(4)])
    p, (lo, hi) = plot.poi(x, y)
    assert p == pytest.approx(by_hand) and lo < p < hi


@pytest.mark.xdist_group("local_results")  # one worker sweeps it once
def test_reward_figure_draws_the_seed_means_of_the_csvs(local_results):
    (run,) = plot.load(local_results)[0][("Reacher-v4", "ppo")]
    rows = read_csv(os.path.join(local_results, "Reacher-v4", "ppo", "seed1", "progress.csv"))
    other = {**run, "seed": 2, "progress": {**run["progress"], "episodic_return": run["progress"]["episodic_return"] + 3}}
    fig = plot.curves({("Reacher-v4", "ppo"): [run, other]}, "episodic_return", ["Reacher-v4"], "return", zoom=True)
    (line,) = fig.axes[0].lines
    expected = [(float(r["global_step"]), float(r["episodic_return"]) + 1.5) for r in rows]  # mean of r and r + 3
    np.testing.assert_allclose(line.get_xydata(), expected, rtol=1e-6)
    assert line.get_label() == "PPO (lambda 0) (n=2)"
    other_apart = {**other, "progress": {**other["progress"],
                                         "episodic_return": other["progress"]["episodic_return"] + 5}}
    fig = plot.clip_apart_figure({("Reacher-v4", "ppo"): [run]}, {("Reacher-v4", "ppo"): [other_apart]},
                                 ["Reacher-v4"], "return")
    joint, apart = fig.axes[0].lines
    assert joint.get_label() == "PPO (lambda 0), clip joint (n=1)"
    assert apart.get_label() == "PPO (lambda 0), clip apart (n=1)"
    np.testing.assert_allclose(joint.get_ydata(), [float(r["episodic_return"]) for r in rows], rtol=1e-6)
    np.testing.assert_allclose(apart.get_ydata(), [float(r["episodic_return"]) + 8 for r in rows], rtol=1e-6)


def test_lambda_runs_go_to_their_own_cells_and_into_the_summary(tmp_path):
    argv = ["--tasks", "Reacher-v4", "--variants", "ppo", "--seeds", "1", "--lambda-seeds", "1", "--lambda-factors",
            "0.1", "--total-timesteps", "4096", "--results", str(tmp_path), "--arms"]  # 2 updates, 81 episodes: final != auc
    proc = sweep(*argv, timeout=600)
    assert proc.returncode == 0 and "3/3 jobs complete" in proc.stdout, proc.stdout + proc.stderr
    for variant in ("hjbppo", "hjbppo-consistent"):
        with open(tmp_path / "lambda" / "Reacher-v4" / variant / "lambda0.1" / "seed1" / "config.json") as f:
            config = json.load(f)
        form = "consistent" if variant.endswith("consistent") else "paper"
        assert config["lambda_hjb"] == 0.1 and config["args"]["hjb_form"] == form
    proc = subprocess.run([sys.executable, os.path.join(HERE, "plot.py"), "--results", str(tmp_path)],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    assert all((tmp_path / "figures" / f"lambda_{n}.png").exists() for n in ("Reacher-v4", "grid"))
    study, sweep_runs = plot.load(str(tmp_path))[0], plot.load_lambda(str(tmp_path))[0]
    final_ax, auc_ax = plot.lambda_figure(["Reacher-v4"], study, sweep_runs).axes
    for variant in ("hjbppo", "hjbppo-consistent"):
        run = tmp_path / "lambda" / "Reacher-v4" / variant / "lambda0.1" / "seed1"
        by_hand = {final_ax: np.mean([float(r["episodic_return"]) for r in read_csv(run / "episodes.csv")]),
                   auc_ax: np.mean([float(r["episodic_return"]) for r in read_csv(run / "progress.csv")])}
        assert abs(by_hand[final_ax] - by_hand[auc_ax]) > 1e-6
        for ax, want in by_hand.items():  # one seed: the point is that run's score, at lambda 0.1 (nudged apart)
            (bar,) = [c for c in ax.containers if c.get_label() == plot.STYLE[variant]["label"]]
            x, y = bar.lines[0].get_data()
            nudge = 0.94 if variant == "hjbppo" else 1.06
            np.testing.assert_allclose([x[0], y[0]], [0.1 * nudge, want], rtol=1e-9)
    summary = (tmp_path / "summary.md").read_text()
    assert "| Reacher-v4 | hjbppo | 0.1 | 1 |" in summary and "| Reacher-v4 | hjbppo-consistent | 0.1 | 1 |" in summary
    assert "Reacher-v4/hjbppo/lambda0.01 seeds 1 2 3 4 5" in summary  # planned by default, not run here


def test_actor_share_is_what_the_joint_clip_leaves_the_actor():
    """The HJB term reaches only the critic, so the actor's gradient is the same in all three variants; the reported
    clipped actor RMS is what torch's clip_grad_norm_ over all parameters (update_networks' rule) leaves."""
    import torch

    actor_grads, results = [], []
    for variant in actor_share.VARIANTS:
        agent, args = actor_share.first_minibatch_gradients("InvertedPendulum-v4", variant, seed=3)
        results.append(actor_share.actor_share(agent, args.max_grad_norm))
        actor = lambda: torch.cat([p.grad.reshape(-1) for n, p in agent.named_parameters() if "critic" not in n])
        actor_grads.append(actor().clone())
        torch.nn.utils.clip_grad_norm_(list(agent.parameters()), args.max_grad_norm)  # in place, as in training
        assert results[-1]["clipped_actor_rms"] == pytest.approx(actor().pow(2).mean().sqrt().item(), rel=1e-5)
    assert torch.equal(actor_grads[0], actor_grads[1]) and torch.equal(actor_grads[0], actor_grads[2])
    assert results[0]["grad_critic"] != results[1]["grad_critic"] != results[2]["grad_critic"]


def synthetic_scores(rng, shift, seeds=4):
    """{(task, variant): [scores]} for every study cell, random but fixed: shift[variant] moves its returns."""
    return {(t, v): [{"seed": k, "final": 10.0 + shift.get(v, 0.0) + rng.normal(), "auc": 5.0 + rng.normal(),
                      "init": rng.normal(), "kl": rng.uniform(0.01, 0.05), "ev": rng.uniform(0.5, 1.0),
                      "entropy_final": rng.normal(), "entropy_late": rng.normal(), "eval": rng.normal()}
                     for k in range(1, seeds + 1)] for t in plot.TASKS for v in plot.VARIANTS[:3]}


def test_clip_apart_deficit_and_mechanism_by_hand(monkeypatch):
    from scipy.stats import spearmanr, trim_mean
    monkeypatch.setattr(plot, "REPS", 50)  # the point estimates are checked; the CIs' width does not matter here
    rng = np.random.default_rng(3)
    joint = synthetic_scores(rng, {"hjbppo": -4.0, "hjbppo-consistent": -6.0})
    apart = synthetic_scores(rng, {"ppo": 5.0, "hjbppo": -1.0, "hjbppo-consistent": -5.0})
    out = "\n".join(plot.clip_apart_section(joint, apart, []))
    init = {t: np.mean([g["init"] for v in plot.VARIANTS[:3] for g in joint[t, v]]) for t in plot.TASKS}
    ppo = {t: np.mean([g["final"] for g in joint[t, "ppo"]]) for t in plot.TASKS}

    def iqm(arm, v):  # the interquartile mean of all seeds x tasks of normalised final scores
        return trim_mean([(g["final"] - init[t]) / (ppo[t] - init[t]) for t in plot.TASKS for g in arm[t, v]], 0.25)
    for x in ("hjbppo", "hjbppo-consistent"):
        d_joint, d_apart = iqm(joint, "ppo") - iqm(joint, x), iqm(apart, "ppo") - iqm(apart, x)
        row = re.search(rf"\n\| {x} \| ([-\d.]+) \[.*?\] \| ([-\d.]+) \[.*?\] \| ([-\d.]+) \[.*?\] \| ([-\d.]+) \[", out)
        assert [float(g) for g in row.groups()] == pytest.approx(
            [d_joint, d_apart, d_joint - d_apart, (d_joint - d_apart) / d_joint], abs=6e-4)
    cells = []  # (task, return, KL ratio, EV gap, entropy gaps) per (task, form) of the joint clip, by a slow loop
    keys = ("final", "kl", "ev", "entropy_final", "entropy_late")
    for t in plot.TASKS:
        mean = {(v, k): np.mean([g[k] for g in joint[t, v]]) for v in plot.VARIANTS[:3] for k in keys}
        for x in ("hjbppo", "hjbppo-consistent"):
            cells.append((t, (mean[x, "final"] - init[t]) / (mean["ppo", "final"] - init[t]),
                          mean[x, "kl"] / mean["ppo", "kl"], mean["ppo", "ev"] - mean[x, "ev"],
                          mean[x, "entropy_final"] - mean["ppo", "entropy_final"],
                          mean[x, "entropy_late"] - mean["ppo", "entropy_late"]))
    ret, kl, ev, ent_final, ent_late = np.array([c[1:] for c in cells]).T
    row = re.search(r"\n\| joint \| 20 \| ([-\d.]+) \[.*?\] \| ([-\d.]+) \[", out)
    assert [float(g) for g in row.groups()] == pytest.approx([spearmanr(ret, kl)[0], spearmanr(ret, ev)[0]], abs=6e-3)
    keep = np.array([c[0] not in plot.SENSITIVITY_DROP for c in cells])  # the sensitivity check: 16 cells
    row = re.search(r"\n\| joint, without the two \| 16 \| ([-\d.]+) \[.*?\] \| ([-\d.]+) \[", out)
    assert [float(g) for g in row.groups()] == pytest.approx([spearmanr(ret[keep], kl[keep])[0],
                                                              spearmanr(ret[keep], ev[keep])[0]], abs=6e-3)
    row = re.search(r"\n\| joint \| 20 \| ([-\d.]+) \[[-\d., ]+\] \| ([-\d.]+) \[[-\d., ]+\] \| (neither|the)", out)
    assert [float(g) for g in row.groups()[:2]] == pytest.approx([spearmanr(ret, ent_final)[0],
                                                                 spearmanr(ret, ent_late)[0]], abs=6e-3)
    first = re.search(r"\| HalfCheetah-v4 \| hjbppo \| ([-\d.]+) \| ([-\d.]+) \| [-\d.]+ \| [-\d.]+ \|\n", out)
    assert [float(g) for g in first.groups()] == pytest.approx([ent_final[0], ent_late[0]], abs=6e-3)
    assert re.search(r"\| Hopper-v4 \| final \| ppo-apart > ppo-joint \| [\d.]+ \[[\d.]+, [\d.]+\] \| apart higher", out)
    assert "| hjbppo-consistent-apart > hjbppo-consistent-joint | final |" in out  # across tasks, each variant


def test_tie_rule_takes_the_union_of_the_cis_at_twenty_seeds_near_a_threshold(monkeypatch):
    """Near a threshold poi's CI is the union of rliable's CIs at resampling seeds SEED..SEED+19 (recomputed here
    seed by seed); away from every threshold it is the one seed's CI."""
    monkeypatch.setattr(plot, "REPS", 500)
    rng = np.random.default_rng(4)
    x, y = rng.normal(size=(10, 1)), rng.normal(size=(10, 1))
    cis = {}
    for shift in np.linspace(0, 1.5, 61):  # a comparison whose seed-0 lower bound lies near 0.5, and one far away
        ci = plot.bootstrap((x + shift, y), plot.probability_of_improvement)[1].ravel()
        near = min(abs(b - t) for b in ci for t in (0.25, 0.5, 0.75)) < plot.TIE_EDGE
        cis.setdefault(near, (shift, ci))
    shift, ci = cis[True]
    union = [plot.bootstrap((x + shift, y), plot.probability_of_improvement, seed=k)[1].ravel() for k in range(20)]
    assert list(plot.poi(x + shift, y)[1]) == [min(c[0] for c in union), max(c[1] for c in union)]
    shift, ci = cis[False]
    assert list(plot.poi(x + shift, y)[1]) == list(ci)


def test_spearman_ci_resamples_are_scipys_rho_and_the_detectable_effect_is_the_analytic_one():
    """The vectorised rho of every resample is scipy's spearmanr of that resample (ties included); without ties the
    permutation standard deviation of P(X > Y) is sqrt((n + m + 1) / (12 n m)) (Mann-Whitney's null variance)."""
    from scipy.stats import norm, spearmanr
    rng = np.random.default_rng(5)
    ret, a, b = rng.normal(size=(3, 12))
    a[:4] = 1.0  # ties
    point, lo, hi = plot.spearman_ci(ret, a, b)
    assert point == pytest.approx([spearmanr(ret, a)[0], spearmanr(ret, b)[0],
                                   abs(spearmanr(ret, a)[0]) - abs(spearmanr(ret, b)[0])])
    idx = np.random.default_rng(0).integers(0, 12, (300, 12))  # resamples, as the CI draws them
    slow = np.array([spearmanr(ret[i], a[i])[0] for i in idx])
    np.testing.assert_allclose(plot.spearman_rows(ret[idx], a[idx]), slow, rtol=1e-12, atol=1e-12)
    assert lo[0] < point[0] < hi[0] and lo[2] < hi[2]
    x, y = rng.normal(size=10), rng.normal(size=10) + 5
    analytic = (norm.ppf(0.975) + norm.ppf(0.8)) * np.sqrt(21 / 1200)
    assert plot.detectable(x, y, reps=20000) == pytest.approx(analytic, rel=0.02)
    assert plot.detectable(np.zeros(10), np.zeros(10)) == 0.0  # all tied: no comparison can detect anything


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
    dips = {"ppo": 20, "hjbppo": 0, "hjbppo-consistent": 0, **{a: arm_dips for a in plot.STEP_ARMS}}
    kls = {"ppo": 0.008, "hjbppo": 0.004, "hjbppo-consistent": 0.006, **{a: 0.005 for a in plot.STEP_ARMS}}
    runs = {("Reacher-v4", v): [step_run(41 + k, k < dips[v], kls[v]) for k in range(30)] for v in dips}
    monkeypatch.setattr(plot, "load_step", lambda results, arm, variants, seeds: (
        {k: v for k, v in runs.items() if k[1] in variants} if arm == "reacher-step" else {}, []))
    monkeypatch.setattr(plot, "REPS", 50)
    out = "\n".join(plot.step_section("unused"))
    for arm in plot.STEP_ARMS:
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
                      for k in range(1, 4)] for t in plot.TASKS for v in plot.VARIANTS[:3]}
    init, ppo_final = plot.normaliser(joint, plot.TASKS)
    scale = dict(zip(plot.TASKS, ppo_final - init))
    threshold = plot.STEP_DIP / scale["Reacher-v4"]
    for fall in rng.uniform(0, 10, 50):
        run = step_run(1, True, 0.01)
        run["episodes"]["episodic_return"] = np.where(run["episodes"]["episodic_return"] < -15, -10 - fall, -10.0)
        assert plot.early_drawdown(run) == pytest.approx(fall)
        assert (plot.early_drawdown(run) / scale["Reacher-v4"] > threshold) == (fall > 5)
        run["episodes"]["episodic_return"] *= 10  # ten times the fall, on Ant-v4's ten times larger range
        assert (plot.early_drawdown(run) / scale["Ant-v4"] > threshold) == (fall > 5)
    curve = plot.update_curve([2048, 3 * 2048], np.array([-1.0, -3.0]), updates=4)
    assert np.isnan(curve[1]) and np.isnan(curve[3]) and curve[0] == -1 and curve[2] == -3


def test_the_forest_figure_plots_summary_mds_verdict_numbers():
    """The README's figure, drawn from the committed summary.md: every plotted point and CI is the P(X > PPO) [CI] of
    that task, form and clip in summary.md's tables (read here cell by cell), 40 of them."""
    text = open(os.path.join(os.path.dirname(HERE), "results", "summary.md")).read()
    expected = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        for col, clip in ((3, "joint"), (2, "apart")):  # the study's table has a claim column, the clip-apart's not
            if len(cells) > col + 1 and re.fullmatch(r"(hjbppo|hjbppo-consistent)(-apart)? > ppo(-apart)?", cells[col]):
                form = cells[col].split(" > ")[0].removesuffix("-apart")
                if cells[col].endswith("ppo-apart") == (clip == "apart") and cells[0] in plot.TASKS:
                    p, lo, hi = map(float, re.findall(r"[\d.]+", cells[col + 1]))
                    expected[cells[0], plot.FOREST[form, clip]] = (p, lo, hi)
    ax = plot.forest_figure(text).axes[0]
    tasks = [label.get_text().split(" (")[0] for label in ax.get_yticklabels()]
    plotted = {}
    for container in ax.containers:
        line, _, (bars,) = container.lines
        for x, y, segment in zip(line.get_xdata(), line.get_ydata(), bars.get_segments()):
            plotted[tasks[round(y)], container.get_label()] = (x, segment[0][0], segment[1][0])
    assert len(expected) == 40 and plotted.keys() == expected.keys()
    for key, values in expected.items():
        assert plotted[key] == pytest.approx(values, abs=1e-9), key


def test_fresh_anchor_rows_are_the_two_arms_probability_of_improvement():
    fresh = {}
    for variant, base in (("ppo", 1400.0), ("sb3-ppo", 1500.0)):
        fresh["HalfCheetah-v4", variant] = [synthetic_run([1000, 999_000], [base + k, base + 2 * k], 999_424, seed=k)
                                            for k in range(21, 41)]
    out = "\n".join(plot.fresh_section(fresh, []))
    row = next(line for line in out.splitlines() if line.startswith("| HalfCheetah-v4 | final | 20 |"))
    assert "| 0.00 [0.00, 0.00] | SB3 higher |" in row  # every fresh sb3 seed ends above every ppo seed
    assert "| 1461.0 [" in row and "| 1561.0 [" in row  # the last-100k episodes: base + 2k, k = 21..40, mean 61
