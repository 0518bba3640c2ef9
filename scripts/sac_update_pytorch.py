#!/usr/bin/env python3
"""The PyTorch reference for `escape bench learner`: the same network and the same discrete
SAC update, written the way a PyTorch user writes it, timed the same way.

The network (policy/src/network.rs): each observation part (lidar, target, mask) through
its own two-layer MLP (ReLU, or exact GELU with --activation gelu) to a token of
width d_model, a learned token-type embedding, a pre-norm transformer encoder
(nn.TransformerEncoderLayer, norm_first, batch_first, the same nonlinearity, no dropout,
no final norm), mean pooling over the tokens, a two-layer MLP head with one
output per action. The parameter count is printed and must equal the Rust bench's.

The update (policy/src/sac.rs), per batch: the TD target from the actor and the two target
critics on s' (no gradient); both critics on s, their loss, backward, norm clip 10, Adam;
the actor on s against min(Q1, Q2) from before the critics' step, backward, clip, Adam;
the temperature's loss and its Adam step; Polyak averaging of the targets (tau 0.005).
Adam is torch's fused CPU Adam where it exists (the fastest of torch's three), the
gradient clip torch's foreach `clip_grad_norm_`, the Polyak step `torch._foreach_lerp_`.

    python3 scripts/sac_update_pytorch.py --d-model 128 --layers 2 --heads 4 --d-ff 256 \
        --hidden 128 --batch 256 --seconds 10

prints one line of JSON (`--json`) or a sentence. Needs `torch` from PyPI
(`pip install torch`); `escape bench learner --pytorch` runs it beside its own figures.
"""

