"""The CPU reference for the image update (issue 13 item 3): a PyTorch SAC with the same
networks, batch and schedule as `learner bench-update --env lane-change-v0 --env-config
observation=image`, timed the same way. Written here for this comparison; the architecture is
SAC-AE / DrQ's (Yarats et al. 2021, Kostrikov et al. 2021): four 3x3 convolutions with 32
filters, the first with stride 2, a linear layer to 50 features, layer norm, tanh. The critics
train the encoder; the actor reads its features detached; the target critics have a target
encoder (tau 0.05); every training image is randomly shifted by up to 4 pixels (DrQ).

The schedule (issue 30) is DrQ-v2's: the critic step encodes the augmented `obs` once, with
grad, and the policy step that follows on the same batch reads those features detached instead
of encoding `obs` again (`--schedule drqv2`, the default; what the learner does). `--schedule
separate` keeps the old reference, whose policy step encodes `obs` a second time.

    python scripts/bench-pixels-torch.py --size 64 --batch 256 --threads 2 --iters 50
prints one JSON line: critic_ms, actor_ms, target_ms, update_pair_ms, updates_per_s,
encoder_gflop (the encoder's multiply-adds per pair, x2, counted as `learner bench-update` counts
them; the MLPs' few per cent are left out on both sides) and encoder_gflops.
"""

import argparse
import json
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


class Encoder(nn.Module):
    def __init__(self, size, filters=32, layers=4, features=50, strided=1):
        super().__init__()
        convs, c, s = [], 3, size
        for i in range(layers):
            stride = 2 if i < strided else 1
            convs.append(nn.Conv2d(c, filters, 3, stride=stride))
            c, s = filters, (s - 3) // stride + 1
        self.convs = nn.ModuleList(convs)
        self.strided = strided
        self.fc = nn.Linear(filters * s * s, features)
        self.ln = nn.LayerNorm(features)

    def forward(self, x):
        for conv in self.convs:
            x = F.relu(conv(x))
        return torch.tanh(self.ln(self.fc(x.flatten(1))))


def mlp(inp, hidden, out):
    layers, d = [], inp
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    layers.append(nn.Linear(d, out))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    def __init__(self, features, hidden, act):
        super().__init__()
        self.trunk = mlp(features, hidden[:-1], hidden[-1])
        self.mean = nn.Linear(hidden[-1], act)
        self.log_std = nn.Linear(hidden[-1], act)

    def forward(self, f):
        h = F.relu(self.trunk(f))
        mean, log_std = self.mean(h), torch.tanh(self.log_std(h))
        log_std = -5 + 0.5 * (2 - -5) * (log_std + 1)
        std = log_std.exp()
        x = mean + std * torch.randn_like(mean)
        y = torch.tanh(x)
        logp = (-0.5 * ((x - mean) / std) ** 2 - log_std - 0.5 * torch.log(torch.tensor(2 * torch.pi))).sum(1)
        logp -= torch.log(1 - y.pow(2) + 1e-6).sum(1)
        return y, logp


