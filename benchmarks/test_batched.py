"""benchmarks/batched.py: seed k of a batch is `hjbppo.py --seed k`, field by field, and the batch resumes and fails
as hjbppo.py does. Tolerances count float32 ulps at the compared values' scale (test_hjbppo.assert_close_in_ulps):
the batched kernels round differently, by a few ulps over two iterations; the bounds leave a factor of 10."""
import csv
import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, ROOT)
import batched  # noqa: E402
import hjbppo  # noqa: E402
from test_hjbppo import assert_close_in_ulps, assert_same_run, vector_envs  # noqa: E402
from test_hjbppo import network_scale as hjbppo_scale  # noqa: E402

TIMING = {"sps", "rollout_s", "update_s"}
# batched.py silences torch's note on its gradient views at import; pytest restores the filters after collection
pytestmark = pytest.mark.filterwarnings("ignore:grad and param do not obey the gradient layout contract")


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def run(script, *argv, **kwargs):
    return subprocess.run([sys.executable, script, *argv], capture_output=True, text=True, check=False, **kwargs)


def assert_logs_close(ours, theirs, rtol):
    assert len(ours) == len(theirs)
    for a, b in zip(ours, theirs):
        assert a.keys() == b.keys()
        for k in a.keys() - TIMING:
            np.testing.assert_allclose(float(a[k]), float(b[k]), rtol=rtol, atol=1e-9, err_msg=k)


@pytest.mark.parametrize("flags,seeds", [(["--lambda-hjb", "1"], ["1", "3"]),
                                         (["--hjb-form", "consistent"], ["4"]),
                                         (["--lambda-hjb", "1", "--clip-grad", "apart"], ["2", "5"]),
                                         (["--lambda-hjb", "1", "--norm-obs"], ["2", "6"])])
def test_batch_logs_equal_separate_hjbppo_runs_on_reacher(tmp_path, flags, seeds):
    """Whole processes, two iterations: Reacher's 50-step episodes keep a 1e-7 rounding difference at ~1e-5. With
    --norm-obs each seed's running moments (in model.pt) are its own run's, from its own observations alone."""
    common = ["--env-id", "Reacher-v4", *flags, "--num-steps", "1024", "--total-timesteps", "2048", "--eval-episodes",
              "2"]
    proc = run(os.path.join(HERE, "batched.py"), "--seeds", *seeds, "--run-dir", str(tmp_path / "batch"), *common)
    assert proc.returncode == 0, proc.stderr
    for seed in seeds:
        ref = run(os.path.join(ROOT, "hjbppo.py"), *common, "--seed", seed, "--run-dir", str(tmp_path),
                  "--run-name", f"ref{seed}")
        assert ref.returncode == 0, ref.stderr
        ours, theirs = tmp_path / "batch" / f"seed{seed}", tmp_path / f"ref{seed}"
        assert_logs_close(read_csv(ours / "progress.csv"), read_csv(theirs / "progress.csv"), rtol=1e-3)
        ep_ours, ep_theirs = read_csv(ours / "episodes.csv"), read_csv(theirs / "episodes.csv")
        first = [e for e in ep_theirs if int(e["global_step"]) <= 1024]
        assert ep_ours[:len(first)] == first  # the first rollout acts bit for bit as hjbppo.py's
        assert_logs_close(ep_ours, ep_theirs, rtol=1e-3)
        mine, ref_model = (torch.load(d / "model.pt", weights_only=True)["agent"] for d in (ours, theirs))
        for name, value in ref_model.items():
            scale = None if name.startswith("obs_") else hjbppo_scale(ref_model)
            assert_close_in_ulps(mine[name], value, 64, name, scale=scale)  # two iterations: up to ~6 ulps
        if "--norm-obs" in flags:  # the moments moved, over both rollouts (2048 observations)
            assert mine["obs_count"] == ref_model["obs_count"] == 2048 and not torch.all(mine["obs_var"] == 1)
        config = json.loads((ours / "config.json").read_text())
        assert config["engine"] == {"name": "benchmarks/batched.py", "seeds": [int(s) for s in seeds]}
        assert config["args"]["seed"] == int(seed) and config["dt"] == pytest.approx(0.02)


def hjbppo_iteration(args, agent, optimizer, envs, obs, eps, perms):
    rollout, obs, _ = hjbppo.collect_rollout(envs, agent, obs, eps)
    batch = hjbppo.compute_advantages(agent, rollout, args)
    losses, _ = hjbppo.update_networks(agent, optimizer, batch, perms, args)
    return rollout, obs, batch, losses