import argparse
import json
import math
import sys
import time


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--d-model", type=int, default=64)
    p.add_argument("--layers", type=int, default=1)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--d-ff", type=int, default=128)
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--beams", type=int, default=500)
    p.add_argument("--target", type=int, default=5)
    p.add_argument("--actions", type=int, default=42)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--activation", choices=["relu", "gelu"], default="relu", help="policy.activation")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--threads", type=int, default=0, help="intra-op threads (default: every core)")
    p.add_argument("--compile", action="store_true", help="torch.compile the networks (inductor)")
    p.add_argument("--json", action="store_true", help="print one line of JSON")
    a = p.parse_args()

    try:
        import torch
        import torch.nn as nn
        import torch.nn.functional as F
    except ImportError as e:
        print(f"sac_update_pytorch.py: PyTorch is not installed ({e}); pip install torch", file=sys.stderr)
        return 3

    if a.threads > 0:
        torch.set_num_threads(a.threads)
    torch.manual_seed(0)

    class TokenMlp(nn.Module):
        def __init__(self, inp, hidden, out):
            super().__init__()
            self.a = nn.Linear(inp, hidden)
            self.b = nn.Linear(hidden, out)

        def forward(self, x):
            h = self.a(x)
            return self.b(F.relu(h) if a.activation == "relu" else F.gelu(h))

    class PolicyNet(nn.Module):
        def __init__(self):
            super().__init__()
            d = a.d_model
            self.lidar = TokenMlp(a.beams, a.hidden, d)
            self.target = TokenMlp(a.target, a.hidden, d)
            self.mask = TokenMlp(a.actions, a.hidden, d)
            self.token_type = nn.Parameter(torch.randn(3, d) * 0.02)
            layer = nn.TransformerEncoderLayer(
                d, a.heads, a.d_ff, dropout=0.0, activation=a.activation, batch_first=True, norm_first=True
            )
            self.encoder = nn.TransformerEncoder(layer, a.layers, enable_nested_tensor=False)
            self.head = TokenMlp(d, a.hidden, a.actions)

        def forward(self, lidar, target, mask):
            x = torch.stack([self.lidar(lidar), self.target(target), self.mask(mask)], dim=1)
            y = self.encoder(x + self.token_type)
            return self.head(y.mean(dim=1))

    actor, q1, q2 = PolicyNet(), PolicyNet(), PolicyNet()
    t1, t2 = PolicyNet(), PolicyNet()
    t1.load_state_dict(q1.state_dict())
    t2.load_state_dict(q2.state_dict())
    for t in (t1, t2):
        t.requires_grad_(False)
    params = sum(x.numel() for x in actor.parameters())
    log_alpha = torch.tensor([math.log(0.2)], requires_grad=True)

    def adam(ps):
        try:
            return torch.optim.Adam(ps, lr=3e-4, fused=True)
        except (RuntimeError, TypeError):
            return torch.optim.Adam(ps, lr=3e-4)

    critic_params = list(q1.parameters()) + list(q2.parameters())
    target_params = list(t1.parameters()) + list(t2.parameters())
    actor_opt, critic_opt, alpha_opt = adam(actor.parameters()), adam(critic_params), adam([log_alpha])
    fwd = {"actor": actor, "q1": q1, "q2": q2, "t1": t1, "t2": t2}
    if a.compile:
        fwd = {k: torch.compile(v) for k, v in fwd.items()}

    b = a.batch
    g = torch.Generator().manual_seed(1)
    obs = (torch.rand(b, a.beams, generator=g), torch.rand(b, a.target, generator=g))
    mask = (torch.rand(b, a.actions, generator=g) < 0.8).float()
    nxt = (torch.rand(b, a.beams, generator=g), torch.rand(b, a.target, generator=g))
    action = torch.randint(0, a.actions, (b,), generator=g)
    reward = torch.rand(b, generator=g)
    terminated = (torch.rand(b, generator=g) < 0.05).float()
    gamma, tau, ratio = 0.99, 0.005, 0.5
    valid = mask > 0
    h_target = valid.float().sum(1).clamp_min(1.0).log() * ratio

    def policy(logits, valid):
        logits = logits.masked_fill(~valid, -1e9)
        return F.softmax(logits, 1), F.log_softmax(logits, 1)

    def update():
        alpha = log_alpha.exp().item()
        with torch.no_grad():
            np_, nlp = policy(fwd["actor"](*nxt, mask), valid)
            tq = torch.min(fwd["t1"](*nxt, mask), fwd["t2"](*nxt, mask))
            v = (np_ * (tq - alpha * nlp)).sum(1)
            y = reward + gamma * (1.0 - terminated) * v
        qa1, qa2 = fwd["q1"](*obs, mask), fwd["q2"](*obs, mask)
        q_min = torch.min(qa1, qa2).detach()
        c_loss = 0.5 * F.mse_loss(qa1.gather(1, action[:, None])[:, 0], y) + 0.5 * F.mse_loss(
            qa2.gather(1, action[:, None])[:, 0], y
        )
        critic_opt.zero_grad(set_to_none=True)
        c_loss.backward()
        nn.utils.clip_grad_norm_(critic_params, 10.0, foreach=True)
        critic_opt.step()

        p_, lp = policy(fwd["actor"](*obs, mask), valid)
        a_loss = (p_ * (alpha * lp - q_min)).sum(1).mean()
        actor_opt.zero_grad(set_to_none=True)
        a_loss.backward()
        nn.utils.clip_grad_norm_(actor.parameters(), 10.0, foreach=True)
        actor_opt.step()

        h = -(p_.detach() * lp.detach()).sum(1)
        t_loss = log_alpha * (h - h_target).mean()
        alpha_opt.zero_grad(set_to_none=True)
        t_loss.sum().backward()
        alpha_opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(target_params, critic_params, tau)
        return c_loss.item()

    for _ in range(3 if a.compile else 1):  # warm-up (and compilation)
        update()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < a.seconds or n < 3:
        update()
        n += 1
    ups = n / (time.perf_counter() - t0)
    out = {
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "parameters": params,
        "batch": b,
        "updates_per_s": ups,
        "compile": a.compile,
    }
    if a.json:
        print(json.dumps(out))
    else:
        print(
            f"PyTorch {out['torch']} ({out['threads']} threads{', compiled' if a.compile else ''}): "
            f"{params} parameters per network, {ups:.1f} SAC updates/s at batch {b}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
