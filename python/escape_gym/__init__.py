"""escape's simulator as Gymnasium environments (docs/PYTHON.md).

A robot vacuum (0.35 m square, differential drive, a 500-beam 360 degree lidar) must drive
out of a dead zone to a target pose. The scenes, the 42-action set, the action mask, the
observation, the reward and the episode ending are escape's own (escape-sim, in Rust), so
what a Python agent learns here is measured the same way as `escape eval` measures it.

    import gymnasium as gym, escape_gym
    env = gym.make("escape_gym/Escape-v0", scenes="family:room")
    obs, info = env.reset(seed=1)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample(mask=info["action_mask"]))

Observation: one float32 vector, `lidar` (beams, range / range_max, beam 0 ahead,
counter-clockwise), then `target` (5: d / distance_scale, cos and sin of its bearing, cos
and sin of its heading, in the robot frame), then `mask` (actions: the fraction of the
interval each action may run; 0 = masked). `env.unwrapped.slices` names the three parts.

info: `action_mask` (int8, 1 = allowed, as `Discrete.sample(mask=...)` takes it), `outcome`
(success, collision, stuck, timeout or None), `scene` (its name), `substeps` driven.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from . import _escape

__all__ = ["EscapeEnv", "EscapeVectorEnv", "SCENES_HELP"]
__version__ = _escape.__version__

SCENES_HELP = (
    "scenes: 'family:NAME' (a training family: room, clutter, pocket, deadend, ring, mix, partition, "
    "dining, chairs), 'suite:NAME' (that family in the out-of-distribution suite; also doorway, bed, "
    "dense), 'test:CATEGORY' or 'train:CATEGORY' (a block of a fixed set: simple, N, N+C, N+C+S, "
    "N+C+S+L), or a path to scenario JSON files"
)


def _spaces(beams: int, actions: int):
    low = np.concatenate([np.zeros(beams), [0.0, -1.0, -1.0, -1.0, -1.0], np.zeros(actions)]).astype(np.float32)
    high = np.concatenate([np.ones(beams), [1000.0, 1.0, 1.0, 1.0, 1.0], np.ones(actions)]).astype(np.float32)
    return spaces.Box(low, high, dtype=np.float32), spaces.Discrete(actions)


def _obs(raw: bytes, n: int | None = None) -> np.ndarray:
    # A copy (frombuffer's view of the bytes is read-only). The simulator clamps every range
    # to [range_min, range_max], so the lidar part is within [0, 1] as the space says.
    a = np.frombuffer(raw, dtype="<f4").astype(np.float32)
    return a if n is None else a.reshape(n, -1)


class EscapeEnv(gym.Env):
    """One robot. `scenes` as in SCENES_HELP; `config` a list of `escape --set` overrides
    ("lidar.noise_sigma=0.01"); `render_mode` "rgb_array" (a top view, `render_size` pixels
    square)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        scenes: str = "family:room",
        config: list[str] | None = None,
        render_mode: str | None = None,
        render_size: int = 256,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: only 'rgb_array'")
        self._sim = _escape.Sim(scenes, 0, list(config or []))
        self.render_mode = render_mode
        self.render_size = render_size
        beams, actions = self._sim.beams, self._sim.actions
        self.observation_space, self.action_space = _spaces(beams, actions)
        self.slices = {
            "lidar": slice(0, beams),
            "target": slice(beams, beams + 5),
            "mask": slice(beams + 5, beams + 5 + actions),
        }
        table, dt = self._sim.action_table()
        self.action_table = np.array(table, dtype=np.float32)  # (angular_z, linear_x) per action
        self.control_interval = dt
        self.scenes = scenes
        self._last = None

    def _info(self, obs: np.ndarray, **extra: Any) -> dict[str, Any]:
        mask = obs[self.slices["mask"]]
        return {"action_mask": (mask > 0).astype(np.int8), **extra}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """options: {"scene_index": i} drives scene i of the source; {"scenario": json} a
        scenario file's contents."""
        super().reset(seed=seed)
        options = options or {}
        if "scenario" in options:
            obs = _obs(self._sim.reset_to_scenario(options["scenario"]))
            info = {"scene": "<options>", "scene_index": -1}
        else:
            # Without a seed the episode follows the environment's own stream (seeded by the
            # first reset); with one, the scene and the sensor noise both restart from it.
            raw, info = self._sim.reset(seed=seed, index=options.get("scene_index"))
            obs = _obs(raw)
        self._last = obs
        return obs, self._info(obs, **info)

    def step(self, action):
        raw, reward, terminated, truncated, outcome, substeps = self._sim.step(int(action))
        obs = _obs(raw)
        self._last = obs
        return obs, float(reward), bool(terminated), bool(truncated), self._info(obs, outcome=outcome, substeps=substeps)

    def action_masks(self) -> np.ndarray:
        """The valid actions (bool), as sb3-contrib's MaskablePPO asks for them."""
        if self._last is None:
            raise RuntimeError("call reset() first")
        return self._last[self.slices["mask"]] > 0

    def scenario_json(self) -> str | None:
        """The current scene as a scenario file (what `escape eval --scenarios` reads)."""
        return self._sim.scenario_json()

    def poses(self):
        """((x, y, theta) of the robot, (x, y, theta) of the target), world frame."""
        return self._sim.poses()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        s = self.render_size
        return np.frombuffer(self._sim.render(s), dtype=np.uint8).reshape(s, s, 3).copy()


class EscapeVectorEnv(VectorEnv):
    """`num_envs` robots stepped together in Rust, the GIL released, split over `threads`
    threads (1, the default; 0: one per core; worth it for 32 robots and more; the result
    does not depend on it). Next-step autoreset,
    Gymnasium's default: the step after an episode ends resets that robot (its action is
    ignored, its reward 0). infos: `action_mask` [num_envs, actions] and `outcome`."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 8,
        scenes: str = "family:room",
        config: list[str] | None = None,
        seed: int = 0,
        threads: int = 1,
    ):
        self._sim = _escape.VecSim(num_envs, scenes, seed, list(config or []), threads)
        probe = _escape.Sim(scenes, 0, list(config or []))
        beams, actions = probe.beams, probe.actions
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = _spaces(beams, actions)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._mask = slice(beams + 5, beams + 5 + actions)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs = _obs(self._sim.reset(seed=seed), self.num_envs)
        return obs, {"action_mask": (obs[:, self._mask] > 0).astype(np.int8)}

    def step(self, actions):
        raw, rew, term, trunc, outcome = self._sim.step([int(a) for a in np.asarray(actions).reshape(-1)])
        obs = _obs(raw, self.num_envs)
        infos = {"action_mask": (obs[:, self._mask] > 0).astype(np.int8), "outcome": np.array(outcome, dtype=object)}
        return obs, np.frombuffer(rew, dtype="<f4").astype(np.float32), np.array(term), np.array(trunc), infos


gym.register(id="escape_gym/Escape-v0", entry_point="escape_gym:EscapeEnv")
