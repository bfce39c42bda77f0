"""Side-by-side speed benchmark: env-only ceiling, hjbppo (lambda 0 and the paper's lambda), SB3 PPO.

    python benchmarks/speed.py [--env-id Reacher-v4] [--steps 20480] [--repeats 3]
    python benchmarks/speed.py --batched 1 8 16 [--env-id HalfCheetah-v4] [--steps 20480]  # batched engine and SB3

Every measurement runs in its own subprocess, one after another (never two at once), with one torch
thread, the same env, step budget and seed. Rounds are interleaved (env, hjbppo 0, hjbppo lambda, SB3,
then again) so that a slow spell of this shared machine hits every program alike; the table reports the
median of the repeats. Wall time is training only (no imports, env construction or final evaluation).
"""
import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def worker_env(env_id, steps, seed):
    """The ceiling: hjbppo's envs (hjbppo.step_envs), stepped with random actions drawn up front."""
    sys.path.insert(0, ROOT)
    import hjbppo

    envs = hjbppo.make_envs(hjbppo.parse_args(["--env-id", env_id, "--lambda-hjb", "0"]))
    hjbppo.reset_envs(envs, seed)
    space = envs["envs"][0].action_space
    space.seed(seed)
    actions = [space.sample()[None] for _ in range(steps)]
    t0 = time.perf_counter()
    for action in actions:
        hjbppo.step_envs(envs, action)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "rollout_s": wall, "update_s": 0.0}


def worker_vector_env(env_id, steps, seed):
    """What hjbppo.step_envs replaces: Gymnasium's SyncVectorEnv (SAME_STEP) in RecordEpisodeStatistics."""
    import gymnasium as gym

    envs = gym.wrappers.vector.RecordEpisodeStatistics(gym.vector.SyncVectorEnv(
        [lambda: gym.make(env_id)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP))
    envs.reset(seed=seed)
    envs.action_space.seed(seed)
    actions = [envs.action_space.sample() for _ in range(steps)]
    t0 = time.perf_counter()
    for action in actions:
        envs.step(action)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "rollout_s": wall, "update_s": 0.0}


def worker_hjbppo(env_id, steps, seed, lambda_hjb):
    sys.path.insert(0, ROOT)
    import hjbppo

    with tempfile.TemporaryDirectory() as tmp:
        run_dir = hjbppo.train(hjbppo.parse_args(
            ["--env-id", env_id, "--total-timesteps", str(steps), "--seed", str(seed), "--lambda-hjb", str(lambda_hjb),
             "--run-dir", tmp, "--eval-episodes", "1", "--no-save-model", "--checkpoint-every", "0"]))
        with open(os.path.join(run_dir, "progress.csv")) as f:
            rows = list(csv.DictReader(f))
    last = rows[-1]
    return {"wall_s": int(last["global_step"]) / float(last["sps"]),  # the training loop, logging included
            "rollout_s": sum(float(r["rollout_s"]) for r in rows), "update_s": sum(float(r["update_s"]) for r in rows)}


def worker_batched(env_id, steps, seeds):
    """K seeds through benchmarks/batched.py. Per-seed cost: its logged rollout_s + update_s, which are the batch's
    times divided by K (hjbppo.py's are compared on the same columns)."""
    sys.path.insert(0, HERE)
    import batched

    with tempfile.TemporaryDirectory() as tmp:
        ours, seed_args = batched.parse_args(["--seeds", *map(str, range(1, seeds + 1)), "--run-dir", tmp, "--env-id",
                                              env_id, "--total-timesteps", str(steps), "--eval-episodes", "1",
                                              "--no-save-model", "--checkpoint-every", "0"])
        dirs = batched.train(ours, seed_args)
        with open(os.path.join(dirs[0], "progress.csv")) as f:
            rows = list(csv.DictReader(f))
    rollout, update = sum(float(r["rollout_s"]) for r in rows), sum(float(r["update_s"]) for r in rows)
    return {"wall_s": rollout + update, "rollout_s": rollout, "update_s": update}


