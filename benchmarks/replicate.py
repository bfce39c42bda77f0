"""The replication sweep: a grid of (task, variant, seed) runs, restartable, on this machine or a SLURM cluster.

    python benchmarks/replicate.py                                 # the study (defaults), 2 runs at a time here
    python benchmarks/replicate.py --launcher slurm --partition P  # the same runs as a SLURM job array (submitit)

Variants: ppo (--lambda-hjb 0), hjbppo (Table 2 lambda, eq. (6) as printed), hjbppo-consistent (Table 2 lambda,
--hjb-form consistent), and sb3-ppo (Stable-Baselines3's PPO with its defaults, benchmarks/sb3_ppo.py; run only
on --sb3-tasks, as an anchor for "--lambda-hjb 0 is the paper's PPO").
After the study's runs come the lambda-sensitivity runs: both HJBPPO forms on --lambda-tasks with lambda = Table 2's
times each of --lambda-factors, seeds --lambda-seeds, in results/lambda/<task>/<variant>/lambda<value>/seed<k>/
(by default those of the three in --tasks; `--lambda-tasks` with no task skips them). Then the --arms, each in
results/<arm>/<task>/<variant>/seed<k>/: sb3-fresh, ppo and sb3-ppo on HalfCheetah-v4 (if in --tasks) at seeds
--fresh-seeds; clip-apart, the study's tasks, variants and seeds trained with --clip-grad apart; hjb-variants, the
HJB term's variants (simulator-drift, two-sample, smooth-steps: batched.py --hjb-variant) on the consistent form with
the clip apart, on Hopper-v4, Walker2d-v4, HalfCheetah-v4 and Reacher-v4 (`--arms` with no arm skips them).

Engines: `--engine batched` (the default) trains the seeds of one (task, variant) together, in batches of up to
--batch-seeds, through benchmarks/batched.py (seed k of a batch equals `hjbppo.py --seed k` up to float rounding);
`--engine hjbppo` runs each seed as its own hjbppo.py process. Either way a job is one process with one torch thread,
writing results/<task>/<variant>/seed<k>/. Running the same command again continues: a seed with eval.json is done
and skipped, a batch or run with a checkpoint resumes (every --checkpoint-every updates, 10 by default), anything
else starts over. An sb3-ppo run is one seed per job and resumes the same way (benchmarks/sb3_ppo.py).
A failed job is reported with its last line and the sweep goes on; the exit status is 1 if any job failed.
Stopping here: the first SIGINT (Ctrl-C), SIGTERM or SIGHUP reaches each running job once, through the sweep (the jobs
run in sessions of their own); they checkpoint and exit, no job starts after it, and the same command continues. A
second signal stops them at once, from their last checkpoints. Each job's output is appended to
results/.jobs/<cell>/seeds<k-...>.log. A run is trained by one process at a time: a job locks its runs there, and its
process inherits the locks, so a run that outlives a killed sweep finishes, and a rerun meanwhile reports it busy; a
run whose own lock (run.lock, held by whatever trains it: hjbppo.py, batched.py, sb3_ppo.py) is held outside the
sweep is reported busy too, neither started again nor counted as failed.
"""
import argparse
import concurrent.futures
import contextlib
import fcntl
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
TASKS = ("HalfCheetah-v4", "Ant-v4", "Reacher-v4", "Swimmer-v4", "InvertedDoublePendulum-v4", "Humanoid-v4",
         "HumanoidStandup-v4", "InvertedPendulum-v4", "Hopper-v4", "Walker2d-v4")  # the paper's ten
VARIANT_FLAGS = {"ppo": ["--lambda-hjb", "0"], "hjbppo": [], "hjbppo-consistent": ["--hjb-form", "consistent"]}
VARIANTS = (*VARIANT_FLAGS, "sb3-ppo")
TERM_VARIANTS = ("simulator-drift", "two-sample", "smooth-steps")  # the HJB term's, batched.py --hjb-variant's
# PPO with a smaller actor step (the Reacher-v4 step test, results/README.md): ppo-lr<alpha_1> lowers the actor's Adam
# stepsize alone (the critic keeps Table 1's 3e-4, as HJBPPO's does), ppo-clip<epsilon> the clip range
STEP_VARIANT = re.compile(r"ppo-(lr|clip)(\d+(\.\d*)?(e-?\d+)?)")