def test_batched_iterations_equal_hjbppo_field_by_field_on_halfcheetah():
    """Two iterations of seeds 1-3 on HalfCheetah-v4 (PPO) through batched.py's functions and hjbppo.py's. The first
    rollout is compared as it runs (bit for bit); contacts would amplify the update's ~1e-7 rounding within ~60 steps,
    so the second iteration's rollout is hjbppo.py's, injected into the batch."""
    seeds = [1, 2, 3]
    seed_args = [hjbppo.parse_args(["--env-id", "HalfCheetah-v4", "--lambda-hjb", "0", "--seed", str(s)])
                 for s in seeds]
    for a in seed_args:
        a.dt = 0.05
    args, T = seed_args[0], seed_args[0].num_steps
    refs, agents, generators = [], [], []
    for a in seed_args:  # hjbppo.train's draws for each seed, from the global stream
        torch.manual_seed(a.seed)
        agent = hjbppo.Agent(17, 6)
        agents.append(agent)
        refs.append({"agent": agent, "envs": hjbppo.make_envs(a)})
        generators.append(torch.Generator())
        generators[-1].set_state(torch.get_rng_state())
    stacked = batched.StackedAgent(agents)
    initial = {k: v.clone() for k, v in agents[0].state_dict().items()}
    optimizer = batched.make_optimizer(stacked, args)
    for ref in refs:  # after stacking: hjbppo's optimizer makes its agent's parameters views
        ref["optimizer"] = hjbppo.make_optimizer(ref["agent"], args)
    envs = [hjbppo.make_envs(a) for a in seed_args]
    obs = np.stack([hjbppo.reset_envs(e, s) for e, s in zip(envs, seeds)])
    for ref, s in zip(refs, seeds):
        ref["obs"] = hjbppo.reset_envs(ref["envs"], s)
    for iteration in range(2):
        eps = torch.stack([torch.randn((T, 1, 6), generator=g) for g in generators])
        perms = torch.stack([torch.stack([torch.randperm(T, generator=g) for g in generators]) for _ in range(10)])
        ref_rollouts = []
        for k, ref in enumerate(refs):
            ro, ref["obs"], batch, losses = hjbppo_iteration(seed_args[k], ref["agent"], ref["optimizer"],
                                                             ref["envs"], ref["obs"], eps[k], list(perms[:, k]))
            ref_rollouts.append(ro)
            ref.update(batch=batch, losses=losses)
        if iteration == 0:
            rollout, obs, _ = batched.collect_rollouts(envs, stacked, obs, eps)
            for k, ro in enumerate(ref_rollouts):
                for key, value in ro.items():
                    np.testing.assert_array_equal(rollout[key][:, k], value, err_msg=key)
        else:
            rollout = {key: np.stack([ro[key] for ro in ref_rollouts], 1) for key in ref_rollouts[0]}
        batch = batched.compute_advantages(stacked, rollout, args)
        losses, _ = batched.update_networks(stacked, optimizer, batch, perms, args)
        for k, ref in enumerate(refs):
            for key in ("values", "logprobs", "advantages", "returns"):
                assert_close_in_ulps(batch[key][k], ref["batch"][key], 32,
                                     f"iteration {iteration} seed {seeds[k]} {key}")
            for key, value in ref["losses"].items():
                assert losses[key][k] == pytest.approx(value, rel=1e-4), (iteration, seeds[k], key)
            unstacked = stacked.unstack(k, ref["agent"]).state_dict()
            for name, value in ref["agent"].state_dict().items():
                assert_close_in_ulps(unstacked[name], value, 64, f"iteration {iteration} seed {seeds[k]} {name}",
                                     scale=None if name.startswith("obs_") else hjbppo_scale(ref["agent"].state_dict()))
    for name, value in refs[0]["agent"].state_dict().items():  # the comparison is not of untouched weights
        assert name.startswith("obs_") or (value - initial[name]).abs().max() > 1e-4, name


def test_a_batch_on_the_lean_envs_is_the_batch_on_gymnasiums_vector_envs(tmp_path, monkeypatch):
    """Hopper-v4 (terminations) and Reacher-v4 (time limits), two seeds each: every seed's files are those of the
    same batch stepped through Gymnasium's vector stack."""
    for env_id in ("Hopper-v4", "Reacher-v4"):
        argv = ["--seeds", "1", "2", "--env-id", env_id, "--num-steps", "512", "--total-timesteps", "1536",
                "--eval-episodes", "2"]
        lean = batched.train(*batched.parse_args([*argv, "--run-dir", str(tmp_path / env_id / "lean")]))
        with monkeypatch.context() as m:
            vector_envs(m)
            vector = batched.train(*batched.parse_args([*argv, "--run-dir", str(tmp_path / env_id / "vector")]))
        for a, b in zip(lean, vector, strict=True):
            assert_same_run(a, b)