def batched_table(args):
    """Per-seed training time of the batched engine at each K against one hjbppo.py run (the paper's lambda) and
    SB3's PPO, all measured in turn in this one invocation, and the env-only ceilings (hjbppo's envs, and the
    Gymnasium vector layer that they replace)."""
    sys.path.insert(0, ROOT)
    from hjbppo import PAPER_LAMBDA_HJB

    programs = [("env-only (random actions)", "env", ()), ("env-only, Gymnasium's vector layer", "vector-env", ()),
                ("hjbppo.py (one seed)", "hjbppo", ("--lambda-hjb", str(PAPER_LAMBDA_HJB[args.env_id])))]
    programs += [(f"batched.py K={k}", "batched", ("--seeds", str(k))) for k in args.batched]
    programs += [("SB3 PPO MlpPolicy", "sb3", ())]
    runs = {name: [] for name, _, _ in programs}
    for r in range(args.repeats):
        for name, kind, extra in programs:
            runs[name].append(measure(kind, args, extra))
            print(f"round {r + 1}/{args.repeats}: {name}: {runs[name][-1]['wall_s']:.1f} s per seed", file=sys.stderr,
                  flush=True)
    table = {name: {k: statistics.median(x[k] for x in res) for k in ("rollout_s", "update_s")}
             for name, res in runs.items()}
    for row in table.values():  # training time: rollouts and updates (hjbppo.py's wall_s adds its logging)
        row["wall_s"] = row["rollout_s"] + row["update_s"]
    base, sb3 = table["hjbppo.py (one seed)"]["wall_s"], table["SB3 PPO MlpPolicy"]["wall_s"]
    env = table["env-only (random actions)"]["wall_s"]
    print(f"\n{args.env_id}, {args.steps} steps per seed, paper lambda, median of {args.repeats}, 1 torch thread")
    print("| program | s per seed | rollout s | update s | vs hjbppo.py | vs SB3 | / env-only |\n"
          "|---|---|---|---|---|---|---|")
    for name, row in table.items():
        row.update(speedup=base / row["wall_s"], vs_sb3=sb3 / row["wall_s"], per_env=row["wall_s"] / env)
        print(f"| {name} | {row['wall_s']:.2f} | {row['rollout_s']:.2f} | {row['update_s']:.2f} | "
              f"{row['speedup']:.2f}x | {row['vs_sb3']:.2f}x | {row['per_env']:.2f} |")
    out = args.out or os.path.join(HERE, "results", f"speed_batched_{args.env_id}.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump({"env_id": args.env_id, "steps": args.steps, "repeats": args.repeats, "table": table}, f, indent=2)
    print(f"written to {out}")


def worker_sb3(env_id, steps, seed):
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)

    class RolloutTimer(BaseCallback):
        def __init__(self):
            super().__init__()
            self.rollout_s, self.t0 = 0.0, 0.0

        def _on_rollout_start(self):
            self.t0 = time.perf_counter()

        def _on_rollout_end(self):
            self.rollout_s += time.perf_counter() - self.t0

        def _on_step(self):
            return True

    # The paper's settings are SB3's PPO defaults; spelled out so that a change of default cannot skew this.
    model = PPO("MlpPolicy", gym.make(env_id), n_steps=2048, batch_size=64, n_epochs=10, learning_rate=3e-4,
                gamma=0.99, gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
                seed=seed, device="cpu", verbose=0)
    timer = RolloutTimer()
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, callback=timer)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "rollout_s": timer.rollout_s, "update_s": wall - timer.rollout_s}