def variant_flags(variant):
    """hjbppo.py's flags of a variant: one of VARIANT_FLAGS, or a smaller-step PPO (STEP_VARIANT)."""
    if variant in VARIANT_FLAGS:
        return VARIANT_FLAGS[variant]
    if variant in TERM_VARIANTS:
        return ["--hjb-variant", variant]
    knob, value = STEP_VARIANT.fullmatch(variant).group(1, 2)
    return ["--lambda-hjb", "0", *({"lr": ["--learning-rate", value, "--critic-learning-rate", "3e-4"],
                                   "clip": ["--clip-coef", value]}[knob])]


def variant_name(text):  # argparse type of --variants
    if text in VARIANTS or text in TERM_VARIANTS or STEP_VARIANT.fullmatch(text):
        return text
    raise argparse.ArgumentTypeError(f"unknown variant {text}; pick from {', '.join(VARIANTS + TERM_VARIANTS)}, "
                                     "ppo-lr<alpha_1> or ppo-clip<epsilon>")


SB3_TASKS = ("HalfCheetah-v4", "Reacher-v4")
LAMBDA_TASKS = ("HalfCheetah-v4", "Reacher-v4", "Hopper-v4")  # one per claim group with a large Table 2 lambda
ARMS = {"sb3-fresh": {"tasks": ("HalfCheetah-v4",), "variants": ("ppo", "sb3-ppo"), "flags": []},  # the anchor, anew
        "clip-apart": {"tasks": TASKS, "variants": tuple(VARIANT_FLAGS), "flags": ["--clip-grad", "apart"]},
        "hjb-variants": {"tasks": ("Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "Reacher-v4"),
                         "variants": TERM_VARIANTS,  # analysis/rules.py VARIANT_RULES
                         "flags": ["--hjb-form", "consistent", "--clip-grad", "apart"]}}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--variants", nargs="+", default=list(VARIANTS + TERM_VARIANTS), type=variant_name,
                   help="also ppo-lr<alpha_1> and ppo-clip<epsilon>: PPO with a smaller actor step; the HJB term's "
                   "variants run in the hjb-variants arm alone")
    p.add_argument("--sb3-tasks", nargs="*", default=list(SB3_TASKS), help="the tasks sb3-ppo runs on")
    p.add_argument("--seeds", nargs="+", type=int, default=list(range(1, 11)))
    p.add_argument("--total-timesteps", type=int, default=1_000_000)
    p.add_argument("--lambda-tasks", nargs="*", default=None,
                   help=f"the lambda-sensitivity tasks (default: those of {', '.join(LAMBDA_TASKS)} in --tasks)")
    p.add_argument("--lambda-factors", nargs="+", type=float, default=[0.01, 0.1, 10.0],
                   help="lambda-sensitivity runs: multiples of Table 2's lambda")
    p.add_argument("--lambda-seeds", nargs="+", type=int, default=list(range(1, 6)))
    p.add_argument("--arms", nargs="*", default=list(ARMS), choices=ARMS, help="arms after the lambda runs")
    p.add_argument("--fresh-seeds", nargs="+", type=int, default=list(range(21, 41)), help="the sb3-fresh arm's seeds")
    p.add_argument("--results", default="results", help="where the runs go (relative: to the current directory)")
    p.add_argument("--checkpoint-every", type=int, default=10, help="updates between checkpoints")
    p.add_argument("--engine", choices=("batched", "hjbppo"), default="batched", help="batched: benchmarks/batched.py")
    p.add_argument("--batch-seeds", type=int, default=16, help="batched: the most seeds one job trains together")
    p.add_argument("--launcher", choices=("local", "slurm"), default="local")
    p.add_argument("--workers", type=int, default=os.cpu_count(), help="local: runs at a time")
    p.add_argument("--partition", default=None, help="slurm: partition (None: the cluster's default)")
    p.add_argument("--time-min", type=int, default=90, help="slurm: time limit per run, minutes")
    p.add_argument("--cpus-per-run", type=int, default=1, help="slurm: CPUs per run")
    p.add_argument("--mem-gb", type=float, default=2, help="slurm: memory per run, GB")
    p.add_argument("--array-parallelism", type=int, default=64, help="slurm: runs of the array at a time")
    args = p.parse_args(argv)
    if args.workers < 1 or args.total_timesteps < 2048 or args.checkpoint_every < 1 or args.batch_seeds < 1:
        p.error("--workers, --batch-seeds and --checkpoint-every must be >= 1, --total-timesteps >= 2048 (one rollout)")
    if args.lambda_tasks is None:
        args.lambda_tasks = [t for t in LAMBDA_TASKS if t in args.tasks]
    unknown = [t for t in (*args.tasks, *args.sb3_tasks, *args.lambda_tasks) if t not in TASKS]
    if unknown:
        p.error(f"unknown task {unknown[0]}; pick from {', '.join(TASKS)}")
    if args.engine == "hjbppo" and "hjb-variants" in args.arms and set(args.variants) & set(TERM_VARIANTS):
        p.error("the hjb-variants arm runs on --engine batched (its variants are batched.py's); drop --engine hjbppo")
    if any(f <= 0 for f in args.lambda_factors):
        p.error("--lambda-factors must be > 0 (lambda 0 is the ppo variant)")
    return args


