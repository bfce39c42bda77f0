"""The LQR testbed: its dynamics and both exact value functions against independent computations."""
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import lqr  # noqa: E402

STATES = np.array([[1.0, 0.0], [-0.5, 0.8], [0.3, -1.0]])
GAMMA = 0.99


def test_zoh_step_matches_a_fine_runge_kutta_integration():
    ad, bd = lqr.zoh()
    x0, u = np.array([0.7, -0.4]), np.array([1.3])
    x, h = x0.copy(), lqr.DT / 1000
    f = lambda z: lqr.A @ z + lqr.B @ u  # noqa: E731
    for _ in range(1000):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + f(x + h * k3))
    np.testing.assert_allclose(ad @ x0 + bd @ u, x, rtol=1e-12, atol=1e-14)


def discounted_return(k, x0, steps=4000):
    """sum_t gamma^t R_t of u = -K x on the ZOH system, by a plain loop over steps (every state at once)."""
    ad, bd = lqr.zoh()
    x, total = x0.T.copy(), np.zeros(len(x0))
    for t in range(steps):
        u = -k @ x
        total += GAMMA**t * -(np.einsum("in,ij,jn->n", x, lqr.Q, x) + np.einsum("in,ij,jn->n", u, lqr.R, u)) * lqr.DT
        x = ad @ x + bd @ u
    return total


def test_value_step_is_the_discounted_return_of_its_controller_and_no_other_gain_beats_it():
    p, k = lqr.value_step(GAMMA)
    exact = -np.einsum("ni,ij,nj->n", STATES, p, STATES)
    np.testing.assert_allclose(discounted_return(k, STATES), exact, rtol=1e-9)
    rng = np.random.default_rng(0)
    for _ in range(10):  # any other linear gain does worse from every state
        assert np.all(discounted_return(k + rng.normal(0, 0.3, k.shape), STATES) < exact)


def continuous_return(k, x0, horizon=1500.0, h=0.01):
    """int_0^T e^{-rho t} r dt of u = -K x on dx/dt = A x + B u: the exact closed-loop flow sampled every h, and
    Simpson's rule (rho = -ln gamma per second, r = -(x'Qx + u'Ru) dt per second)."""
    rho, step = -np.log(GAMMA), lqr.zoh(lqr.A - lqr.B @ k, np.zeros((2, 1)), h)[0]
    x, rates = x0.T.copy(), []
    for i in range(int(horizon / h) + 1):
        u = -k @ x
        rates.append(np.exp(-rho * i * h) * -(np.einsum("in,ij,jn->n", x, lqr.Q, x)
                                               + np.einsum("in,ij,jn->n", u, lqr.R, u)) * lqr.DT)
        x = step @ x
    rates = np.array(rates)
    return h / 3 * (rates[0] + rates[-1] + 4 * rates[1:-1:2].sum(0) + 2 * rates[2:-1:2].sum(0))


def test_value_paper_is_the_continuous_discounted_return_of_its_controller_and_no_other_gain_beats_it():
    p, k = lqr.value_paper(GAMMA)
    exact = -np.einsum("ni,ij,nj->n", STATES, p, STATES)
    np.testing.assert_allclose(continuous_return(k, STATES), exact, rtol=1e-6)
    rng = np.random.default_rng(1)
    for _ in range(5):
        assert np.all(continuous_return(k + rng.normal(0, 0.3, k.shape), STATES, horizon=300.0) < exact)


def test_env_steps_the_zoh_system_and_truncates(tmp_path):
    env = gym.make("LinearQuadratic-v0")
    assert env.unwrapped.dt == lqr.DT and env.spec.max_episode_steps == 200
    x, _ = env.reset(seed=3)
    assert np.all(np.abs(x) <= lqr.START)
    ad, bd = lqr.zoh()
    for t in range(200):
        u = np.array([np.sin(t)], dtype=np.float32)
        x_next, r, term, trunc, _ = env.step(u)
        assert r == pytest.approx(-(x @ x + 0.1 * float(u[0]) ** 2) * 0.05)
        np.testing.assert_allclose(x_next, ad @ x + bd @ u.astype(np.float64))
        x = x_next
        assert not term and trunc == (t == 199)


def test_hjbppo_trains_on_it_by_its_module_id(tmp_path):
    proc = subprocess.run([sys.executable, "hjbppo.py", "--env-id", "benchmarks.lqr:LinearQuadratic-v0", "--lambda-hjb",
                           "1.0", "--total-timesteps", "2048", "--eval-episodes", "1", "--run-dir", str(tmp_path)],
                          cwd=os.path.dirname(HERE), capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "deterministic eval over 1 episodes" in proc.stdout
