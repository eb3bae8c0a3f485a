"""Gymnasium adapters of the tracking environment (:class:`jaxtrack.env.TrackingEnv`, the
TD3 agent's environment of eq. 13-17; docs/HYBRID.md), for Gymnasium 1.x.

    import gymnasium
    import jaxtrack.gym_env  # registers jaxtrack/Tracking-v0

    env = gymnasium.make("jaxtrack/Tracking-v0", structure="hybrid", reference="circle")
    envs = gymnasium.make_vec(
        "jaxtrack/Tracking-v0", num_envs=512, vectorization_mode="vector_entry_point"
    )

* :class:`TrackingGymEnv`, a ``gymnasium.Env``: one step is one decision interval (10
  control samples of the dynamic plant with the action's gains held); observation eq. 13
  (13 values, ``Box(-inf, inf)``), action ``Box(-1, 1, (action_size,))``, reward eq. 15-17.
  ``terminated``: the robot diverged or left ``max_position_error``; ``truncated``: the
  episode's time limit (``EnvConfig.episode_seconds``). ``reset(seed=s)`` is the jaxtrack
  environment's ``reset(jax.random.key(s))``; a reset without a seed draws its key from the
  env's ``np_random``. ``render_mode="rgb_array"`` draws the reference and the robot with a
  small NumPy rasteriser.
* :class:`TrackingVectorEnv`, a ``gymnasium.vector.VectorEnv``: ``num_envs`` robots in one
  jitted call per step, with Gymnasium's default ``NEXT_STEP`` autoreset: the step after a
  sub-environment ended resets it (its action is ignored, reward 0, no end flags). With
  ``autoreset_mode="same_step"`` (``AutoresetMode.SAME_STEP``, what Stable-Baselines3's
  ``VecEnv`` and other libraries of that family expect) the step in which a sub-environment
  ends resets it at once: it returns the new episode's first observation, and the ended
  episode's last one in ``info["final_obs"]`` (its end-of-episode info in
  ``info["final_info"]``), both ``(num_envs, ...)`` arrays valid where the mask
  ``info["_final_obs"]`` is set. ``reset(seed=s)`` gives sub-environment ``i`` the key
  ``jax.random.split(jax.random.key(s), num_envs + 1)[i]``; the last key seeds the
  autoresets, and a same-step reset draws the key that the next call of a next-step
  environment would, so both modes reset to the same states.

``structure`` is ``"hybrid"``, ``"td3"``, ``"td3-pd"`` or ``"lqr-rl"``; ``reference`` is
``None`` (a random training reference per episode, as in training), ``"circle"`` or
``"figure_eight"`` (the paper's eq. 41-42 time-scaled to be feasible) or a
``jaxtrack.references.Reference``;
``config`` is an :class:`~jaxtrack.env.EnvConfig` or a dict of its fields.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from jaxtrack import references as refs
from jaxtrack.checks import positive_int
from jaxtrack.env import EnvConfig, EnvState, TrackingEnv
from jaxtrack.seeds import is_int_seed, seed_key

ENV_ID = "jaxtrack/Tracking-v0"
RENDER_SIZE = 256


def _config(config: EnvConfig | dict | None) -> EnvConfig:
    if config is None or isinstance(config, EnvConfig):
        return EnvConfig() if config is None else config
    if isinstance(config, dict):
        return EnvConfig.from_dict(config)
    raise ValueError(f"config must be an EnvConfig or a dict, got {type(config).__name__}.")


def _reference(reference: Any, robot: Any) -> refs.Reference | None:
    if reference is None or isinstance(reference, refs.Reference):
        return reference
    named = refs.named_references("paper")
    if isinstance(reference, str) and reference in named:
        return refs.feasible_variant(named[reference](), robot)
    choices = ", ".join(repr(n) for n in named)
    raise ValueError(
        f"reference must be None, {choices} or a jaxtrack Reference, got {reference!r}."
    )


class FixedReferenceEnv(TrackingEnv):
    """:class:`TrackingEnv` on one given reference (offsets and scenarios still drawn)."""

    def __init__(self, config: EnvConfig, structure: Any, reference: refs.Reference):
        super().__init__(dataclasses.replace(config, reference_pool=0), structure)
        self.fixed_reference = reference

    def episode_draws(self, key: jax.Array):
        _, offset, scenario, k_robot = super().episode_draws(key)
        return self.fixed_reference, offset, scenario, k_robot


def make_tracking_env(
    structure: str = "hybrid", reference: Any = None, config: EnvConfig | dict | None = None
) -> TrackingEnv:
    """The jaxtrack environment behind both adapters."""
    config = _config(config)
    fixed = _reference(reference, config.robot_params())
    if fixed is None:
        return TrackingEnv(config, structure)
    # A fixed reference needs no pool; episode_draws ignores the pool's key.
    return FixedReferenceEnv(config, structure, fixed)


def _spaces(env: TrackingEnv) -> tuple[spaces.Box, spaces.Box]:
    obs = spaces.Box(-np.inf, np.inf, (env.observation_size,), np.float32)
    act = spaces.Box(-1.0, 1.0, (env.action_size,), np.float32)
    return obs, act


def _info(state: EnvState) -> dict[str, Any]:
    return {k: np.asarray(v) for k, v in state.info.items()}


def _autoreset_mode(mode: AutoresetMode | str) -> AutoresetMode:
    """``NEXT_STEP`` or ``SAME_STEP`` (or their names, any case); one sentence otherwise."""
    names = {m.name.lower(): m for m in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP)}
    if isinstance(mode, AutoresetMode) and mode in names.values():
        return mode
    if isinstance(mode, str) and mode.lower() in names:
        return names[mode.lower()]
    raise ValueError(
        f"autoreset_mode must be 'next_step' or 'same_step' (gymnasium.vector.AutoresetMode), "
        f"got {mode!r}."
    )


class TrackingGymEnv(gymnasium.Env):
    """One robot of :class:`jaxtrack.env.TrackingEnv` as a ``gymnasium.Env`` (module
    docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        structure: str = "hybrid",
        reference: Any = None,
        config: EnvConfig | dict | None = None,
        render_mode: str | None = None,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}.")
        self.env = make_tracking_env(structure, reference, config)
        self.render_mode = render_mode
        self.observation_space, self.action_space = _spaces(self.env)
        self._reset = jax.jit(self.env.reset)
        self._step = jax.jit(self.env.step)
        self._path = jax.jit(self._reference_path)
        self.state: EnvState | None = None
        self._trail: list[np.ndarray] = []
        self._ref_path: np.ndarray | None = None

    def _reference_path(self, reference: refs.Reference) -> jax.Array:
        times = jnp.linspace(0.0, self.env.config.episode_seconds, 400, dtype=jnp.float32)
        s = jax.vmap(refs.sample, in_axes=(None, 0))(reference, times)
        return jnp.stack([s.x, s.y], -1)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        self.state = self._reset(seed_key(seed, "seed"))
        self._trail = [np.asarray(self.state.robot.plant.pose[:2])]
        self._ref_path = None
        return np.asarray(self.state.obs), _info(self.state)

    def step(self, action):
        if self.state is None:
            raise RuntimeError("call reset() before step().")
        action = np.asarray(action, np.float32).reshape(self.action_space.shape)
        self.state = self._step(self.state, action)
        s = self.state
        self._trail.append(np.asarray(s.robot.plant.pose[:2]))
        return (
            np.asarray(s.obs),
            float(s.reward),
            bool(s.terminated),
            bool(s.truncated),
            _info(s),
        )

    def render(self) -> np.ndarray | None:
        """An ``(RENDER_SIZE, RENDER_SIZE, 3)`` uint8 image: the reference (grey), the
        robot's path (blue) and the robot now (red, with a heading tick)."""
        if self.render_mode is None or self.state is None:
            return None
        if self._ref_path is None:
            self._ref_path = np.asarray(self._path(self.state.reference))
        pose = np.asarray(self.state.robot.plant.pose)
        return rasterise(self._ref_path, np.asarray(self._trail), pose)