def shift(x, pad=4):
    n, _, h, w = x.shape
    x = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    out = torch.empty(n, x.shape[1], h, w)
    dy = torch.randint(0, 2 * pad + 1, (n,))
    dx = torch.randint(0, 2 * pad + 1, (n,))
    for i in range(n):
        out[i] = x[i, :, dy[i] : dy[i] + h, dx[i] : dx[i] + w]
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--hidden", type=str, default="256,256")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--schedule", choices=["drqv2", "separate"], default="drqv2")
    # The first this many convolutions have stride 2 (`learner --encoder-strided`; 2 is issue 30's lighter encoder).
    ap.add_argument("--strided", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    hidden = [int(h) for h in a.hidden.split(",")]
    act, feat, b = 2, 50, a.batch
    enc, enc_t = Encoder(a.size, strided=a.strided), Encoder(a.size, strided=a.strided)
    enc_t.load_state_dict(enc.state_dict())
    q1, q2 = mlp(feat + act, hidden, 1), mlp(feat + act, hidden, 1)
    q1t, q2t = mlp(feat + act, hidden, 1), mlp(feat + act, hidden, 1)
    q1t.load_state_dict(q1.state_dict())
    q2t.load_state_dict(q2.state_dict())
    actor = Actor(feat, hidden, act)
    log_alpha = torch.zeros(1, requires_grad=True)
    q_opt = torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()) + list(enc.parameters()), lr=1e-3)
    pi_opt = torch.optim.Adam(actor.parameters(), lr=3e-4)
    a_opt = torch.optim.Adam([log_alpha], lr=1e-3)
    # Pictures as the replay holds them: bytes, made floats in [0, 1] per batch.
    obs = torch.randint(0, 256, (b, 3, a.size, a.size), dtype=torch.uint8)
    nxt = torch.randint(0, 256, (b, 3, a.size, a.size), dtype=torch.uint8)
    act_b = torch.rand(b, act) * 2 - 1
    rew, done = torch.randn(b), torch.zeros(b)

    def critic():
        o, n = shift(obs.float() / 255), shift(nxt.float() / 255)
        with torch.no_grad():
            fn = enc(n)
            na, nlogp = actor(fn)
            ft = enc_t(n)
            qt = torch.min(q1t(torch.cat([ft, na], 1)), q2t(torch.cat([ft, na], 1))).squeeze(1)
            y = rew + 0.99 * (1 - done) * (qt - log_alpha.exp() * nlogp)
        f = enc(o)
        x = torch.cat([f, act_b], 1)
        loss = F.mse_loss(q1(x).squeeze(1), y) + F.mse_loss(q2(x).squeeze(1), y)
        q_opt.zero_grad()
        loss.backward()
        q_opt.step()
        return f.detach()

    def actor_step(f=None):
        if f is None:
            with torch.no_grad():
                f = enc(shift(obs.float() / 255))
        pa, logp = actor(f)
        x = torch.cat([f, pa], 1)
        loss = (log_alpha.exp().detach() * logp - torch.min(q1(x), q2(x)).squeeze(1)).mean()
        pi_opt.zero_grad()
        loss.backward()
        pi_opt.step()
        a_loss = (-log_alpha.exp() * (logp.detach() - act)).mean()
        a_opt.zero_grad()
        a_loss.backward()
        a_opt.step()

    def targets():
        with torch.no_grad():
            for net, tgt, tau in [(q1, q1t, 0.005), (q2, q2t, 0.005), (enc, enc_t, 0.05)]:
                for p, pt in zip(net.parameters(), tgt.parameters()):
                    pt.mul_(1 - tau).add_(tau * p)

    def timed(f):
        for _ in range(3):
            f()
        t = time.perf_counter()
        for _ in range(a.iters):
            f()
        return (time.perf_counter() - t) * 1e3 / a.iters

    c = timed(critic)
    if a.schedule == "drqv2":
        f = critic()
        ac = timed(lambda: actor_step(f))
    else:
        ac = timed(actor_step)
    tg = timed(targets)
    pair = c + ac + tg
    # Encoder work per pair, counted as bench-update counts it: forward = 1 pass, backward =
    # weight gradient + input gradient (none at the first convolution).
    s, cin, conv_fwd, conv_dx = a.size, 3, 0.0, 0.0
    for i, conv in enumerate(enc.convs):
        stride = 2 if i < a.strided else 1
        o = (s - 3) // stride + 1
        macs = o * o * conv.out_channels * cin * 9
        conv_fwd += macs
        conv_dx += macs if i > 0 else 0
        s, cin = o, conv.out_channels
    fc = enc.fc.in_features * enc.fc.out_features
    fwd = conv_fwd + fc
    passes = 3 if a.schedule == "drqv2" else 4
    gflop = 2 * b * (passes * fwd + fwd + conv_dx + fc) / 1e9
    print(json.dumps({"impl": f"torch {torch.__version__}", "schedule": a.schedule, "strided": a.strided, "size": a.size, "batch": b,
                      "hidden": hidden, "threads": a.threads, "critic_ms": c, "actor_ms": ac, "target_ms": tg,
                      "update_pair_ms": pair, "updates_per_s": 1e3 / pair, "encoder_gflop": gflop,
                      "encoder_gflops": gflop / (pair / 1e3)}))


if __name__ == "__main__":
    main()
