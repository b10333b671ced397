"""NFQ's Q-network fit in PyTorch, for comparison with `pve bench nfq` on the same machine.

The same fit: the 2 x 250 sigmoid network (10 inputs, 3 outputs), full-batch Rprop (step
sizes from 0.01, factors 0.5 / 1.2, bounds 1e-6 / 1) for `--epochs` epochs on the squared
error of the taken action's output, over `--transitions` synthetic transitions made as
`pve bench nfq` makes them. Prints the median over `--rounds` fits of transition-passes/s
(transitions x epochs / seconds).

    pip install torch
    python bench/torch_nfq_fit.py --transitions 3000 [--epochs 30] [--threads 2]
"""
import argparse
import statistics
import time

import torch
import torch.nn as nn


def data(n: int, d: int = 10, actions: int = 3):
    i = torch.arange(n).unsqueeze(1)
    j = torch.arange(d).unsqueeze(0)
    x = ((i * 7 + j * 3) % 17).float() / 17.0
    a = torch.arange(n) % actions
    y = -((torch.arange(n) % 50).float()) / 100.0
    return x, a, y


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--transitions", type=int, default=3000)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    x, a, y = data(args.transitions)
    rates = []
    for _ in range(args.rounds + 1):  # the first fit warms up
        q = nn.Sequential(nn.Linear(10, 250), nn.Sigmoid(), nn.Linear(250, 250), nn.Sigmoid(), nn.Linear(250, 3))
        opt = torch.optim.Rprop(q.parameters(), lr=0.01, etas=(0.5, 1.2), step_sizes=(1e-6, 1.0))
        t = time.perf_counter()
        for _ in range(args.epochs):
            opt.zero_grad(set_to_none=True)
            pred = q(x).gather(1, a.unsqueeze(1)).squeeze(1)
            loss = ((pred - y) ** 2).sum() / args.transitions
            loss.backward()
            opt.step()
        rates.append(args.transitions * args.epochs / (time.perf_counter() - t))
    print(
        f"torch nfq fit, {args.transitions} transitions x {args.epochs} epochs, {args.threads} threads: "
        f"median {statistics.median(rates[1:]):.0f} transition-passes/s (loss {loss.item():.4f})"
    )


if __name__ == "__main__":
    main()