def test_killed_batch_resumes_and_logs_every_update_once(tmp_path):
    argv = ["--seeds", "1", "2", "--run-dir", str(tmp_path / "b"), "--env-id", "Reacher-v4", "--num-steps", "128",
            "--minibatch-size", "32", "--total-timesteps", "1280", "--checkpoint-every", "2", "--eval-episodes", "1"]
    proc = subprocess.Popen([sys.executable, os.path.join(HERE, "batched.py"), *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    seen = 0
    for line in proc.stdout:
        seen += line.startswith("update ")
        if seen == 2 * 5:  # update 5 of both seeds logged; the checkpoint holds update 4
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (tmp_path / "b" / "seed1" / "eval.json").exists()
    done = run(os.path.join(HERE, "batched.py"), *argv)
    assert done.returncode == 0, done.stderr
    assert "resuming" in done.stdout
    for seed in ("seed1", "seed2"):
        assert [int(r["update"]) for r in read_csv(tmp_path / "b" / seed / "progress.csv")] == list(range(1, 11))
        steps = [int(e["global_step"]) for e in read_csv(tmp_path / "b" / seed / "episodes.csv")]
        assert steps == sorted(set(steps)) and len(steps) == 1280 // 50  # each episode once, none past the kill
    again = run(os.path.join(HERE, "batched.py"), *argv)  # finished: nothing is redone
    assert again.returncode == 0 and "update " not in again.stdout


def test_batch_model_evaluates_with_hjbppo_eval(tmp_path):
    proc = run(os.path.join(HERE, "batched.py"), "--seeds", "5", "6", "--run-dir", str(tmp_path), "--env-id",
               "Reacher-v4", "--num-steps", "64", "--total-timesteps", "128", "--eval-episodes", "3")
    assert proc.returncode == 0, proc.stderr
    written = json.loads((tmp_path / "seed6" / "eval.json").read_text())
    again = run(os.path.join(ROOT, "hjbppo.py"), "--eval", str(tmp_path / "seed6"), "--eval-episodes", "3",
                "--seed", "6")
    assert again.returncode == 0, again.stderr
    assert json.loads((tmp_path / "seed6" / "eval.json").read_text())["returns"] == written["returns"]


@pytest.mark.parametrize("argv,message", [
    (["--seeds", "1", "1"], "repeats a seed"),
    (["--seeds", "1", "--seed", "2"], "--seed is hjbppo.py's alone"),
    (["--seeds", "1", "--gamma", "2"], "--gamma must lie in (0, 1]"),
    (["--seeds", "-3"], "--seed must lie in"),
    (["--seeds", "1", "--env-id", "CartPole-v1", "--lambda-hjb", "0"], "continuous (Box)"),
])
def test_bad_input_one_line_error_exit_2(tmp_path, argv, message):
    proc = run(os.path.join(HERE, "batched.py"), *argv, "--run-dir", str(tmp_path / "b"))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and message in proc.stderr, proc.stderr
    assert not (tmp_path / "b").exists()


def test_help_needs_no_seeds_and_a_missing_seeds_or_run_dir_is_one_line(tmp_path):
    shown = run(os.path.join(HERE, "batched.py"), "--help")
    assert shown.returncode == 0 and "--seeds" in shown.stdout and "hjbppo.py's" in shown.stdout, shown.stderr
    for argv in (["--seeds", "1"], ["--run-dir", str(tmp_path / "b")]):
        proc = run(os.path.join(HERE, "batched.py"), *argv)
        assert proc.returncode == 2 and proc.stderr == "batched.py: error: give --seeds K1 K2 ... and --run-dir DIR " \
            "(python benchmarks/batched.py --help)\n", proc.stderr
    assert not (tmp_path / "b").exists()


def test_non_finite_seeds_are_reported_by_seed_with_their_logs(tmp_path):
    proc = run(os.path.join(HERE, "batched.py"), "--seeds", "1", "2", "--run-dir", str(tmp_path), "--env-id",
               "Reacher-v4", "--num-steps", "64", "--total-timesteps", "256", "--learning-rate", "1e30")
    assert proc.returncode == 1
    errors = [line for line in proc.stderr.splitlines() if line.startswith("batched.py: error: seed")]
    assert sorted(e.split(":")[2].strip() for e in errors) == ["seed 1", "seed 2"], proc.stderr
    assert "Traceback" not in proc.stderr
    assert all(len(read_csv(tmp_path / s / "progress.csv")) >= 1 for s in ("seed1", "seed2"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here: --device cuda is checked on a GPU")
def test_cuda_batch_matches_the_cpu_batch(tmp_path):
    common = ["--seeds", "1", "2", "--env-id", "Reacher-v4", "--num-steps", "256", "--total-timesteps", "512",
              "--eval-episodes", "1"]
    for device in ("cpu", "cuda"):
        proc = run(os.path.join(HERE, "batched.py"), *common, "--device", device, "--run-dir", str(tmp_path / device))
        assert proc.returncode == 0, proc.stderr
    assert_logs_close(read_csv(tmp_path / "cuda" / "seed2" / "progress.csv"),
                      read_csv(tmp_path / "cpu" / "seed2" / "progress.csv"), rtol=1e-3)
