"""Stable-Baselines3's (or sbx's) TD3 on jaxtrack's tracking task, through the Gymnasium
adapter; the peers' side of ``benchmarks/bench_peer_tracking.py``. Runs ONLY in the SB3
virtualenv, which ``bash benchmarks/setup_sb3_env.sh`` makes (torch CPU, SB3, gymnasium and
jaxtrack itself, none of them added to jaxtrack's own dependencies).

    /tmp/sb3venv/bin/python benchmarks/sb3_tracking.py --seed 0 --wall-seconds 300 --out DIR

The environment is :class:`jaxtrack.gym_env.TrackingVectorEnv` (``--num-envs`` robots in
one jitted call, ``autoreset_mode="same_step"``, which is what SB3's ``VecEnv`` expects)
behind a thin SB3 ``VecEnv``. The agent is SB3's ``TD3`` with train.py's settings wherever
SB3 has the same knob (``jaxtrack.learned.config.DEFAULT_TD3``: networks, batch, buffer,
discount, learning rates of actor and critic, target smoothing, policy delay, warm-up of
uniform actions, updates per vector step, the exploration noise annealed over the same
environment steps) and the actor's last layer scaled at initialisation by the same
``actor_output_scale``, so that both start at the structure's zero action. SB3 has no
penalty on the actor's action (``actor_action_penalty``), so it trains without one.
``--library sbx`` runs sbx's TD3 instead (SB3's API on JAX and flax: ``pip install sbx-rl`` in
the same virtualenv), with the same settings (its critic's rate is ``qf_learning_rate``).

Training stops after ``--wall-seconds`` of wall clock from the first reset (the jitted
environment's compilation included, as in train.py's ``wall_s``). Every
``--snapshot-seconds`` the actor's weights go to ``DIR/actor-<k>.npz`` (flax's layout:
``kernel_i`` ``(in, out)``, ``bias_i``); the time spent saving is not counted. Prints one
JSON object: the snapshots (wall, environment steps, updates, file) and the throughput.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import stable_baselines3
import torch
from stable_baselines3 import TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import VectorizedActionNoise
from stable_baselines3.common.utils import update_learning_rate
from stable_baselines3.common.vec_env import VecEnv

from jaxtrack.gym_env import TrackingVectorEnv
from jaxtrack.learned.config import DEFAULT_TD3


class TrackingSB3VecEnv(VecEnv):
    """SB3's ``VecEnv`` over :class:`TrackingVectorEnv` with the same-step autoreset:
    ``dones = terminated | truncated``; an ended robot's last observation goes to
    ``infos[i]["terminal_observation"]`` and a time limit to ``"TimeLimit.truncated"`` (so
    SB3 bootstraps through it, as jaxtrack's TD3 does)."""

    def __init__(self, num_envs: int, structure: str, seed: int):
        self.envs = TrackingVectorEnv(num_envs, structure, autoreset_mode="same_step")
        super().__init__(
            num_envs, self.envs.single_observation_space, self.envs.single_action_space
        )
        self._seed, self._actions = seed, None

    def reset(self) -> np.ndarray:
        obs, _ = self.envs.reset(seed=self._seed)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        obs, reward, terminated, truncated, info = self.envs.step(self._actions)
        dones = terminated | truncated
        infos = [{} for _ in range(self.num_envs)]
        for i in np.flatnonzero(dones):
            infos[i]["terminal_observation"] = info["final_obs"][i]
            infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return obs, reward.astype(np.float32), dones, infos

    def close(self) -> None:
        self.envs.close()

    def get_attr(self, attr_name: str, indices=None) -> list:
        return [getattr(self.envs, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        setattr(self.envs, attr_name, value)

    def env_method(self, method_name: str, *args, indices=None, **kwargs) -> list:
        raise NotImplementedError("the tracking VecEnv has no per-robot methods.")

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False] * len(self._get_indices(indices))


class AnnealedNoise(VectorizedActionNoise):
    """Gaussian exploration noise for all robots at once, its std annealed linearly from
    ``start`` to ``end`` over ``horizon`` environment steps (``jaxtrack.rl.td3
    .exploration_std``)."""

    def __init__(self, n_envs: int, size: int, start: float, end: float, horizon: float, seed: int):
        self.n_envs, self.size = n_envs, size
        self.start, self.end, self.horizon = start, end, horizon
        self.env_steps = 0
        self.rng = np.random.default_rng(seed)

    def __call__(self) -> np.ndarray:
        fraction = min(self.env_steps / self.horizon, 1.0)
        std = self.start + fraction * (self.end - self.start)
        self.env_steps += self.n_envs
        return std * self.rng.standard_normal((self.n_envs, self.size))

    def reset(self, indices=None) -> None:
        pass


class TwoRateTD3(TD3):
    """SB3's TD3 with its actor and critic on learning rates of their own (train.py's
    ``actor_lr`` and ``critic_lr``; SB3 has one rate for both)."""

    def __init__(self, *args, actor_lr: float, critic_lr: float, **kwargs):
        self.actor_lr, self.critic_lr = actor_lr, critic_lr
        super().__init__(*args, **kwargs)

    def _update_learning_rate(self, optimizers) -> None:
        update_learning_rate(self.actor.optimizer, self.actor_lr)
        update_learning_rate(self.critic.optimizer, self.critic_lr)


def actor_arrays(model: TD3) -> dict[str, np.ndarray]:
    """The actor's layers in flax's layout (``kernel_i`` ``(in, out)``, ``bias_i``): SB3's
    torch ``Linear`` (``kernel`` is ``weight.T``) or sbx's flax ``Dense`` layers."""
    out: dict[str, np.ndarray] = {}
    if hasattr(model.policy, "actor_state"):  # sbx: flax parameters, already (in, out)
        layers = model.policy.actor_state.params["params"]
        for i in range(len(layers)):
            out[f"kernel_{i}"] = np.asarray(layers[f"Dense_{i}"]["kernel"], np.float32)
            out[f"bias_{i}"] = np.asarray(layers[f"Dense_{i}"]["bias"], np.float32)
        return out
    layers = [m for m in model.actor.mu if isinstance(m, torch.nn.Linear)]
    for i, layer in enumerate(layers):
        out[f"kernel_{i}"] = layer.weight.detach().numpy().T.astype(np.float32)
        out[f"bias_{i}"] = layer.bias.detach().numpy().astype(np.float32)
    return out


def scale_output_layer(model: TD3, scale: float) -> None:
    """Multiply the actor's (and its target's) last kernel by ``scale`` at initialisation, as
    train.py's ``actor_output_scale`` does, with a zero bias as flax's, so the policy starts
    near the zero action."""
    if hasattr(model.policy, "actor_state"):  # sbx
        state = model.policy.actor_state

        def scaled(params):
            layers = dict(params["params"])
            last = f"Dense_{len(layers) - 1}"
            layers[last] = {**layers[last], "kernel": layers[last]["kernel"] * scale}
            return {"params": layers}

        model.policy.actor_state = state.replace(
            params=scaled(state.params), target_params=scaled(state.target_params)
        )
        return
    with torch.no_grad():
        for actor in (model.actor, model.actor_target):
            last = [m for m in actor.mu if isinstance(m, torch.nn.Linear)][-1]
            last.weight.mul_(scale)
            last.bias.zero_()  # torch's default is uniform; flax's (jaxtrack, sbx) zeros


class WallBudget(BaseCallback):
    """Stops training after ``seconds`` of wall clock (saving excluded) and saves the actor
    every ``every`` seconds."""

    def __init__(self, seconds: float, every: float, out: Path):
        super().__init__()
        self.seconds, self.every, self.out = seconds, every, out
        self.snapshots: list[dict] = []
        self.paused, self.due = 0.0, every
        self.t0 = time.perf_counter()

    def wall(self) -> float:
        return time.perf_counter() - self.t0 - self.paused

    def snapshot(self) -> None:
        t = time.perf_counter()
        path = self.out / f"actor-{len(self.snapshots)}.npz"
        np.savez(path, **actor_arrays(self.model))
        self.snapshots.append(
            {
                "wall_s": self.wall(),
                "env_steps": int(self.model.num_timesteps),
                "updates": int(self.model._n_updates),
                "file": path.name,
            }
        )
        self.paused += time.perf_counter() - t

    def _on_step(self) -> bool:
        wall = self.wall()
        if wall >= self.due:
            self.snapshot()
            self.due = self.every * (wall // self.every + 1)  # one per interval at most
        return wall < self.seconds


def _version(library: str) -> str:
    if library == "sbx":
        import sbx

        return f"sbx {sbx.__version__} (stable-baselines3 {stable_baselines3.__version__})"
    return f"stable-baselines3 {stable_baselines3.__version__}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--wall-seconds", type=float, required=True)
    parser.add_argument("--snapshot-seconds", type=float, default=30.0)
    parser.add_argument("--num-envs", type=int, default=DEFAULT_TD3.num_envs)
    parser.add_argument("--structure", default="hybrid")
    parser.add_argument("--torch-threads", type=int, default=0, help="0: torch's default")
    parser.add_argument(
        "--library", choices=("sb3", "sbx"), default="sb3", help="sbx: SB3's API on JAX"
    )
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    cfg = DEFAULT_TD3
    env = TrackingSB3VecEnv(args.num_envs, args.structure, args.seed)
    size = env.action_space.shape[0]
    noise = AnnealedNoise(
        args.num_envs,
        size,
        cfg.exploration_noise_start,
        cfg.exploration_noise_end,
        cfg.exploration_anneal_fraction * cfg.total_steps,
        args.seed,
    )
    if args.library == "sbx":
        from sbx import TD3 as SbxTD3

        agent, rates = SbxTD3, dict(learning_rate=cfg.actor_lr, qf_learning_rate=cfg.critic_lr)
    else:
        agent, rates = TwoRateTD3, dict(actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr)
    model = agent(
        "MlpPolicy",
        env,
        **rates,
        buffer_size=cfg.buffer_size,
        learning_starts=cfg.learning_starts,
        batch_size=cfg.batch_size,
        tau=cfg.tau,
        gamma=cfg.gamma,
        train_freq=(1, "step"),
        gradient_steps=cfg.updates_per_step,
        action_noise=noise,
        policy_delay=cfg.policy_delay,
        target_policy_noise=cfg.target_noise,
        target_noise_clip=cfg.target_noise_clip,
        policy_kwargs=dict(net_arch=list(cfg.hidden_sizes)),
        seed=args.seed,
        device="cpu",
    )
    scale_output_layer(model, cfg.actor_output_scale)
    budget = WallBudget(args.wall_seconds, args.snapshot_seconds, args.out)
    model.learn(total_timesteps=10**12, callback=budget)
    budget.snapshot()
    wall = budget.snapshots[-1]["wall_s"]
    result = {
        "seed": args.seed,
        "library": args.library,
        "version": _version(args.library),
        "sb3": stable_baselines3.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "snapshots": budget.snapshots,
        "env_steps_per_s": budget.snapshots[-1]["env_steps"] / wall,
        "updates_per_s": budget.snapshots[-1]["updates"] / wall,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
