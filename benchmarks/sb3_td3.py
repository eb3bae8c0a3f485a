"""Stable-Baselines3 side of benchmarks/bench_td3.py; runs ONLY in the SB3 virtualenv.

Create that environment with ``bash benchmarks/setup_sb3_env.sh`` (torch CPU, SB3,
gymnasium; none of them is a jaxtrack dependency). Prints one JSON object on stdout.

Modes:
  time-to-return  train TD3 on Pendulum-v1 (rl-zoo hyper-parameters) and record the
                  training wall clock until the deterministic policy's mean return over
                  ``--eval-episodes`` episodes reaches ``--threshold`` (evaluations every
                  ``--eval-every`` steps; their own time is excluded).
  updates         gradient updates per second of SB3 TD3 (batch 256, given net_arch).
  trajectory      gymnasium Pendulum-v1 steps (state before, obs after, reward) for given
                  initial states and actions, for the cross-check of our JAX pendulum.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise

# rl-baselines3-zoo hyperparams/td3.yml, Pendulum-v1
ZOO = dict(
    gamma=0.98,
    buffer_size=200_000,
    learning_starts=10_000,
    gradient_steps=1,
    train_freq=1,
    learning_rate=1e-3,
    policy_kwargs=dict(net_arch=[400, 300]),
)
ZOO_NOISE_STD = 0.1


def evaluate(model: TD3, episodes: int, seed: int) -> float:
    env = gym.make("Pendulum-v1")
    total = 0.0
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
    return total / episodes


class TimeToReturn(BaseCallback):
    def __init__(self, args: argparse.Namespace, t0: float) -> None:
        super().__init__()
        self.args = args
        self.t0 = t0
        self.eval_time = 0.0
        self.log: list[list[float]] = []
        self.reached: dict | None = None

    def _on_step(self) -> bool:
        if self.num_timesteps % self.args.eval_every:
            return True
        t_eval = time.perf_counter()
        train_s = t_eval - self.t0 - self.eval_time
        ret = evaluate(self.model, self.args.eval_episodes, 10_000)
        self.eval_time += time.perf_counter() - t_eval
        self.log.append([self.num_timesteps, round(train_s, 2), round(ret, 1)])
        if ret >= self.args.threshold and self.reached is None:
            self.reached = {"env_steps": self.num_timesteps, "wall_s": train_s, "return": ret}
            return not self.args.stop
        return True


def time_to_return(args: argparse.Namespace) -> dict:
    t0 = time.perf_counter()
    env = gym.make("Pendulum-v1")
    noise = NormalActionNoise(np.zeros(1), ZOO_NOISE_STD * np.ones(1))
    model = TD3("MlpPolicy", env, action_noise=noise, seed=args.seed, verbose=0, **ZOO)
    cb = TimeToReturn(args, t0)
    model.learn(total_timesteps=args.max_steps, callback=cb)
    return {"seed": args.seed, "reached": cb.reached, "log": cb.log}


def updates(args: argparse.Namespace) -> dict:
    env = gym.make("Pendulum-v1")
    model = TD3(
        "MlpPolicy",
        env,
        learning_starts=10**9,
        batch_size=256,
        policy_kwargs=dict(net_arch=args.net_arch),
        seed=0,
        verbose=0,
    )
    model.learn(total_timesteps=2000)  # fills the buffer, no training (learning_starts)
    model.train(gradient_steps=200, batch_size=256)  # warm-up
    t = time.perf_counter()
    model.train(gradient_steps=args.updates, batch_size=256)
    dt = time.perf_counter() - t
    return {"net_arch": args.net_arch, "updates_per_s": args.updates / dt}


def trajectory(args: argparse.Namespace) -> dict:
    spec = json.loads(sys.stdin.read())
    env = gym.make("Pendulum-v1").unwrapped
    env.reset(seed=0)
    out = []
    for (th, thdot), actions in zip(spec["init"], spec["actions"], strict=True):
        env.state = np.array([th, thdot], dtype=np.float64)
        rows = []
        for a in actions:
            before = [float(x) for x in env.state]
            obs, r, _, _, _ = env.step(np.array([2.0 * a], dtype=np.float32))
            rows.append(before + [float(x) for x in obs] + [float(r)])
        out.append(rows)
    return {"trajectories": out}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=["time-to-return", "updates", "trajectory"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=20_000)
    p.add_argument("--eval-every", type=int, default=1000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--threshold", type=float, default=-200.0)
    p.add_argument("--stop", action="store_true", help="stop when the threshold is reached")
    p.add_argument("--updates", type=int, default=2000)
    p.add_argument("--net-arch", type=int, nargs="+", default=[256, 256])
    p.add_argument("--torch-threads", type=int, default=0, help="0: torch's default")
    args = p.parse_args()
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    fn = {"time-to-return": time_to_return, "updates": updates, "trajectory": trajectory}
    result = fn[args.mode](args)
    result["torch_threads"] = torch.get_num_threads()
    result["torch"] = torch.__version__
    import stable_baselines3

    result["sb3"] = stable_baselines3.__version__
    print(json.dumps(result))


if __name__ == "__main__":
    main()
