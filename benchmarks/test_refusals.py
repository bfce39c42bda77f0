"""Every bad input the docs promise to handle, in both engines (hjbppo.py and benchmarks/batched.py), as a table: the
input, its one line, the exit status, and the directory it acts on unchanged, compared as a tree listing with a hash
of every file before and after. Each row runs the program's entry point (what `python hjbppo.py ...` and `python
benchmarks/batched.py ...` run) in this process, so that a traceback is an exception that fails the row. A row that
needs root (a read-only bind mount, /proc) runs where the tests run as root, as CI does."""
import contextlib
import hashlib
import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
LQR = "benchmarks.lqr:LinearQuadratic-v0"
SMALL = ["--env-id", LQR, "--lambda-hjb", "1", "--num-steps", "64", "--total-timesteps", "128", "--eval-episodes", "1",
         "--checkpoint-every", "1"]
HJBPPO, BATCHED = os.path.join(ROOT, "hjbppo.py"), os.path.join(HERE, "batched.py")
PROGRAM = {HJBPPO: "hjbppo.py", BATCHED: "batched.py"}  # the name each line starts with, whichever file's check it is
sys.path[:0] = [HERE, ROOT]
import batched  # noqa: E402
import hjbppo  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:.*Overriding environment LinearQuadratic-v0")  # two module paths
AS_ROOT = pytest.mark.skipif(os.geteuid() != 0, reason="a read-only bind mount and mkdir under /proc need root")


def tree(path):
    """{relative path: sha256 of the file, or "dir"}: every file and directory under path, path itself included."""
    listing = {".": "dir"}
    for top, dirs, files in os.walk(path):
        for name in dirs:
            listing[os.path.relpath(os.path.join(top, name), path)] = "dir"
        for name in files:
            with open(os.path.join(top, name), "rb") as f:
                listing[os.path.relpath(os.path.join(top, name), path)] = hashlib.sha256(f.read()).hexdigest()
    return listing


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished hjbppo.py run (runs/done) and a finished batch of seeds 1 2 (batch/), two LQR updates each."""
    base = tmp_path_factory.mktemp("finished")
    for cmd in ([HJBPPO, *SMALL, "--run-dir", str(base / "runs"), "--run-name", "done"],
                [BATCHED, "--seeds", "1", "2", "--run-dir", str(base / "batch"), *SMALL]):
        proc = subprocess.run([sys.executable, *cmd], cwd=ROOT, capture_output=True, text=True, check=False)
        assert proc.returncode == 0, proc.stderr
    return base


def killed(work):  # a run killed before its end: its checkpoint and logs, no model or evaluation
    for name in ("eval.json", "model.pt"):
        os.remove(work / "runs" / "done" / name)


def unfinished(work):  # a batch stopped before its end: its checkpoint, no evaluations
    for seed in (1, 2):
        os.remove(work / "batch" / f"seed{seed}" / "eval.json")


def edit_config(run, **changes):
    config = json.loads((run / "config.json").read_text())
    config["args"].update(changes)
    (run / "config.json").write_text(json.dumps(config))


@contextlib.contextmanager
def read_only(path):
    """path as a read-only bind mount of itself, for real (EROFS), for the command's duration."""
    subprocess.run(["mount", "--bind", str(path), str(path)], check=True)
    try:
        subprocess.run(["mount", "-o", "remount,ro,bind", str(path)], check=True)
        yield
    finally:
        subprocess.run(["umount", str(path)], check=True)


