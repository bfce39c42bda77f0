"""Which value function does each variant's critic learn? PPO, HJBPPO and HJBPPO-consistent on the LQR testbed.

    python benchmarks/lqr_study.py [--seeds 1 2 3 4 5] [--total-timesteps 300000] [--workers 2]

Trains the three variants (lambda_HJB = 1 for both HJB forms; the LQR is not in the paper's Table 2), and the HJB
term's three variants (benchmarks/hjb_variants.py: hjbppo-consistent's flags with batched.py --hjb-variant, the seeds
in one batch; rule 5 of analysis/rules.py VARIANT_RULES) into results/lqr/<variant>/seed<k>/ (a finished run is
skipped, an unfinished one starts over: runs are short), then
compares each trained critic V(x), on a 7 x 7 grid of start states, with
  - V^pi: the Monte Carlo discounted return of the run's own (stochastic) policy from those states, 100 rollouts
    of 1000 steps each (gamma^1000 < 5e-5; the env's 200-step truncation is bootstrapped by PPO, so the critic
    estimates the untruncated return), with its standard error;
  - V*_step and V*_paper, the exact optimal values of benchmarks/lqr.py.
Writes results/lqr/table.md, results/lqr/summary.json and results/lqr/value_slice.png (V along x = (s, 0)).
"""
import argparse
import concurrent.futures
import json
import os
import shutil
import subprocess
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path[:0] = [HERE, ROOT]
import hjb_variants  # noqa: E402
import hjbppo  # noqa: E402
import lqr  # noqa: E402

ENV_ID = "benchmarks.lqr:LinearQuadratic-v0"
VARIANTS = {"ppo": ["--lambda-hjb", "0"], "hjbppo": ["--lambda-hjb", "1.0"],
            "hjbppo-consistent": ["--lambda-hjb", "1.0", "--hjb-form", "consistent"]}
TERM_VARIANTS = {v: [*VARIANTS["hjbppo-consistent"], "--hjb-variant", v] for v in hjb_variants.VARIANTS}  # batched.py
GAMMA, ROLLOUTS, HORIZON = 0.99, 100, 1000
GRID = np.array([[a, b] for a in np.linspace(-1, 1, 7) for b in np.linspace(-1, 1, 7)])
SLICE = np.stack([np.linspace(-1, 1, 21), np.zeros(21)], axis=1)