def lambdas(args):
    """The lambda-sensitivity cells: (task, variant, lambda) for both HJBPPO forms."""
    sys.path.insert(0, ROOT)
    from hjbppo import PAPER_LAMBDA_HJB

    return [(task, variant, float(f"{PAPER_LAMBDA_HJB[task] * f:.6g}")) for task in args.lambda_tasks
            for variant in ("hjbppo", "hjbppo-consistent") for f in args.lambda_factors]


def arm_cells(args, arm):
    """The (task, variant, None, arm) cells of an arm: its tasks and variants that --tasks and --variants name."""
    spec = ARMS[arm]
    return [(task, variant, None, arm) for task in args.tasks if task in spec["tasks"] for variant in args.variants
            if variant in spec["variants"]]


def grid(args):
    """The jobs, as (task, variant, seeds, lambda, arm); lambda None: Table 2's (or 0 for ppo); arm None: the study
    or the lambda runs. One seed each (seed-major order, so that a partial sweep covers every (task, variant) with its
    first seeds), except with --engine batched, where each cell's seeds form near-equal batches of at most
    --batch-seeds, fixed by the seeds alone, each cell's first batch first; a batch lists only its unfinished seeds
    (those without eval.json), so what is done is never redone. The study's jobs come first, then the
    lambda-sensitivity ones, then each arm's."""
    cells = [(task, variant, None, None) for task in args.tasks for variant in args.variants
             if variant not in TERM_VARIANTS and (variant != "sb3-ppo" or task in args.sb3_tasks)]
    jobs = jobs_of(cells, args.seeds, args) + jobs_of([(*c, None) for c in lambdas(args)], args.lambda_seeds, args)
    for arm in args.arms:
        jobs += jobs_of(arm_cells(args, arm), args.fresh_seeds if arm == "sb3-fresh" else args.seeds, args)
    return jobs


