#!/usr/bin/env python3
"""PPO from Python on escape_gym, in NumPy alone (CleanRL's single-file layout; no torch):
trains on a family's training pool, then evaluates the trained policy and a uniformly
random masked policy on the same family's suite scenes (seeds the training pool never
uses), and prints success, SPL and the stuck rate of both.

    python3 python/examples/ppo_numpy.py --family room --seconds 240
    python3 python/examples/ppo_numpy.py --check   # CI: exit 1 unless it beats random

The agent's own features (a choice of this example, not of the environment): the lidar
min-pooled into 36 sectors, the target's 5 numbers, the 42 mask fractions. Actor and critic
are two tanh MLPs (64, 64); invalid actions get probability 0 (masked softmax).
"""
import argparse
import json
import sys
import time

import numpy as np

import escape_gym

SECTORS = 36


def features(obs, beams=500):
    obs = np.atleast_2d(obs)
    lidar = obs[:, :beams].reshape(len(obs), SECTORS, -1) if beams % SECTORS == 0 else None
    if lidar is None:
        idx = np.array_split(np.arange(beams), SECTORS)
        lidar = np.stack([obs[:, i].min(axis=1) for i in idx], axis=1)
    else:
        lidar = lidar.min(axis=2)
    target = obs[:, beams:beams + 5].copy()
    target[:, 0] = np.minimum(target[:, 0], 3.0)
    return np.concatenate([lidar, target, obs[:, beams + 5:]], axis=1).astype(np.float64)


class Mlp:
    """x -> tanh(W1) -> tanh(W2) -> W3, with its backward pass and Adam."""

    def __init__(self, sizes, rng, out_scale):
        self.p = []
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            scale = out_scale if i == len(sizes) - 2 else np.sqrt(2.0)
            w = rng.standard_normal((a, b)) / np.sqrt(a) * scale / np.sqrt(2.0)
            self.p += [w, np.zeros(b)]
        self.m = [np.zeros_like(x) for x in self.p]
        self.v = [np.zeros_like(x) for x in self.p]
        self.t = 0

    def forward(self, x):
        self.acts = [x]
        h = x
        n = len(self.p) // 2
        for i in range(n):
            h = h @ self.p[2 * i] + self.p[2 * i + 1]
            if i < n - 1:
                h = np.tanh(h)
            self.acts.append(h)
        return h

    def backward(self, dout):
        grads = [None] * len(self.p)
        n = len(self.p) // 2
        d = dout
        for i in reversed(range(n)):
            x = self.acts[i]
            grads[2 * i] = x.T @ d
            grads[2 * i + 1] = d.sum(axis=0)
            if i > 0:
                d = (d @ self.p[2 * i].T) * (1.0 - self.acts[i] ** 2)
        return grads

    def adam(self, grads, lr, clip=0.5):
        norm = np.sqrt(sum((g ** 2).sum() for g in grads))
        k = min(1.0, clip / (norm + 1e-8))
        self.t += 1
        for i, g in enumerate(grads):
            g = g * k
            self.m[i] = 0.9 * self.m[i] + 0.1 * g
            self.v[i] = 0.999 * self.v[i] + 0.001 * g * g
            mh = self.m[i] / (1 - 0.9 ** self.t)
            vh = self.v[i] / (1 - 0.999 ** self.t)
            self.p[i] -= lr * mh / (np.sqrt(vh) + 1e-5)


def masked_softmax(logits, mask):
    z = np.where(mask > 0, logits, -1e9)
    z = z - z.max(axis=1, keepdims=True)
    e = np.exp(z) * (mask > 0)
    s = e.sum(axis=1, keepdims=True)
    # Every action masked: uniform (the environment ends the episode as stuck).
    return np.where(s > 0, e / np.maximum(s, 1e-30), 1.0 / logits.shape[1])


