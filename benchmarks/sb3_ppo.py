"""Stable-Baselines3's PPO with its defaults (the paper's baseline), writing hjbppo's run layout.

    python benchmarks/sb3_ppo.py --env-id HalfCheetah-v4 --seed 1 --run-dir results/HalfCheetah-v4/sb3-ppo/seed1

`PPO("MlpPolicy", make_vec_env(env_id, seed=seed), seed=seed)`, one torch thread, for hjbppo's number of steps:
the whole rollouts in --total-timesteps (488 x 2048 = 999,424 of 1M; SB3 alone would round up to 489). Writes
config.json, progress.csv (hjbppo's columns that SB3 has: its train/ losses after each update; SB3's approx_kl is
the mean over the last epoch's minibatches, hjbppo's over all epochs', so SB3's reads higher), episodes.csv (from
SB3's Monitor), model.zip and eval.json (the deterministic policy over 10 episodes, seeded as hjbppo's evaluation).

Every --checkpoint-every updates it writes checkpoint.zip (SB3's own save: networks, Adam, step count, plus the
update count and the last 50 returns). The same command on a run directory with a checkpoint resumes it, as
`hjbppo.py --resume` does, the log rows after the checkpoint dropped and redone; but SB3 does not save its envs or
generators, so the envs start fresh episodes, reset with seed + steps, and the run is not the run left alone. A
first SIGINT/SIGTERM finishes the update under way, checkpoints it and exits (128 + the signal), as hjbppo.py does;
a second exits at once, the last checkpoint intact.
"""
import argparse
import csv
import importlib.metadata
import io
import json
import os
import signal
import sys
from collections import deque

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import hjbppo  # noqa: E402  (its file plumbing, write_eval and column names: the plots read both alike)

COLUMNS = ("update", "global_step", "episodic_return", "mse_u", "policy_loss", "entropy", "approx_kl", "clipfrac",
           "explained_variance", "learning_rate")


class EpisodeLog(BaseCallback):
    """Monitor's finished episodes into episodes.csv, as hjbppo writes them."""

    def __init__(self, writer):
        super().__init__()
        self.writer, self.recent = writer, deque(maxlen=50)

    def _on_step(self):
        for info in self.locals["infos"]:
            if "episode" in info:
                self.writer.writerow((self.num_timesteps, info["episode"]["r"], info["episode"]["l"]))
                self.recent.append(info["episode"]["r"])
        return True


NOT_SAVED = ["files", "progress", "episode_log", "checkpoint_every", "run_dir"]  # open files and per-process settings
STOP = {}  # the first signal's number


def stop_on_signals():
    def handler(signum, frame):
        if STOP:
            raise SystemExit(128 + signum)
        STOP["signal"] = signum
        print(f"\n{signal.Signals(signum).name}: stopping after this update (again to quit now)", file=sys.stderr)
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, handler)


class LoggedPPO(PPO):
    """SB3's PPO, unchanged, plus one progress row after each update (SB3's own train/ values) and checkpoints."""

    def train(self):
        super().train()
        v = self.logger.name_to_value
        self.update_count = getattr(self, "update_count", 0) + 1
        recent = self.episode_log.recent
        self.progress.writerow((self.update_count, self.num_timesteps, np.mean(recent) if recent else float("nan"),
                                v["train/value_loss"], v["train/policy_gradient_loss"], -v["train/entropy_loss"],
                                v["train/approx_kl"], v["train/clip_fraction"], v["train/explained_variance"],
                                v["train/learning_rate"]))
        for f in self.files:
            f.flush()
        if STOP or (self.checkpoint_every and self.update_count % self.checkpoint_every == 0):
            # the rollout buffer is spent: this is an update boundary, as hjbppo's checkpoints are
            self.recent_returns = list(recent)
            self.save(buffer := io.BytesIO(), exclude=NOT_SAVED)
            hjbppo.save_file(os.path.join(self.run_dir, "checkpoint.zip"), buffer.getvalue())
        if STOP:
            print(f"interrupted at update {self.update_count}; checkpoint in {self.run_dir}/checkpoint.zip; the same "
                  "command resumes", file=sys.stderr)
            raise SystemExit(128 + STOP["signal"])


