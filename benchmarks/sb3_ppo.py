"""Stable-Baselines3's PPO with its defaults (the paper's baseline), writing hjbppo's run layout.

    python benchmarks/sb3_ppo.py --env-id HalfCheetah-v4 --seed 1 --run-dir results/HalfCheetah-v4/sb3-ppo/seed1

`PPO("MlpPolicy", make_vec_env(env_id, seed=seed), seed=seed)`, one torch thread. Writes config.json,
progress.csv (hjbppo's columns that SB3 has: its train/ losses after each update; SB3's approx_kl is the mean
over the last epoch's minibatches, hjbppo's over all epochs', so SB3's reads higher), episodes.csv (from SB3's
Monitor), model.zip and eval.json (the deterministic policy over 10 episodes, seeded as hjbppo's evaluation).
A run has no resume: the sweep starts an unfinished one over.
"""
import argparse
import csv
import importlib.metadata
import json
import os
import sys
from collections import deque

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import hjbppo  # noqa: E402  (for write_eval and the column names, so the plots read both alike)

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


class LoggedPPO(PPO):
    """SB3's PPO, unchanged, plus one progress row after each update (SB3's own train/ values)."""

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
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    os.makedirs(args.run_dir)
    versions = {name: importlib.metadata.version(name) for name in ("stable_baselines3", "torch", "gymnasium",
                                                                   "mujoco", "numpy")}
    with open(os.path.join(args.run_dir, "config.json"), "w") as f:
        json.dump({"args": {**vars(args), "algorithm": "stable-baselines3 PPO, MlpPolicy, defaults"},
                   "versions": versions}, f, indent=2)
    model = LoggedPPO("MlpPolicy", make_vec_env(args.env_id, n_envs=1, seed=args.seed), seed=args.seed, device="cpu")
    model.files = [open(os.path.join(args.run_dir, name), "w", newline="") for name in ("progress.csv",
                                                                                         "episodes.csv")]
    model.progress, episodes = (csv.writer(f) for f in model.files)
    model.progress.writerow(COLUMNS)
    episodes.writerow(("global_step", "episodic_return", "episodic_length"))
    model.episode_log = EpisodeLog(episodes)
    model.learn(args.total_timesteps, callback=model.episode_log)
    for f in model.files:
        f.close()
    model.save(os.path.join(args.run_dir, "model.zip"), exclude=["files", "progress", "episode_log"])
    result = hjbppo.write_eval(args.run_dir, evaluate(model, args.env_id, args.eval_episodes, args.seed), args.seed)
    print(f"{args.env_id} seed {args.seed}: {model.update_count} updates, return(50) "
          f"{np.mean(model.episode_log.recent):.2f}, deterministic eval {result['mean']:.2f} +- {result['std']:.2f}")


if __name__ == "__main__":
    main()