def train(args):
    rng = np.random.default_rng(args.seed)
    envs = escape_gym.EscapeVectorEnv(num_envs=args.envs, scenes=f"family:{args.family}", seed=args.seed)
    obs, info = envs.reset(seed=args.seed)
    nf = features(obs).shape[1]
    actor = Mlp([nf, 64, 64, 42], rng, 0.01)
    critic = Mlp([nf, 64, 64, 1], rng, 1.0)
    T, N = args.rollout, args.envs
    t0 = time.time()
    steps, it = 0, 0
    ended, successes = 0, 0
    prev_done = np.zeros(N)
    # A step budget makes a run repeat exactly (same seed, same steps, same numbers); a wall
    # time budget depends on the machine.
    while (steps < args.steps) if args.steps else (time.time() - t0 < args.seconds):
        it += 1
        buf_f, buf_m, buf_a, buf_lp, buf_v, buf_r, buf_d = [], [], [], [], [], [], []
        for _ in range(T):
            f = features(obs)
            mask = info["action_mask"].astype(np.float64)
            p = masked_softmax(actor.forward(f), mask)
            v = critic.forward(f)[:, 0]
            a = np.array([rng.choice(42, p=row) for row in p])
            obs, rew, term, trunc, info = envs.step(a)
            buf_f.append(f), buf_m.append(mask), buf_a.append(a)
            buf_lp.append(np.log(p[np.arange(N), a] + 1e-12)), buf_v.append(v)
            # Next-step autoreset: a truncated episode is cut, not ended; approximated as an
            # end here (this example does not bootstrap through truncation).
            buf_r.append(rew.astype(np.float64)), buf_d.append((term | trunc).astype(np.float64))
            for o in info["outcome"]:
                if o is not None:
                    ended += 1
                    successes += o == "success"
            steps += N
        last_v = critic.forward(features(obs))[:, 0]
        adv = np.zeros((T, N))
        gae = np.zeros(N)
        for t in reversed(range(T)):
            nv = last_v if t == T - 1 else buf_v[t + 1]
            # After an ending the next entry is the reset step (reward 0): it must not leak.
            nonterm = 1.0 - buf_d[t]
            delta = buf_r[t] + args.gamma * nv * nonterm - buf_v[t]
            gae = delta + args.gamma * args.lam * nonterm * gae
            adv[t] = gae
        # The reset steps (the step after each ending) carry no experience: drop them.
        valid = np.concatenate([1.0 - prev_done] + [1.0 - d for d in buf_d[:-1]]).astype(bool)
        prev_done = buf_d[-1]
        ret = (adv + np.array(buf_v)).reshape(-1)[valid]
        F = np.concatenate(buf_f)[valid]
        M = np.concatenate(buf_m)[valid]
        A = np.concatenate(buf_a)[valid]
        LP = np.concatenate(buf_lp)[valid]
        ADV = adv.reshape(-1)[valid]
        n = len(F)
        for _ in range(args.epochs):
            order = rng.permutation(n)
            for s in range(0, n, args.minibatch):
                idx = order[s:s + args.minibatch]
                b = len(idx)
                adv_b = ADV[idx]
                adv_b = (adv_b - adv_b.mean()) / (adv_b.std() + 1e-8)
                p = masked_softmax(actor.forward(F[idx]), M[idx])
                lp = np.log(p[np.arange(b), A[idx]] + 1e-12)
                ratio = np.exp(lp - LP[idx])
                unclipped = ratio * adv_b
                clipped = np.clip(ratio, 1 - args.clip, 1 + args.clip) * adv_b
                active = (unclipped <= clipped).astype(np.float64)
                dlp = -(active * ratio * adv_b) / b
                onehot = np.zeros_like(p)
                onehot[np.arange(b), A[idx]] = 1.0
                dlogits = dlp[:, None] * (onehot - p)
                logp = np.log(np.where(p > 0, p, 1.0))
                ent = -(p * logp).sum(axis=1, keepdims=True)
                dlogits += args.ent * p * (logp + ent) / b
                actor.adam(actor.backward(dlogits), args.lr)
                v = critic.forward(F[idx])[:, 0]
                critic.adam(critic.backward(((v - ret[idx]) / b)[:, None]), args.lr)
        if it % 5 == 0:
            rate = successes / max(ended, 1)
            print(f"  {time.time() - t0:5.0f} s  {steps:>8,} steps  episodes {ended:>5}  success {rate:.2f}", flush=True)
            ended = successes = 0
    return actor, steps


def evaluate(policy, scenes, episodes, seed):
    """Success, SPL (route_length of the scene / max(driven, route)) and stuck rate."""
    env = escape_gym.EscapeEnv(scenes=scenes)
    rng = np.random.default_rng(seed)
    succ = spl = stuck = 0.0
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep, options={"scene_index": ep % env._sim.scene_count})
        route = json.loads(env.scenario_json())["measures"].get("route_length")
        driven, prev = 0.0, np.array(env.poses()[0][:2])
        while True:
            a = policy(obs, info["action_mask"], rng)
            obs, r, term, trunc, info = env.step(a)
            cur = np.array(env.poses()[0][:2])
            driven += float(np.linalg.norm(cur - prev))
            prev = cur
            if term or trunc:
                break
        if info["outcome"] == "success":
            succ += 1
            if route:
                spl += route / max(driven, route)
        stuck += info["outcome"] == "stuck"
    return succ / episodes, spl / episodes, stuck / episodes


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--family", default="room", help="training family; evaluated on suite:FAMILY")
    ap.add_argument("--seconds", type=float, default=240.0, help="training wall time")
    ap.add_argument("--steps", type=int, default=0, help="training env steps instead of --seconds (repeatable runs)")
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--rollout", type=int, default=64)
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--minibatch", type=int, default=256)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--gamma", type=float, default=0.99)
    ap.add_argument("--lam", type=float, default=0.95)
    ap.add_argument("--clip", type=float, default=0.2)
    ap.add_argument("--ent", type=float, default=0.01)
    ap.add_argument("--episodes", type=int, default=100, help="evaluation episodes per policy")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--check", action="store_true", help="exit 1 unless the trained policy's success beats random's")
    args = ap.parse_args()

    budget = f"{args.steps:,} steps" if args.steps else f"{args.seconds:.0f} s"
    print(f"PPO (NumPy) on family:{args.family}, {args.envs} envs, {budget}")
    actor, steps = train(args)

    def trained(obs, mask, rng):
        p = masked_softmax(actor.forward(features(obs)), mask[None, :].astype(np.float64))[0]
        return int(rng.choice(42, p=p))

    def random(obs, mask, rng):
        valid = np.flatnonzero(mask)
        return int(rng.choice(valid)) if len(valid) else 0

    scenes = f"suite:{args.family}"
    rows = [("PPO (NumPy), sampled", evaluate(trained, scenes, args.episodes, 10_000)),
            ("uniform random, masked", evaluate(random, scenes, args.episodes, 10_000))]
    print(f"\n{scenes}, {args.episodes} episodes each, ideal lidar, the simulator's base; after {steps:,} training steps")
    print("| policy | success | SPL | stuck |\n|---|---|---|---|")
    for name, (s, spl, st) in rows:
        print(f"| {name} | {s:.2f} | {spl:.3f} | {st:.2f} |")
    if args.check and not rows[0][1][0] > rows[1][1][0]:
        print("check: the trained policy does not beat random", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