def evaluate(model, env_id, episodes, seed):
    """The deterministic policy, episodes seeded as hjbppo.evaluate seeds them."""
    env = gym.make(env_id)
    returns, (obs, _) = [], env.reset(seed=seed)
    for _ in range(episodes):
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
        obs, _ = env.reset()
    return returns


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env-id", default="HalfCheetah-v4")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--total-timesteps", type=int, default=1_000_000)
    p.add_argument("--run-dir", required=True)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--checkpoint-every", type=int, default=10, help="updates between checkpoints (0: none)")
    args = p.parse_args(argv)
    if args.total_timesteps < 2048 or args.checkpoint_every < 0:
        p.error("--total-timesteps must be >= 2048 (one rollout) and --checkpoint-every >= 0")
    torch.set_num_threads(1)
    steps = args.total_timesteps // 2048 * 2048  # whole rollouts, as hjbppo.py trains
    checkpoint = os.path.join(args.run_dir, "checkpoint.zip")
    resumed = os.path.exists(checkpoint)
    stop_on_signals()
    try:
        train(args, steps, checkpoint, resumed)
    except OSError as e:  # a full disk: one line; the last checkpoint is whole, the same command resumes
        hjbppo.fail(f"cannot write {e.filename or args.run_dir} ({e.strerror or e}); once that is fixed, the same "
                    "command resumes", code=1)


def train(args, steps, checkpoint, resumed):
    if resumed:
        lock = hjbppo.lock_run_dir(args.run_dir)  # one trainer per run, as hjbppo.py's
        with open(os.path.join(args.run_dir, "config.json")) as f:
            config = json.load(f)
        saved = config["args"]
        if any(saved[k] != getattr(args, k) for k in ("env_id", "seed", "total_timesteps")):
            hjbppo.fail(f"{args.run_dir} holds a run of other arguments ({saved}); pick another --run-dir")
        env = make_vec_env(args.env_id, n_envs=1, seed=args.seed)
        model = LoggedPPO.load(checkpoint, env=env, device="cpu")
        model.set_random_seed(args.seed + model.num_timesteps)  # fresh episodes: SB3 saved no env state
        hjbppo.trim_logs(args.run_dir, model.update_count, model.num_timesteps)  # rows past the checkpoint go
        config["resumes"] = config.get("resumes", []) + [hjbppo.resume_record(
            {"update": model.update_count, "global_step": model.num_timesteps}, "benchmarks/sb3_ppo.py", exact=False)]
        hjbppo.save_file(os.path.join(args.run_dir, "config.json"), json.dumps(config, indent=2).encode())
        print(f"resuming {args.run_dir} at update {model.update_count}, step {model.num_timesteps}")
    else:
        hjbppo.make_run_dir(args.run_dir, "--run-dir")
        lock = hjbppo.lock_run_dir(args.run_dir)
        versions = {name: importlib.metadata.version(name) for name in ("stable_baselines3", "torch", "gymnasium",
                                                                       "mujoco", "numpy")}
        versions["cpu"] = torch.backends.cpu.get_cpu_capability()  # as hjbppo.py records it
        config = {"args": {**vars(args), "algorithm": "stable-baselines3 PPO, MlpPolicy, defaults"}, "steps": steps,
                  "versions": versions}
        hjbppo.save_file(os.path.join(args.run_dir, "config.json"), json.dumps(config, indent=2).encode())
        model = LoggedPPO("MlpPolicy", make_vec_env(args.env_id, n_envs=1, seed=args.seed), seed=args.seed,
                          device="cpu")
    model.set_logger(Logger(None, []))  # SB3's values without its default log folder, which it leaves in /tmp
    model.run_dir, model.checkpoint_every = args.run_dir, args.checkpoint_every
    model.files = [open(os.path.join(args.run_dir, name), "a", newline="") for name in ("progress.csv",
                                                                                         "episodes.csv")]
    model.progress, episodes = (csv.writer(f) for f in model.files)
    if not resumed:
        model.progress.writerow(COLUMNS)
        episodes.writerow(("global_step", "episodic_return", "episodic_length"))
    model.episode_log = EpisodeLog(episodes)
    model.episode_log.recent.extend(getattr(model, "recent_returns", []))
    model.learn(steps - model.num_timesteps, callback=model.episode_log, reset_num_timesteps=not resumed)
    for f in model.files:
        f.close()
    model.save(buffer := io.BytesIO(), exclude=NOT_SAVED)
    hjbppo.save_file(os.path.join(args.run_dir, "model.zip"), buffer.getvalue())
    result = hjbppo.write_eval(args.run_dir, evaluate(model, args.env_id, args.eval_episodes, args.seed), args.seed)
    print(f"{args.env_id} seed {args.seed}: {model.update_count} updates, return(50) "
          f"{np.mean(model.episode_log.recent):.2f}, deterministic eval {result['mean']:.2f} +- {result['std']:.2f}")
    lock.close()


if __name__ == "__main__":
    main()
