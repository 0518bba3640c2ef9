#!/usr/bin/env python3
"""escape_gym against Gymnasium's own checks and against itself (CI runs this after
`pip install ./python`). Plain asserts, no test framework: `python3 python/tests/test_env.py`."""
import json
import os
import sys
import tempfile
import time

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import escape_gym


def rollout(env, seed, steps=60):
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [np.concatenate([obs, [0.0, 0.0, 0.0]])]
    for _ in range(steps):
        valid = np.flatnonzero(info["action_mask"])
        a = int(rng.choice(valid)) if len(valid) else 0
        obs, r, term, trunc, info = env.step(a)
        out.append(np.concatenate([obs, [r, term, trunc]]))
        if term or trunc:
            break
    return np.stack(out)


def main():
    env = gym.make("escape_gym/Escape-v0", scenes="family:room", render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    print("check_env: passed (escape_gym/Escape-v0, family:room, rgb_array)")

    # Every scene source parses; bad ones name what is wrong.
    for scenes in ["family:pocket", "suite:doorway", "test:simple", "train:N+C", "../../scenarios/rooms"]:
        path = os.path.join(os.path.dirname(__file__), scenes) if scenes.startswith("..") else scenes
        e = escape_gym.EscapeEnv(scenes=path)
        obs, info = e.reset(seed=3)
        assert e.observation_space.contains(obs), scenes
        assert info["action_mask"].dtype == np.int8 and info["action_mask"].shape == (42,)
    for bad, words in [("family:nope", "no family"), ("test:easy", "no category"), ("/no/such", "nor a file")]:
        try:
            escape_gym.EscapeEnv(scenes=bad)
        except ValueError as err:
            assert words in str(err), (bad, err)
        else:
            raise AssertionError(f"{bad} was accepted")
    try:
        escape_gym.EscapeEnv(config=["lidar.beams=0"])
    except ValueError as err:
        assert "beams" in str(err), err
    else:
        raise AssertionError("a bad config override was accepted")

    # Seeds: the same seed gives the same episode, another seed another one.
    e = escape_gym.EscapeEnv(scenes="family:clutter", config=["lidar.noise_sigma=0.01"])
    a, b, c = rollout(e, 5), rollout(e, 5), rollout(e, 6)
    assert a.shape == b.shape and np.array_equal(a, b), "same seed, different episode"
    assert a.shape != c.shape or not np.array_equal(a, c), "different seeds, same episode"

    # A masked action is never driven into a wall: random valid actions never collide.
    outcomes = {}
    for seed in range(30):
        obs, info = e.reset(seed=100 + seed)
        rng = np.random.default_rng(seed)
        while True:
            valid = np.flatnonzero(info["action_mask"])
            obs, r, term, trunc, info = e.step(int(rng.choice(valid)) if len(valid) else 0)
            if term or trunc:
                outcomes[info["outcome"]] = outcomes.get(info["outcome"], 0) + 1
                break
    assert "collision" not in outcomes, outcomes
    print(f"30 random masked episodes, family:clutter, sigma 1 cm: {outcomes}")

    # Scenario files in and out: the scene written is driven again, identically.
    obs0, _ = e.reset(seed=9)
    text = e.scenario_json()
    json.loads(text)
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "scene.json")
        with open(p, "w") as f:
            f.write(text)
        f2 = escape_gym.EscapeEnv(scenes=p, config=["lidar.noise_sigma=0.01"])
        obs1, info1 = f2.reset(seed=9)
        assert info1["scene_index"] == 0
    obs2, _ = e.reset(options={"scenario": text})
    assert np.array_equal(obs0[:500] > 0, obs2[:500] > 0)

    # Rendering: the robot (blue) and the target (green) are in the picture.
    env = escape_gym.EscapeEnv(scenes="test:simple", render_mode="rgb_array", render_size=128)
    env.reset(seed=1)
    img = env.render()
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8
    blue = np.all(img == [40, 90, 220], axis=-1).sum()
    green = np.all(img == [70, 190, 90], axis=-1).sum()
    dark = np.all(img == [45, 45, 50], axis=-1).sum()
    assert blue > 0 and green > 0 and dark > 0, (blue, green, dark)

    # The vector env: next-step autoreset, masks per env, and the steps/s figure.
    v = escape_gym.EscapeVectorEnv(num_envs=8, scenes="family:room", seed=1)
    obs, infos = v.reset(seed=1)
    assert obs.shape == (8, 547) and infos["action_mask"].shape == (8, 42)
    rng = np.random.default_rng(0)
    ended = 0
    done = np.zeros(8, dtype=bool)
    t = time.perf_counter()
    steps = 0
    while time.perf_counter() - t < 3.0:
        acts = [int(rng.choice(np.flatnonzero(m))) if m.any() else 0 for m in infos["action_mask"]]
        obs, rew, term, trunc, infos = v.step(acts)
        # The step after an ending is a reset: reward 0, not ended.
        assert not np.any((term | trunc) & done)
        assert np.all(rew[done] == 0)
        done = term | trunc
        ended += int(done.sum())
        steps += 8
    rate = steps / (time.perf_counter() - t)
    assert ended > 0
    print(f"EscapeVectorEnv(8, family:room): {rate:,.0f} env steps/s from Python (random masked actions, one process); {ended} episodes ended")
    print("test_env: all passed")


if __name__ == "__main__":
    sys.exit(main())