def train(variant, seed, total_timesteps, results):
    run_dir = os.path.join(results, variant, f"seed{seed}")
    if os.path.exists(os.path.join(run_dir, "eval.json")):
        return f"{variant}/seed{seed}: already finished"
    shutil.rmtree(run_dir, ignore_errors=True)
    cmd = [sys.executable, os.path.join(ROOT, "hjbppo.py"), "--env-id", ENV_ID, *VARIANTS[variant], "--seed", str(seed),
           "--total-timesteps", str(total_timesteps), "--run-dir", os.path.dirname(run_dir), "--run-name",
           os.path.basename(run_dir)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    if proc.returncode != 0:
        raise SystemExit(f"{variant}/seed{seed} failed: {(proc.stdout + proc.stderr).strip().splitlines()[-1]}")
    return f"{variant}/seed{seed}: {proc.stdout.strip().splitlines()[-1]}"


def train_batch(variant, seeds, total_timesteps, results):
    """An HJB-term variant's seeds, one batched.py batch (its variants are the batched engine's)."""
    cell = os.path.join(results, variant)
    if all(os.path.exists(os.path.join(cell, f"seed{s}", "eval.json")) for s in seeds):
        return f"{variant}: already finished"
    shutil.rmtree(cell, ignore_errors=True)
    cmd = [sys.executable, os.path.join(HERE, "batched.py"), "--seeds", *map(str, seeds), "--run-dir", cell,
           "--env-id", ENV_ID, *TERM_VARIANTS[variant], "--total-timesteps", str(total_timesteps)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    if proc.returncode != 0:
        raise SystemExit(f"{variant} failed: {(proc.stdout + proc.stderr).strip().splitlines()[-1]}")
    return f"{variant}: {proc.stdout.strip().splitlines()[-1]}"


def monte_carlo_value(agent, states, seed):
    """Discounted return of the stochastic policy a = mu(x) + sigma * eps, clipped as the env clips, from each state:
    mean and standard error over ROLLOUTS rollouts, all stepped at once on the ZOH dynamics."""
    ad, bd = lqr.zoh()
    rng = np.random.default_rng(seed)
    mean, sigma = hjbppo.numpy_policy_mean(agent), agent.actor_logstd.exp().detach().numpy()
    x = np.repeat(states, ROLLOUTS, axis=0)
    total = np.zeros(len(x))
    for t in range(HORIZON):
        u = np.clip(mean(x.astype(np.float32)).astype(np.float64) + sigma * rng.standard_normal((len(x), 1)),
                    -lqr.U_MAX, lqr.U_MAX)
        total += GAMMA**t * -(np.einsum("ni,ij,nj->n", x, lqr.Q, x) + np.einsum("ni,ij,nj->n", u, lqr.R, u)) * lqr.DT
        x = x @ ad.T + u @ bd.T
    total = total.reshape(len(states), ROLLOUTS)
    return total.mean(1), total.std(1, ddof=1) / np.sqrt(ROLLOUTS)


def critic_value(agent, states):
    with torch.no_grad():
        return agent.value(torch.as_tensor(states, dtype=torch.float32)).numpy().astype(np.float64)


def quadratic(p, states):
    return -np.einsum("ni,ij,nj->n", states, p, states)


def controller_return(k, episodes=10, seed=1):
    """Undiscounted return of u = -K x over the evaluation episodes hjbppo's --eval runs (same seeds)."""
    env = hjbppo.make_env(ENV_ID)
    returns = []
    for i in range(episodes):
        x, _ = env.reset(seed=seed if i == 0 else None)
        done, total = False, 0.0
        while not done:
            x, r, term, trunc, _ = env.step((-k @ x).astype(np.float32))
            total, done = total + r, term or trunc
        returns.append(total)
    return float(np.mean(returns))


def rel_err(v, ref):
    return float(np.linalg.norm(v - ref) / np.linalg.norm(ref))


def analyse(results, seeds):
    p_step, k_step = lqr.value_step(GAMMA)
    p_paper, k_paper = lqr.value_paper(GAMMA)
    refs = {"V*_step": quadratic(p_step, GRID), "V*_paper": quadratic(p_paper, GRID)}
    rows, curves = {}, {}
    for variant in (*VARIANTS, *TERM_VARIANTS):
        per_seed = []
        for seed in seeds:
            run_dir = os.path.join(results, variant, f"seed{seed}")
            agent = hjb_variants.load_agent(run_dir)[0]
            v = critic_value(agent, GRID)
            v_pi, se = monte_carlo_value(agent, GRID, seed)
            with open(os.path.join(run_dir, "eval.json")) as f:
                final = json.load(f)["mean"]
            per_seed.append({"seed": seed, "vs V^pi": rel_err(v, v_pi), "vs V*_step": rel_err(v, refs["V*_step"]),
                             "vs V*_paper": rel_err(v, refs["V*_paper"]), "V^pi vs V*_step": rel_err(
                                 v_pi, refs["V*_step"]), "MC relative SE (max)": float(np.max(se / np.abs(v_pi))),
                             "eval return": final})
            slice_values = critic_value(agent, SLICE), monte_carlo_value(agent, SLICE, seed)[0]
            curves.setdefault(variant, []).append(slice_values)
        rows[variant] = per_seed
    best = {"u = -K_step x": controller_return(k_step), "u = -K_paper x": controller_return(k_paper)}
    return rows, curves, best


def write(results, rows, curves, best):
    keys = ["vs V^pi", "vs V*_step", "vs V*_paper", "V^pi vs V*_step", "eval return", "MC relative SE (max)"]
    lines = ["| variant | seeds | critic vs V^pi | critic vs V*_step | critic vs V*_paper | V^pi vs V*_step "
             "| eval return | MC rel. SE (max) |", "|---|---|---|---|---|---|---|---|"]
    for variant, per_seed in rows.items():
        cells = [f"{np.mean([r[k] for r in per_seed]):.3g} +- {np.std([r[k] for r in per_seed]):.2g}" for k in keys]
        lines.append(f"| {variant} | {len(per_seed)} | " + " | ".join(cells) + " |")
    text = ("Relative error ||V - V_ref|| / ||V_ref|| over a 7 x 7 grid of states in [-1, 1]^2, mean +- std over "
            "seeds. eval return: the deterministic policy over hjbppo's 10 evaluation episodes; the optimal "
            f"controllers score {best['u = -K_step x']:.3f} (K_step) and {best['u = -K_paper x']:.3f} (K_paper) on "
            "the same episodes.\n\n" + "\n".join(lines) + "\n")
    with open(os.path.join(results, "table.md"), "w") as f:
        f.write(text)
    with open(os.path.join(results, "summary.json"), "w") as f:
        json.dump({"runs": rows, "optimal_controller_returns": best}, f, indent=2)
    p_step, p_paper = lqr.value_step(GAMMA)[0], lqr.value_paper(GAMMA)[0]
    fig, axes = plt.subplots(1, len(curves), figsize=(5 * len(curves), 3.8), sharey=True)
    s = SLICE[:, 0]
    for ax, (variant, runs) in zip(axes, curves.items()):
        v = np.array([c[0] for c in runs])
        ax.fill_between(s, v.min(0), v.max(0), color="tab:blue", alpha=0.25, lw=0)
        ax.plot(s, v.mean(0), color="tab:blue", label=f"critic V(x) (mean, range of {len(runs)} seeds)")
        ax.plot(s, np.mean([c[1] for c in runs], axis=0), color="black", ls=":", label="V^pi (Monte Carlo)")
        ax.plot(s, quadratic(p_step, SLICE), color="tab:red", ls="--", label="V*_step (TD target's optimum)")
        ax.plot(s, quadratic(p_paper, SLICE), color="tab:green", ls="-.", label="V*_paper (eq. 6's optimum)")
        ax.set(title=variant, xlabel="x_1 (x_2 = 0)")
        ax.legend(fontsize=7)
    axes[0].set_ylabel("value")
    fig.tight_layout()
    fig.savefig(os.path.join(results, "value_slice.png"), dpi=110)
    print(text)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3, 4, 5])
    p.add_argument("--total-timesteps", type=int, default=300_000)
    p.add_argument("--results", default=os.path.join("results", "lqr"))
    p.add_argument("--workers", type=int, default=os.cpu_count())
    args = p.parse_args(argv)
    with concurrent.futures.ThreadPoolExecutor(args.workers) as pool:
        jobs = [pool.submit(train_batch, v, args.seeds, args.total_timesteps, args.results) for v in TERM_VARIANTS]
        jobs += [pool.submit(train, v, s, args.total_timesteps, args.results) for s in args.seeds for v in VARIANTS]
        for job in jobs:
            print(job.result(), flush=True)
    write(args.results, *analyse(args.results, args.seeds))


if __name__ == "__main__":
    main()