def measure(kind, args, extra=()):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    cmd = [sys.executable, __file__, "--worker", kind, "--env-id", args.env_id, "--steps", str(args.steps),
           "--seed", str(args.seed), *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if proc.returncode != 0:
        sys.exit(f"speed.py: error: {kind} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env-id", default="Reacher-v4")
    p.add_argument("--steps", type=int, default=20480, help="default: 10 updates of 2048 steps")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--lambda-hjb", type=float, default=None, help="default: the paper's value for --env-id")
    p.add_argument("--out", default=None, help="JSON path (default: benchmarks/results/speed_<env>.json)")
    p.add_argument("--batched", type=int, nargs="+", default=None, metavar="K",
                   help="time the seed-batched engine at these K against one hjbppo.py run")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--seeds", type=int, default=1, help=argparse.SUPPRESS)
    args = p.parse_args()

    if args.worker:
        import torch

        torch.set_num_threads(1)
        if args.worker == "env":
            result = worker_env(args.env_id, args.steps, args.seed)
        elif args.worker == "vector-env":
            result = worker_vector_env(args.env_id, args.steps, args.seed)
        elif args.worker == "hjbppo":
            result = worker_hjbppo(args.env_id, args.steps, args.seed, args.lambda_hjb)
        elif args.worker == "batched":
            result = worker_batched(args.env_id, args.steps, args.seeds)
        else:
            result = worker_sb3(args.env_id, args.steps, args.seed)
        print(json.dumps(result))
        return
    if args.batched:
        return batched_table(args)

    sys.path.insert(0, ROOT)
    from hjbppo import PAPER_LAMBDA_HJB

    lam = args.lambda_hjb if args.lambda_hjb is not None else PAPER_LAMBDA_HJB.get(args.env_id, 1.0)
    try:
        import stable_baselines3  # noqa: F401
        have_sb3 = True
    except ImportError:
        have_sb3 = False
    programs = [("env-only (random actions)", "env", ()), ("hjbppo lambda=0 (PPO)", "hjbppo", ("--lambda-hjb", "0")),
                (f"hjbppo lambda={lam:g}", "hjbppo", ("--lambda-hjb", str(lam)))]
    if have_sb3:
        programs.append(("SB3 PPO MlpPolicy", "sb3", ()))
    runs = {name: [] for name, _, _ in programs}
    for r in range(args.repeats):
        for name, kind, extra in programs:
            runs[name].append(measure(kind, args, extra))
            print(f"round {r + 1}/{args.repeats}: {name}: {args.steps / runs[name][-1]['wall_s']:.0f} steps/s",
                  file=sys.stderr, flush=True)

    table = {}
    for name, results in runs.items():
        med = {k: statistics.median(x[k] for x in results) for k in ("wall_s", "rollout_s", "update_s")}
        table[name] = {**med, "sps": args.steps / med["wall_s"], "sps_all": [args.steps / x["wall_s"] for x in results]}
    env_sps = table["env-only (random actions)"]["sps"]
    sb3_sps = table["SB3 PPO MlpPolicy"]["sps"] if have_sb3 else None
    hjb0, hjb1 = table["hjbppo lambda=0 (PPO)"], table[f"hjbppo lambda={lam:g}"]
    print(f"\n{args.env_id}, {args.steps} steps, seed {args.seed}, median of {args.repeats}, 1 torch thread, "
          f"{os.cpu_count()} CPU cores")
    print("| program | steps/s | wall s | rollout s | update s | vs SB3 | vs env-only |\n|---|---|---|---|---|---|---|")
    for name, row in table.items():
        row["ratio_sb3"] = row["sps"] / sb3_sps if sb3_sps else None
        row["ratio_env"] = row["sps"] / env_sps
        vs_sb3 = f"{row['ratio_sb3']:.2f}x" if sb3_sps else "n/a"
        print(f"| {name} | {row['sps']:.0f} | {row['wall_s']:.2f} | {row['rollout_s']:.2f} | {row['update_s']:.2f} "
              f"| {vs_sb3} | {row['ratio_env']:.1%} |")
    overhead = hjb1["wall_s"] / hjb0["wall_s"]
    print(f"\nHJB overhead wall(lambda={lam:g}) / wall(lambda=0): {overhead:.3f}")
    if not have_sb3:
        print("SB3 not installed: pip install -r benchmarks/requirements.txt")
    out = args.out or os.path.join(HERE, "results", f"speed_{args.env_id}.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump({"env_id": args.env_id, "steps": args.steps, "seed": args.seed, "repeats": args.repeats,
                   "lambda_hjb": lam, "cpu_count": os.cpu_count(), "hjb_overhead": overhead, "table": table}, f,
                  indent=2)
    print(f"written to {out}")


if __name__ == "__main__":
    main()