def jobs_of(cells, seeds, args):
    if args.engine == "hjbppo":
        return [(task, variant, [seed], lam, arm) for seed in seeds for task, variant, lam, arm in cells]
    jobs = []
    n = -(-len(seeds) // args.batch_seeds)  # batches per cell; each cell's first batch comes first
    for i in range(n):
        for task, variant, lam, arm in (c for c in cells if c[1] != "sb3-ppo"):
            chunk = seeds[i * len(seeds) // n:(i + 1) * len(seeds) // n]
            todo = [s for s in chunk if not finished(args.results, task, variant, s, lam, arm)]
            jobs += [(task, variant, todo if todo else chunk, lam, arm)]
    return jobs + [(task, variant, [seed], lam, arm) for seed in seeds for task, variant, lam, arm in cells
                   if variant == "sb3-ppo"]


def finished(results, task, variant, seed, lam=None, arm=None):
    return os.path.exists(os.path.join(run_dir_of(results, task, variant, seed, lam, arm), "eval.json"))


def run_dir_of(results, task, variant, seed, lam=None, arm=None):
    cell = (task, variant) if lam is None else ("lambda", task, variant, f"lambda{lam:g}")
    return os.path.join(results, *(() if arm is None else (arm,)), *cell, f"seed{seed}")


def run_one(task, variant, seeds, lam, arm, total_timesteps, results, checkpoint_every=10, engine="batched",
            stop=None):
    """Finish one job (skip, resume or start it); return (status, seconds, last line). Runs on a worker or a node.
    stop: the local launcher's STOP, which passes its signals on (so its jobs get sessions of their own); None on a
    SLURM node, where SLURM signals the job's processes itself."""
    own_session, stop = stop is not None, stop or stop_state()
    if all(finished(results, task, variant, s, lam, arm) for s in seeds):
        return "skipped", 0.0, "already finished"
    if stop["signal"]:
        return "not started", 0.0, "the sweep is stopping"
    with claimed(results, task, variant, seeds, lam, arm) as locks:
        if locks is None:
            return "busy", 0.0, (f"another process trains it (left by a killed sweep? its output: "
                                 f"{os.path.dirname(job_path(results, task, variant, seeds, lam, arm, ''))}/); "
                                 "rerun once it has ended")
        if all(finished(results, task, variant, s, lam, arm) for s in seeds):  # it ended since the check above
            return "skipped", 0.0, "already finished"
        holders = [h for s in seeds if (h := trainer(run_dir_of(results, task, variant, s, lam, arm)))]
        if holders:  # a run trained outside the sweep (a --resume by hand): left to it, not failed
            return "busy", 0.0, f"{holders[0]}; rerun once it has ended"
        cmd = command(task, variant, seeds, lam, arm, total_timesteps, results, checkpoint_every, engine)
        t0 = time.time()
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
        log_path = job_path(results, task, variant, seeds, lam, arm, ".log")
        with open(log_path, "a") as log, stop["lock"]:  # a signal between the check and the start would miss it
            if stop["signal"]:
                return "not started", 0.0, "the sweep is stopping"
            start = log.tell()
            proc = subprocess.Popen([sys.executable, *cmd], stdout=log, stderr=subprocess.STDOUT, env=env,
                                    pass_fds=[f.fileno() for f in locks], start_new_session=own_session)
            stop["jobs"].add(proc)
        proc.wait()
        with stop["lock"]:
            stop["jobs"].discard(proc)
    with open(log_path) as log:
        log.seek(start)
        lines = log.read().strip().splitlines() or ["(no output)"]
    if proc.returncode == 0 and all(finished(results, task, variant, s, lam, arm) for s in seeds):
        return "done", time.time() - t0, lines[-1]
    if stop["signal"] and proc.returncode in (128 + signal.SIGINT, 128 + signal.SIGTERM):
        return "stopped", time.time() - t0, lines[-1]
    return f"failed (exit {proc.returncode})", time.time() - t0, lines[-1]


def stop_state():
    """The first signal's number, the running jobs' processes, and the lock that keeps a job from starting unseen."""
    return {"signal": None, "jobs": set(), "lock": threading.RLock()}


STOP = stop_state()  # the local launcher's


@contextlib.contextmanager
def claimed(results, task, variant, seeds, lam, arm):
    """Exclusive locks on the job's runs (None where another process holds one). Their open files pass to the job's
    process, so a lock lasts as long as the run's process does, even where the sweep is killed."""
    with contextlib.ExitStack() as stack:
        locks = []
        for seed in seeds:
            locks.append(stack.enter_context(open(job_path(results, task, variant, [seed], lam, arm, ".lock"), "a")))
            try:
                fcntl.flock(locks[-1], fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                locks = None
                break
        yield locks


def trainer(run_dir):
    """Who trains the run now: the holder named in its lock (hjbppo.lock_run_dir) while a live process holds it."""
    try:
        with open(os.path.join(run_dir, "run.lock"), "r+") as f:
            fcntl.lockf(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # free: nobody trains it (closing the file releases it)
    except (FileNotFoundError, NotADirectoryError):  # no run there yet (or a file in its place: that job fails)
        return None
    except (BlockingIOError, PermissionError):
        with open(os.path.join(run_dir, "run.lock")) as f:
            return f"{run_dir} is being trained by {f.read().strip() or 'another process'}"
    return None


def job_path(results, task, variant, seeds, lam, arm, suffix):
    """results/.jobs/<cell>/seeds<k-...>.<suffix>: a job's log (its process's output, appended) or a run's lock."""
    cell = os.path.relpath(os.path.dirname(run_dir_of(results, task, variant, seeds[0], lam, arm)), results)
    path = os.path.join(results, ".jobs", cell, f"seeds{'-'.join(map(str, seeds))}{suffix}")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    return path


def command(task, variant, seeds, lam, arm, total_timesteps, results, checkpoint_every, engine):
    """The job's command line; a run killed before its first checkpoint is deleted here, to start over."""
    run_dir = run_dir_of(results, task, variant, seeds[0], lam, arm)
    flags = [] if variant == "sb3-ppo" else variant_flags(variant)
    flags += [] if lam is None else ["--lambda-hjb", f"{lam:g}"]
    flags += [] if arm is None or variant == "sb3-ppo" else ARMS[arm]["flags"]
    if variant != "sb3-ppo" and engine == "batched":
        cell = os.path.dirname(run_dir)
        if not os.path.exists(batched_checkpoint(cell, seeds)):
            for s in seeds:
                shutil.rmtree(run_dir_of(results, task, variant, s, lam, arm), ignore_errors=True)
        return [os.path.join(HERE, "batched.py"), "--seeds", *map(str, seeds), "--run-dir", cell, "--env-id", task,
                *flags, "--total-timesteps", str(total_timesteps), "--torch-threads", "1",
                "--checkpoint-every", str(checkpoint_every)]
    if variant == "sb3-ppo":
        if not os.path.exists(os.path.join(run_dir, "checkpoint.zip")):
            shutil.rmtree(run_dir, ignore_errors=True)
        return [os.path.join(HERE, "sb3_ppo.py"), "--env-id", task, "--seed", str(seeds[0]),
                "--total-timesteps", str(total_timesteps), "--run-dir", run_dir, "--checkpoint-every",
                str(checkpoint_every)]
    if os.path.exists(os.path.join(run_dir, "checkpoint.pt")):
        return [os.path.join(ROOT, "hjbppo.py"), "--resume", run_dir, "--total-timesteps", str(total_timesteps)]
    shutil.rmtree(run_dir, ignore_errors=True)
    return [os.path.join(ROOT, "hjbppo.py"), "--env-id", task, *flags, "--seed", str(seeds[0]),
            "--total-timesteps", str(total_timesteps), "--run-dir", os.path.dirname(run_dir),
            "--run-name", os.path.basename(run_dir), "--torch-threads", "1", "--checkpoint-every",
            str(checkpoint_every)]


def batched_checkpoint(cell, seeds):
    sys.path.insert(0, HERE)
    import batched

    return batched.checkpoint_path(cell, seeds)


def job_name(task, variant, seeds, lam=None, arm=None):
    cell = f"{task}/{variant}" if lam is None else f"lambda/{task}/{variant}/lambda{lam:g}"
    cell = cell if arm is None else f"{arm}/{cell}"
    return f"{cell}/seed{seeds[0]}" if len(seeds) == 1 else f"{cell}/seeds {' '.join(map(str, seeds))}"


def report(results_iter, total):
    """A line per finished run: runs done / total, failures, estimated time left. Returns the jobs not done."""
    unfinished, durations, done, start = [], [], 0, time.time()
    for job, (status, seconds, last) in results_iter:
        done += 1
        if status == "not started":  # the sweep is stopping: one line for them all, at the end
            unfinished.append((job, status, last))
            continue
        if status not in ("done", "skipped"):
            unfinished.append((job, status, last))
        if status != "skipped":
            durations.append(seconds)
        rate = durations and (time.time() - start) / len(durations)  # wall seconds per run, all workers together
        left = "stopping" if status == "stopped" else f"{(total - done) * rate / 3600:.1f} h left" if durations else \
            "time left unknown"
        failures = sum(s.startswith("failed") for _, s, _ in unfinished)
        print(f"[{done}/{total}] {job_name(*job)}: {status} in {seconds / 60:.1f} min | failures {failures} | {left}"
              + (f"\n    {last}" if status.startswith("failed") or status == "busy" else ""), flush=True)
    return unfinished


def run_local(runs, args):
    stop_on_signals()
    with concurrent.futures.ThreadPoolExecutor(args.workers) as pool:  # threads: each run is a subprocess
        futures = {pool.submit(run_one, *run, args.total_timesteps, args.results, args.checkpoint_every, args.engine,
                               STOP): run for run in runs}
        return report(((futures[f], f.result()) for f in concurrent.futures.as_completed(futures)), len(runs))


def stop_on_signals():
    """The first SIGINT/SIGTERM/SIGHUP goes on to the running jobs, which checkpoint and exit, and no job starts after
    it; a second goes on too, and they exit at once. The jobs' own sessions keep a terminal's Ctrl-C from them."""
    def handler(signum, frame):
        with STOP["lock"]:
            again, STOP["signal"] = STOP["signal"] is not None, STOP["signal"] or signum
            for proc in STOP["jobs"]:
                proc.send_signal(signal.SIGINT if signum == signal.SIGINT else signal.SIGTERM)
        print(f"\n{signal.Signals(signum).name}: " + ("the running jobs stop now, from their last checkpoints" if again
              else "the running jobs checkpoint and stop; no job starts after them (again to stop them now)"),
              file=sys.stderr, flush=True)
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        if signal.getsignal(signum) is not signal.SIG_IGN:  # under nohup, SIGHUP stays ignored
            signal.signal(signum, handler)


def run_slurm(runs, args):
    import submitit

    executor = submitit.AutoExecutor(folder=os.path.join(args.results, ".submitit", "%j"), cluster="slurm")
    executor.update_parameters(timeout_min=args.time_min, cpus_per_task=args.cpus_per_run, mem_gb=args.mem_gb,
                               slurm_array_parallelism=args.array_parallelism, name="hjbppo-replicate",
                               **({"slurm_partition": args.partition} if args.partition else {}))
    tasks, variants, seeds, lams, arms = zip(*runs)
    n = len(runs)
    jobs = executor.map_array(run_one, tasks, variants, seeds, lams, arms, [args.total_timesteps] * n,
                              [args.results] * n, [args.checkpoint_every] * n, [args.engine] * n)
    print(f"submitted {n} runs as SLURM job array {jobs[0].job_id.split('_')[0]}", flush=True)

    def finished():
        pending = dict(zip(jobs, runs))
        while pending:
            for job in [j for j in pending if j.done()]:
                run = pending.pop(job)
                try:
                    yield run, job.result()
                except Exception as e:  # the job itself died (time limit, node failure): one line, go on
                    yield run, ("failed (job)", 0.0, str(e).strip().splitlines()[-1])
            time.sleep(2)

    return report(finished(), n)


def main(argv=None):
    args = parse_args(argv)
    runs = grid(args)
    print(f"{len(runs)} jobs ({sum(len(r[2]) for r in runs)} runs) of {args.total_timesteps} steps into "
          f"{args.results} ({args.launcher}, engine {args.engine})", flush=True)
    try:
        unfinished = (run_local if args.launcher == "local" else run_slurm)(runs, args)
    except OSError as e:  # the sweep's own files (a run's are its own process's): submitit's, the results tree
        print(f"replicate.py: error: cannot write {e.filename or args.results} ({e.strerror or e}); once that is "
              "fixed, the same command continues", file=sys.stderr)
        return 1
    failed = [u for u in unfinished if u[1].startswith("failed")]
    busy = [u for u in unfinished if u[1] == "busy"]
    if STOP["signal"]:
        print(f"stopped by {signal.Signals(STOP['signal']).name}: {len(runs) - len(unfinished)}/{len(runs)} jobs "
              f"complete, {sum(u[1] == 'stopped' for u in unfinished)} checkpointed, {len(failed)} failed; the same "
              "command continues")
        return 128 + STOP["signal"]
    print(f"finished: {len(runs) - len(unfinished)}/{len(runs)} jobs complete, {len(failed)} failed"
          + (f", {len(busy)} busy in another process (rerun once it has ended)" if busy else ""))
    for job, status, last in failed + busy:
        print(f"  {job_name(*job)}: {status}: {last}")
    return 1 if unfinished else 0


if __name__ == "__main__":
    sys.exit(main())