@contextlib.contextmanager
def locked(*lock_files):
    """Another live process holding the POSIX locks on lock_files (as a trainer does), for the command's duration."""
    code = ("import fcntl, sys, time\nfiles = [open(p, 'a+') for p in sys.argv[1:]]\n"
            "[fcntl.lockf(f, fcntl.LOCK_EX) for f in files]\nprint('locked', flush=True)\ntime.sleep(300)")
    holder = subprocess.Popen([sys.executable, "-c", code, *map(str, lock_files)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "locked\n"
        yield
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()


def row(name, argv, line, setup=None, during=None, marks=(), no_wandb=False):
    """argv: the command's, with {w} for the work directory (a copy of the finished runs); line: what the one line
    on stderr must contain, after "<program>: error: " (PROGRAM[argv[0]]); setup(work) prepares the directory (before
    its listing); during(work): a context the command runs in (a read-only mount, a lock held by another process);
    no_wandb: as on a machine without wandb."""
    return pytest.param(argv, line, setup, during, no_wandb, id=name, marks=marks)


def main(argv):
    """The program's `if __name__ == "__main__"` line, on argv."""
    if argv[0] == BATCHED:
        return batched.train(*batched.parse_args(argv[1:]))
    return (hjbppo.evaluate_saved if (args := hjbppo.parse_args(argv[1:])).eval else hjbppo.train)(args)


RUN, BATCH = "{w}/runs/done", "{w}/batch"
ROWS = [
    # the inputs checked before anything is written
    row("unknown env", [HJBPPO, "--env-id", "NoSuchEnv-v0", "--lambda-hjb", "0", "--run-dir", "{w}/new"],
        "unknown environment 'NoSuchEnv-v0'"),
    row("mistyped module", [HJBPPO, "--env-id", "benchmark.lqr:LinearQuadratic-v0", "--lambda-hjb", "1", "--run-dir",
                            "{w}/new"], "unknown environment 'benchmark.lqr:LinearQuadratic-v0' (No module named"),
    row("missing module", [HJBPPO, "--env-id", "nosuchmod:Foo-v0", "--lambda-hjb", "0", "--run-dir", "{w}/new"],
        "unknown environment 'nosuchmod:Foo-v0' (No module named 'nosuchmod'"),
    row("discrete actions", [HJBPPO, "--env-id", "CartPole-v1", "--lambda-hjb", "0", "--run-dir", "{w}/new"],
        "CartPole-v1 has a Discrete action space"),
    row("no paper lambda", [HJBPPO, "--env-id", "Pendulum-v1", "--run-dir", "{w}/new"],
        "the paper has no lambda_HJB for Pendulum-v1; pass --lambda-hjb"),
    row("gamma out of range", [HJBPPO, "--gamma", "2", "--run-dir", "{w}/new"], "--gamma must lie in (0, 1], got 2.0"),
    row("non-positive steps", [HJBPPO, "--num-steps", "0", "--run-dir", "{w}/new"], "--num-steps must be positive"),
    row("fractional integer", [HJBPPO, "--total-timesteps", "1.5", "--run-dir", "{w}/new"],
        "1.5 is not a whole number"),
    row("non-finite float", [HJBPPO, "--learning-rate", "nan", "--run-dir", "{w}/new"], "--learning-rate must be"),
    row("negative seed", [HJBPPO, "--seed", "-1", "--run-dir", "{w}/new"], "--seed must lie in [0, "),
    row("minibatch over the rollout", [HJBPPO, "--num-steps", "64", "--minibatch-size", "128", "--run-dir", "{w}/new"],
        "--minibatch-size must not exceed the rollout (64 steps)"),
    row("zero dt", [HJBPPO, "--dt", "0", "--run-dir", "{w}/new"], "--dt must be positive"),
    row("unknown device", [HJBPPO, "--device", "nosuch", "--run-dir", "{w}/new"], "--device nosuch is not usable here"),
    row("resume and eval", [HJBPPO, "--resume", RUN, "--eval", RUN], "not allowed with argument"),
    row("unknown flag", [HJBPPO, "--no-such-flag"], "unrecognized arguments: --no-such-flag"),
    row("existing run name", [HJBPPO, *SMALL, "--run-dir", "{w}/runs", "--run-name", "done"],
        "{w}/runs/done exists; pick another --run-name, or --resume it"),
    row("uncreatable run dir", [HJBPPO, *SMALL, "--run-dir", "/proc/x"], "--run-dir /proc/x/", marks=AS_ROOT),
    row("track without wandb", [HJBPPO, "--track", "--run-dir", "{w}/new"],
        "--track needs wandb: pip install -r requirements-extras.txt, or drop --track", no_wandb=True),
    # --resume
    row("resume a missing path inside a run", [HJBPPO, "--resume", RUN + "/typo", "--total-timesteps", "256"],
        "cannot read {w}/runs/done/typo/config.json (FileNotFoundError"),
    row("resume a missing path", [HJBPPO, "--resume", "{w}/nope"], "cannot read {w}/nope/config.json"),
    row("resume a config without flags", [HJBPPO, "--resume", RUN],
        "cannot read {w}/runs/done/config.json (KeyError",
        setup=lambda w: (killed(w), (w / "runs/done/config.json").write_text('{"args": {}}'))),
    row("resume a truncated checkpoint", [HJBPPO, "--resume", RUN], "cannot read {w}/runs/done/checkpoint.pt (",
        setup=lambda w: (killed(w), os.truncate(w / "runs/done/checkpoint.pt", 100))),
    row("resume a foreign checkpoint", [HJBPPO, "--resume", RUN],
        "{w}/runs/done/checkpoint.pt is not a checkpoint of this program and version",
        setup=lambda w: (killed(w), shutil.copy(w / "batch/checkpoint_seeds1-2.pt", w / "runs/done/checkpoint.pt"))),
    row("resume a run killed before its first checkpoint", [HJBPPO, "--resume", RUN],
        "{w}/runs/done has no checkpoint: it stopped before its first; remove it and start the run again",
        setup=lambda w: (killed(w), os.remove(w / "runs/done/checkpoint.pt"))),
    row("resume with a contradicting flag", [HJBPPO, "--resume", RUN, "--gamma", "0.9"],
        "--gamma 0.9 contradicts the resumed run's 0.99; drop the flag"),
    row("resume a finished run", [HJBPPO, "--resume", RUN], "has trained 128 steps; pass more --total-timesteps"),
    row("resume fewer steps", [HJBPPO, "--resume", RUN, "--total-timesteps", "64"], "has trained 128 steps",
        setup=killed),
    row("resume a tracked run without wandb", [HJBPPO, "--resume", RUN, "--total-timesteps", "256"],
        "--track needs wandb: pip install -r requirements-extras.txt\n", no_wandb=True,
        setup=lambda w: edit_config(w / "runs/done", track=True)),  # no "drop --track": a resume cannot
    row("resume a live run", [HJBPPO, "--resume", RUN, "--total-timesteps", "256"],
        "{w}/runs/done is being trained by another process; let it finish or stop it first",
        setup=lambda w: (w / "runs/done/run.lock").write_text(""), during=lambda w: locked(w / "runs/done/run.lock")),
    row("resume a read-only run", [HJBPPO, "--resume", RUN, "--total-timesteps", "256"],
        "{w}/runs/done cannot be trained in (Read-only file system); resume a writable copy of it", setup=killed,
        during=lambda w: read_only(w / "runs/done"), marks=AS_ROOT),
    row("eval a corrupt model", [HJBPPO, "--eval", RUN], "cannot read {w}/runs/done/model.pt (",
        setup=lambda w: (w / "runs/done/model.pt").write_bytes(b"not a torch file")),
    # benchmarks/batched.py
    row("batch: no seeds", [BATCHED, "--run-dir", BATCH], "give --seeds K1 K2 ... and --run-dir DIR"),
    row("batch: a repeated seed", [BATCHED, "--seeds", "1", "1", "--run-dir", BATCH], "repeats a seed"),
    row("batch: hjbppo.py's flag", [BATCHED, "--seeds", "1", "--seed", "2", "--run-dir", BATCH],
        "--seed is hjbppo.py's alone"),
    row("batch: --track", [BATCHED, "--seeds", "1", "--track", "--run-dir", BATCH], "--track mirrors one run"),
    row("batch: an unknown variant", [BATCHED, "--seeds", "1", "--hjb-variant", "x", "--run-dir", BATCH],
        "argument --hjb-variant: invalid choice"),
    row("batch: a variant's env", [BATCHED, "--seeds", "1", "--env-id", "Swimmer-v4", "--hjb-form", "consistent",
                                   "--hjb-variant", "two-sample", "--run-dir", "{w}/new"],
        "the HJB term's variants are defined for Hopper-v4"),
    row("batch: a variant of the paper's form", [BATCHED, "--seeds", "1", "--env-id", "Hopper-v4", "--hjb-variant",
                                                 "smooth-steps", "--run-dir", "{w}/new"],
        "add --hjb-form consistent"),
    row("batch: a variant at lambda 0", [BATCHED, "--seeds", "1", "--env-id", "Hopper-v4", "--hjb-form", "consistent",
                                         "--lambda-hjb", "0", "--hjb-variant", "simulator-drift", "--run-dir",
                                         "{w}/new"], "give a lambda > 0"),
    row("batch: mistyped module", [BATCHED, "--seeds", "1", "--env-id", "benchmark.lqr:LinearQuadratic-v0",
                                   "--lambda-hjb", "1", "--run-dir", "{w}/new"],
        "unknown environment 'benchmark.lqr:LinearQuadratic-v0' (No module named"),
    row("batch: discrete actions", [BATCHED, "--seeds", "1", "--env-id", "CartPole-v1", "--lambda-hjb", "0",
                                    "--run-dir", "{w}/new"], "CartPole-v1 has a Discrete action space"),
    row("batch: a seed of a finished batch", [BATCHED, "--seeds", "3", "1", "--run-dir", BATCH, *SMALL],
        "{w}/batch/seed1 exists but {w}/batch/checkpoint_seeds3-1.pt does not"),
    row("batch: a seed of a live batch", [BATCHED, "--seeds", "1", "3", "--run-dir", BATCH, *SMALL],
        "{w}/batch/seed1 exists but {w}/batch/checkpoint_seeds1-3.pt does not",
        during=lambda w: locked(w / "batch/checkpoint_seeds1-2.lock", w / "batch/seed1/run.lock",
                                w / "batch/seed2/run.lock")),
    row("batch: a finished batch with a contradicting flag", [BATCHED, "--seeds", "1", "2", "--run-dir", BATCH,
                                                              *SMALL, "--gamma", "0.9"],
        "--gamma 0.9 contradicts {w}/batch/seed1/config.json's 0.99"),
    row("batch: resume a corrupt checkpoint", [BATCHED, "--seeds", "1", "2", "--run-dir", BATCH, *SMALL],
        "cannot read {w}/batch/checkpoint_seeds1-2.pt (",
        setup=lambda w: (unfinished(w), (w / "batch/checkpoint_seeds1-2.pt").write_bytes(b"\0" * 64))),
    row("batch: resume with other seeds' checkpoint", [BATCHED, "--seeds", "1", "2", "--run-dir", BATCH, *SMALL,
                                                        "--total-timesteps", "256"],
        "is not a checkpoint of this batched.py",
        setup=lambda w: (unfinished(w), shutil.copy(w / "runs/done/checkpoint.pt",
                                                    w / "batch/checkpoint_seeds1-2.pt"))),
    row("batch: resume a read-only batch", [BATCHED, "--seeds", "1", "2", "--run-dir", BATCH, *SMALL,
                                            "--total-timesteps", "256"],
        "{w}/batch cannot be trained in (Read-only file system); resume a writable copy of it",
        setup=unfinished, during=lambda w: read_only(w / "batch"), marks=AS_ROOT),
]


@pytest.mark.parametrize("argv,line,setup,during,no_wandb", ROWS)
def test_a_bad_input_is_one_line_exit_2_and_the_directory_is_as_it_was(finished, tmp_path, monkeypatch, capsys, argv,
                                                                      line, setup, during, no_wandb):
    work = tmp_path / "w"
    shutil.copytree(finished, work)
    if setup:
        setup(work)
    if no_wandb:
        find_spec = importlib.util.find_spec
        monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "wandb" else find_spec(n, *a))
    monkeypatch.chdir(ROOT)  # where the LQR's module id imports
    monkeypatch.setattr(sys, "argv", [a.replace("{w}", str(work)) for a in argv])  # as `python <program> ...` sets it
    capsys.readouterr()
    with during(work) if during else contextlib.nullcontext():
        before = tree(work)
        with pytest.raises(SystemExit) as exit_status:
            main(sys.argv)
        after = tree(work)
    err = capsys.readouterr().err
    assert exit_status.value.code == 2, err
    assert err.count("\n") == 1 and err.startswith(f"{PROGRAM[argv[0]]}: error: "), err
    assert line.replace("{w}", str(work)) in err, err
    assert after == before, sorted(set(after.items()) ^ set(before.items()))
