"""The PVE train step in PyTorch, for comparison with `pve bench train` on the same machine.

Same network (conv 5x5/2 16-32-64 with padding 2, fc 128-128-5, ReLU), same batch (32
sequences x 10 frames), same losses (the six robotic priors at alpha = 10), Adam, f32, CPU.
Prints the median step time, images/s and GFLOP/s (same FLOP count as pve's bench).

    pip install torch      # PyPI's wheel; runs on the CPU here
    python bench/torch_train_step.py --size 64 --steps 10 [--channels-last] [--threads 2]
"""
import argparse
import statistics
import time

import torch
import torch.nn as nn


def encoder(size: int, k: int = 5) -> nn.Module:
    side = size
    for _ in range(3):
        side = (side + 4 - 5) // 2 + 1
    return nn.Sequential(
        nn.Conv2d(3, 16, 5, 2, 2), nn.ReLU(),
        nn.Conv2d(16, 32, 5, 2, 2), nn.ReLU(),
        nn.Conv2d(32, 64, 5, 2, 2), nn.ReLU(),
        nn.Flatten(),
        nn.Linear(64 * side * side, 128), nn.ReLU(),
        nn.Linear(128, 128), nn.ReLU(),
        nn.Linear(128, k),
    )


def priors(sp, actions, alpha):
    b, t, _ = sp.shape
    d = torch.cdist(sp.transpose(0, 1), sp.transpose(0, 1))  # T x B x B
    off = 1.0 - torch.eye(b)
    variation = (torch.exp(-d) * off).sum() / (t * b * (b - 1))
    dp = sp[:, 1:] - sp[:, :-1]
    slowness = dp.pow(2).sum(-1).mean()
    sv = alpha * dp
    sa = sv[:, 1:] - sv[:, :-1]
    inertia = sa.pow(2).sum(-1).mean()
    inertia_abs = sa.norm(dim=-1).mean()
    n = sv.norm(dim=-1)
    conservation = (n[:, 1:] - n[:, :-1]).pow(2).mean()
    a = actions[:, 1:-1].reshape(-1, actions.shape[-1])
    s = sa[..., : actions.shape[-1]].reshape(-1, actions.shape[-1])
    cov = ((a - a.mean(0)) * (s - s.mean(0))).mean(0)
    control = torch.exp(-cov).sum()
    return variation + slowness + 0.1 * inertia + 0.1 * inertia_abs + 0.2 * conservation + 0.0 * control


def forward_flops(size: int) -> float:
    flops, side, cin = 0.0, size, 3
    for c in (16, 32, 64):
        side = (side + 4 - 5) // 2 + 1
        flops += 2.0 * side * side * c * cin * 25
        cin = c
    fin = cin * side * side
    for h in (128, 128, 5):
        flops += 2.0 * fin * h
        fin = h
    return flops


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--channels-last", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    b, t = 32, 10
    net = encoder(args.size)
    fmt = torch.channels_last if args.channels_last else torch.contiguous_format
    net = net.to(memory_format=fmt)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    images = torch.rand(b * t, 3, args.size, args.size).to(memory_format=fmt)
    actions = torch.rand(b, t, 1) * 2 - 1
    times = []
    for i in range(args.steps + 1):
        start = time.perf_counter()
        sp = net(images).reshape(b, t, -1) + 1e-3 * torch.randn(b, t, 5)
        loss = priors(sp, actions, 10.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i > 0:
            times.append(time.perf_counter() - start)
    med, best = statistics.median(times), min(times)
    n = b * t
    print(f"torch {torch.__version__} train step {args.size}x{args.size}, batch {b}x{t} = {n} images, "
          f"{'channels_last' if args.channels_last else 'NCHW'}, {args.threads} threads: "
          f"median {med * 1e3:.1f} ms/step, {n / med:.0f} images/s, {3 * forward_flops(args.size) * n / med / 1e9:.1f} GFLOP/s; "
          f"best {n / best:.0f} images/s")


if __name__ == "__main__":
    main()
