"""Tests of the sweep (local and a real SLURM), its restart after a kill, and plot.py on the sweep's own runs (the
statistics and sections are tested in test_analysis.py)."""
import contextlib
import csv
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
from analysis import figures, runs  # noqa: E402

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


def trainer_of(sweep_pid, run_dir):
    """The pid of the sweep's job that trains run_dir: the descendant whose command line names it (hjbppo.py and
    sb3_ppo.py its directory, batched.py its cell's)."""
    tree = [sweep_pid]
    for p in tree:
        tree += children(p)
    for p in tree[1:]:
        with contextlib.suppress(OSError):
            with open(f"/proc/{p}/cmdline") as f:
                if {str(run_dir), str(run_dir.parent)} & set(f.read().split("\0")):
                    return p
    raise AssertionError(f"no job of the sweep trains {run_dir}")


def killed_then_rerun(tmp_path, variants, **extra):
    """Start a sweep of `variants` on Reacher-v4 (6 updates, a checkpoint every 2), hold each run (SIGSTOP) as soon as
    it has logged 4 updates, SIGKILL the sweep and its runs, rerun it; each run's config.json records its resume (exact, but for SB3's fresh
    episodes). Returns the progress.csv paths."""
    argv = ["--tasks", "Reacher-v4", "--variants", *variants, "--sb3-tasks", "Reacher-v4", "--seeds", "1",
            "--lambda-tasks", "--arms", "--total-timesteps", "12288", "--checkpoint-every", "2", "--results", str(tmp_path),
            "--workers", str(len(variants))]
    proc = subprocess.Popen([sys.executable, os.path.join(HERE, "replicate.py"), *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    progress = [tmp_path / "Reacher-v4" / v / "seed1" / "progress.csv" for v in variants]
    deadline, frozen = time.time() + 300, set()
    while time.time() < deadline and len(frozen) < len(progress):  # each run, once it has logged 4 of its 6 updates
        for p in set(progress) - frozen:
            if p.exists() and len(p.read_text().splitlines()) > 4:
                os.kill(trainer_of(proc.pid, p.parent), signal.SIGSTOP)  # held there, however fast the others go
                frozen.add(p)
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
    (run,) = runs.load(local_results)[0][("Reacher-v4", "ppo")]
    episodes, progress = read_csv(os.path.join(d, "episodes.csv")), read_csv(os.path.join(d, "progress.csv"))
    last_step = int(progress[-1]["global_step"])
    final = [float(e["episodic_return"]) for e in episodes if int(e["global_step"]) > last_step - 100_000]
    got = runs.scores(run)
    assert got["final"] == pytest.approx(sum(final) / len(final))
    assert got["auc"] == pytest.approx(sum(float(r["episodic_return"]) for r in progress) / len(progress))
    assert got["init"] == float(progress[0]["episodic_return"])
    with open(os.path.join(d, "eval.json")) as f:
        assert got["eval"] == json.load(f)["mean"]


@pytest.mark.xdist_group("local_results")  # one worker sweeps it once
def test_plot_draws_a_partial_sweep_and_lists_what_is_missing(local_results, tmp_path):
    results = tmp_path / "results"
    shutil.copytree(local_results, results)
    unfinished = results / "Reacher-v4" / "hjbppo" / "seed2"
    shutil.copytree(results / "Reacher-v4" / "hjbppo" / "seed1", unfinished)
    (unfinished / "eval.json").unlink()
    for arm, task, variant, seed in (("clip-apart", "Reacher-v4", "ppo", 1), ("sb3-fresh", "HalfCheetah-v4", "ppo", 21),
                                     ("hjb-variants", "Reacher-v4", "two-sample", 1)):
        shutil.copytree(results / "Reacher-v4" / "ppo" / "seed1", results / arm / task / variant / f"seed{seed}")
    proc = subprocess.run([sys.executable, os.path.join(HERE, "plot.py"), "--results", str(results)],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    figures = sorted(os.listdir(results / "figures"))
    assert figures == ["bellman_loss.png", "forest.png", "hjb_loss_consistent.png", "hjb_loss_paper.png",
                       "rewards_Reacher-v4.png", "rewards_clip_apart.png", "rewards_grid.png",
                       "rewards_hjb_variants.png", "rewards_sb3_fresh.png"]
    assert all((results / "figures" / f).stat().st_size > 10_000 for f in figures)
    summary = (results / "summary.md").read_text()
    missing = next(line for line in summary.splitlines() if line.startswith("Unfinished or missing runs"))
    assert "Reacher-v4/hjbppo seeds 2 3 4" in missing and "HalfCheetah-v4/ppo seeds 1 2 3" in missing  # unfinished
    assert "Reacher-v4/hjbppo seeds 1 " not in missing and "Reacher-v4/ppo seeds 2 " in missing  # never run
    assert "| Reacher-v4 | hjbppo | 1 |" in summary  # the unfinished seed does not count


@pytest.mark.xdist_group("local_results")  # one worker sweeps it once
def test_reward_figure_draws_the_seed_means_of_the_csvs(local_results):
    (run,) = runs.load(local_results)[0][("Reacher-v4", "ppo")]
    rows = read_csv(os.path.join(local_results, "Reacher-v4", "ppo", "seed1", "progress.csv"))
    other = {**run, "seed": 2, "progress": {**run["progress"], "episodic_return": run["progress"]["episodic_return"] + 3}}
    fig = figures.curves({("Reacher-v4", "ppo"): [run, other]}, "episodic_return", ["Reacher-v4"], "return", zoom=True)
    (line,) = fig.axes[0].lines
    expected = [(float(r["global_step"]), float(r["episodic_return"]) + 1.5) for r in rows]  # mean of r and r + 3
    np.testing.assert_allclose(line.get_xydata(), expected, rtol=1e-6)
    assert line.get_label() == "PPO (lambda 0) (n=2)"
    other_apart = {**other, "progress": {**other["progress"],
                                         "episodic_return": other["progress"]["episodic_return"] + 5}}
    fig = figures.clip_apart_figure({("Reacher-v4", "ppo"): [run]}, {("Reacher-v4", "ppo"): [other_apart]},
                                 ["Reacher-v4"], "return")
    joint, apart = fig.axes[0].lines
    assert joint.get_label() == "PPO (lambda 0), clip joint (n=1)"
    assert apart.get_label() == "PPO (lambda 0), clip apart (n=1)"
    np.testing.assert_allclose(joint.get_ydata(), [float(r["episodic_return"]) for r in rows], rtol=1e-6)
    np.testing.assert_allclose(apart.get_ydata(), [float(r["episodic_return"]) + 8 for r in rows], rtol=1e-6)
    fig = figures.variants_figure({("Reacher-v4", "ppo"): [run], ("Reacher-v4", "hjbppo-consistent"): [other]},
                                  {("Reacher-v4", "two-sample"): [other_apart]}, "return")
    ppo, fd, two_sample = fig.axes[0].lines[:3]  # then the inset's three
    assert [ppo.get_label(), fd.get_label(), two_sample.get_label()] == [
        "PPO (lambda 0), clip apart (n=1)", "HJBPPO, consistent form, clip apart (n=1)", "two-sample (n=1)"]
    np.testing.assert_allclose(fd.get_ydata(), [float(r["episodic_return"]) + 3 for r in rows], rtol=1e-6)
    np.testing.assert_allclose(two_sample.get_ydata(), [float(r["episodic_return"]) + 8 for r in rows], rtol=1e-6)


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
    study, sweep_runs = ({k: [runs.scores(r) for r in v] for k, v in load(str(tmp_path))[0].items()}
                         for load in (runs.load, runs.load_lambda))
    final_ax, auc_ax = figures.lambda_figure(["Reacher-v4"], study, sweep_runs).axes
    for variant in ("hjbppo", "hjbppo-consistent"):
        run = tmp_path / "lambda" / "Reacher-v4" / variant / "lambda0.1" / "seed1"
        by_hand = {final_ax: np.mean([float(r["episodic_return"]) for r in read_csv(run / "episodes.csv")]),
                   auc_ax: np.mean([float(r["episodic_return"]) for r in read_csv(run / "progress.csv")])}
        assert abs(by_hand[final_ax] - by_hand[auc_ax]) > 1e-6
        for ax, want in by_hand.items():  # one seed: the point is that run's score, at lambda 0.1 (nudged apart)
            (bar,) = [c for c in ax.containers if c.get_label() == figures.STYLE[variant]["label"]]
            x, y = bar.lines[0].get_data()
            nudge = 0.94 if variant == "hjbppo" else 1.06
            np.testing.assert_allclose([x[0], y[0]], [0.1 * nudge, want], rtol=1e-9)
    summary = (tmp_path / "summary.md").read_text()
    assert "| Reacher-v4 | hjbppo | 0.1 | 1 |" in summary and "| Reacher-v4 | hjbppo-consistent | 0.1 | 1 |" in summary
    assert "Reacher-v4/hjbppo/lambda0.01 seeds 1 2 3 4 5" in summary  # planned by default, not run here


def test_the_hjb_variants_arm_trains_its_variants_on_the_batched_engine_into_its_cells(tmp_path):
    argv = ["--tasks", "Reacher-v4", "--variants", "two-sample", "ppo", "--seeds", "1", "--total-timesteps", "2048",
            "--results", str(tmp_path), "--lambda-tasks", "--arms", "hjb-variants", "clip-apart"]
    refused = sweep(*argv, "--engine", "hjbppo")
    assert refused.returncode == 2 and "runs on --engine batched" in refused.stderr.splitlines()[-1]
    proc = sweep(*argv, timeout=600)
    assert proc.returncode == 0 and "3/3 jobs complete" in proc.stdout, proc.stdout + proc.stderr  # + ppo twice
    with open(tmp_path / "hjb-variants" / "Reacher-v4" / "two-sample" / "seed1" / "config.json") as f:
        args = json.load(f)["args"]
    assert (args["hjb_variant"], args["hjb_form"], args["clip_grad"], args["lambda_hjb"]) == \
        ("two-sample", "consistent", "apart", 1.0)
    import hjb_variants
    import replicate
    assert replicate.TERM_VARIANTS == hjb_variants.VARIANTS  # the sweep's names are the engine's
    hjb_variants.main(["--results", str(tmp_path)])  # rule 4: the run and its seed's PPO run, against PPO's critic
    variant = json.loads((tmp_path / "hjb-variants" / "Reacher-v4" / "two-sample" / "seed1" /
                          "action_sensitivity.json").read_text())
    ppo = json.loads((tmp_path / "clip-apart" / "Reacher-v4" / "ppo" / "seed1" / "action_sensitivity.json").read_text())
    assert ppo["critic"] == ppo["ppo"] and ppo["relative"] == 1.0 and variant["critic"] != variant["ppo"]
    assert variant["relative"] == variant["critic"] / variant["ppo"] and (variant["states"], variant["actions"]) == \
        (100, 32)
    found, _ = runs.load_variants(str(tmp_path))
    (run,) = [runs.scores(r) for r in found["Reacher-v4", "two-sample"]]
    assert run["seed"] == 1 and run["sensitivity"] == variant["relative"] and np.isfinite(run["variance_share"])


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