def rasterise(reference: np.ndarray, trail: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points of ``reference`` and ``trail`` (N, 2) and the robot ``pose`` drawn into a white
    square image, the view fitted to all of them with a margin."""
    size = RENDER_SIZE
    image = np.full((size, size, 3), 255, np.uint8)
    points = np.concatenate([reference, trail, pose[None, :2]])
    points = points[np.all(np.isfinite(points), -1)]
    if points.size == 0:
        return image
    low, high = points.min(0), points.max(0)
    centre, span = (low + high) / 2, max(float(np.max(high - low)), 0.5) * 1.15

    def pixels(xy):
        uv = (np.asarray(xy, np.float64) - centre) / span + 0.5
        col = np.clip((uv[..., 0] * (size - 1)).round().astype(int), 0, size - 1)
        row = np.clip(((1 - uv[..., 1]) * (size - 1)).round().astype(int), 0, size - 1)
        return row, col

    def dots(xy, colour, radius=1):
        xy = xy[np.all(np.isfinite(xy), -1)]
        if xy.size == 0:
            return
        row, col = pixels(xy)
        for dr in range(-radius, radius + 1):
            for dc in range(-radius, radius + 1):
                image[np.clip(row + dr, 0, size - 1), np.clip(col + dc, 0, size - 1)] = colour

    dots(reference, (160, 160, 160))
    dots(trail, (40, 90, 220))
    if np.all(np.isfinite(pose)):
        tick = pose[:2] + np.linspace(0, 0.08 * span, 8)[:, None] * np.array(
            [np.cos(pose[2]), np.sin(pose[2])]
        )
        dots(pose[None, :2], (220, 30, 30), radius=4)
        dots(tick, (120, 0, 0))
    return image


class TrackingVectorEnv(VectorEnv):
    """``num_envs`` robots of :class:`jaxtrack.env.TrackingEnv` stepped in one jitted call,
    with Gymnasium's ``NEXT_STEP`` autoreset or, with ``autoreset_mode="same_step"``, its
    ``SAME_STEP`` one (module docstring)."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        structure: str = "hybrid",
        reference: Any = None,
        config: EnvConfig | dict | None = None,
        render_mode: str | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
    ):
        num_envs = positive_int(num_envs, "num_envs")
        if render_mode is not None:
            raise ValueError("the vector environment does not render; use TrackingGymEnv.")
        mode = _autoreset_mode(autoreset_mode)
        self.metadata = {**self.metadata, "autoreset_mode": mode}
        self.same_step = mode == AutoresetMode.SAME_STEP
        self.env = make_tracking_env(structure, reference, config)
        self.num_envs = num_envs
        self.render_mode = None
        self.single_observation_space, self.single_action_space = _spaces(self.env)
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, num_envs)
        env = self.env

        def reset_all(keys):
            return jax.vmap(env.reset)(keys)

        same_step = self.same_step

        def step_all(states, actions, needs_reset, key):
            """``(stepped, next_states)``: every robot stepped, then the robots of
            ``needs_reset`` (next step: those whose episode ended in the previous call;
            same step: those whose episode ends in this one) replaced by fresh episodes;
            ``stepped`` only in the same-step mode (``None`` otherwise)."""
            stepped = jax.vmap(env.step)(states, actions)
            if same_step:
                needs_reset = (stepped.terminated > 0) | (stepped.truncated > 0)

            def with_resets(stepped):
                fresh = jax.vmap(env.reset)(jax.random.split(key, num_envs))

                def pick(a, b):
                    mask = needs_reset.reshape(needs_reset.shape + (1,) * (a.ndim - 1))
                    return jnp.where(mask, a, b)

                return jax.tree_util.tree_map(pick, fresh, stepped)

            # The resets run only in the calls in which some robot's episode is to restart.
            after = jax.lax.cond(jnp.any(needs_reset), with_resets, lambda s: s, stepped)
            return (stepped, after) if same_step else (None, after)

        self._reset_all = jax.jit(reset_all)
        self._step_all = jax.jit(step_all)
        self.states: EnvState | None = None
        self._needs_reset = np.zeros(num_envs, bool)
        self._key = jax.random.key(0)

    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        elif not is_int_seed(seed):
            raise ValueError("seed must be an integer (one seed for all sub-environments).")
        keys = jax.random.split(seed_key(seed, "seed"), self.num_envs + 1)
        self._key = keys[-1]
        self.states = self._reset_all(keys[:-1])
        self._needs_reset = np.zeros(self.num_envs, bool)
        return np.asarray(self.states.obs), _info(self.states)

    def step(self, actions):
        if self.states is None:
            raise RuntimeError("call reset() before step().")
        actions = np.asarray(actions, np.float32).reshape(self.action_space.shape)
        self._key, key = jax.random.split(self._key)
        if self.same_step:
            # the key a next-step environment would reset with in the following call
            key = jax.random.split(self._key)[1]
        stepped, self.states = self._step_all(
            self.states, actions, jnp.asarray(self._needs_reset), key
        )
        s = stepped if self.same_step else self.states
        terminated = np.asarray(s.terminated) > 0
        truncated = np.asarray(s.truncated) > 0
        ended = terminated | truncated
        info = _info(self.states)
        if self.same_step:
            info.update(final_obs=np.asarray(s.obs), _final_obs=ended)
            info.update(final_info=_info(s), _final_info=ended)
        else:
            self._needs_reset = ended
        return np.asarray(self.states.obs), np.asarray(s.reward), terminated, truncated, info


if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="jaxtrack.gym_env:TrackingGymEnv",
        vector_entry_point="jaxtrack.gym_env:TrackingVectorEnv",
    )
