"""A linear-quadratic regulator whose value functions are known exactly: the testbed for what the HJB term does.

    python hjbppo.py --env-id benchmarks.lqr:LinearQuadratic-v0 --lambda-hjb 1.0      (from the repository root)

Dynamics dx/dt = A x + B u, integrated exactly over each step of dt = 0.05 s with the action held (zero-order hold:
x' = Ad x + Bd u with Ad, Bd from one matrix exponential). Reward per step R = -(x'Qx + u'Ru) dt. The observation is
the full state x, so unlike MuJoCo's observations, x really is the state of eq. (3).

Why these numbers:
- A = [[0.2, 1], [0, -0.5]]: one unstable mode (growth 0.2/s) and one stable one. Unstable, so that doing nothing
  is costly and the optimal controller has something to do; lightly so, so that the untrained policy's returns stay
  moderate. A is non-normal, so the growth over an episode (10 s) exceeds e^2: with u = 0 the state's norm grows up
  to 12.9x (||expm(10 A)||), and from (1, 1) x_1 reaches 17.9.
- B = [0, 1]': one actuator on the second coordinate; (A, B) is controllable.
- Q = I, R = 0.1: state and effort both count, so the optimal gain is neither tiny nor bang-bang.
- Starts uniform in [-1, 1]^2; episodes truncate after 200 steps (10 s); the action bound |u| <= 20 is about
  three times the largest action the optimal controllers take from the start box (6.6 and 7.8), so they are not
  clipped, and an exploring Gaussian policy rarely is.

Exact references (SciPy's Riccati solvers), both V(x) = -x'Px:
- value_step: the per-step-discounted problem, max sum_t gamma^t R_t on the ZOH system, which PPO's TD target and the
  consistent residual aim at (a discounted discrete-time algebraic Riccati equation);
- value_paper: the continuous-time problem whose HJB equation eq. (6) is as printed, discount rate -ln(gamma) per
  second and reward rate R (the per-step reward read per second): a continuous-time algebraic Riccati equation.
"""
import gymnasium as gym
import numpy as np
from scipy.linalg import expm, solve_continuous_are, solve_discrete_are

A = np.array([[0.2, 1.0], [0.0, -0.5]])
B = np.array([[0.0], [1.0]])
Q = np.eye(2)
R = np.array([[0.1]])
DT = 0.05
MAX_STEPS = 200
U_MAX = 20.0
START = 1.0  # starts uniform in [-START, START]^2


def zoh(a=A, b=B, dt=DT):
    """Exact discretisation with the input held over the step: expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]."""
    n, m = b.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n], big[:n, n:] = a, b
    e = expm(big * dt)
    return e[:n, :n], e[:n, n:]


def value_step(gamma):
    """P and the optimal gain K (u = -K x) of max sum_t gamma^t R_t, R_t = -(x'Qx + u'Ru) dt, on the ZOH system."""
    ad, bd = zoh()
    s = np.sqrt(gamma)  # discounting is the undiscounted problem on (sqrt(gamma) Ad, sqrt(gamma) Bd)
    p = solve_discrete_are(s * ad, s * bd, Q * DT, R * DT)
    k = gamma * np.linalg.solve(R * DT + gamma * bd.T @ p @ bd, bd.T @ p @ ad)
    return p, k


def value_paper(gamma):
    """P and K of max int_0^inf e^{-rho t} r dt, rho = -ln(gamma) per second, r = -(x'Qx + u'Ru) dt per second."""
    rho = -np.log(gamma)
    p = solve_continuous_are(A - rho / 2 * np.eye(2), B, Q * DT, R * DT)  # discounting shifts A by -rho/2
    return p, np.linalg.solve(R * DT, B.T @ p)


class LinearQuadratic(gym.Env):
    """The LQR above as a Gymnasium env; env.unwrapped.dt is the step of eq. (6)."""

    def __init__(self, render_mode=None):
        self.dt, self.render_mode = DT, render_mode  # nothing to render
        self.ad, self.bd = zoh()
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gym.spaces.Box(-U_MAX, U_MAX, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-START, START, 2)
        return self.x.copy(), {}

    def step(self, action):
        u = np.clip(np.asarray(action, dtype=np.float64), -U_MAX, U_MAX)
        reward = -(self.x @ Q @ self.x + u @ R @ u) * DT
        self.x = self.ad @ self.x + self.bd @ u
        return self.x.copy(), float(reward), False, False, {}


gym.register("LinearQuadratic-v0", entry_point=LinearQuadratic, max_episode_steps=MAX_STEPS)
