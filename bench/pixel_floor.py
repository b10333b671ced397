"""How well do a collect's pixels hold the true state, read with labels? A supervised reference.

Trains the PVE's own encoder architecture (three 5x5 stride-2 convolutions of 16, 32, 64
channels, then 128, 128 and `--state-dim` units) on each frame, makes the velocity state as the
PVE does (alpha times the change of the position state from the frame before), and regresses
every Table 1 target from [s_p(t); s_v(t)] with the probe's 3 x 256 ReLU head, all trained end
to end with Adam on the true targets of the training split. Prints the normalised test MSE per
target after each epoch (the unit of Table 1: MSE over the training split's variance).

What it measures: how much of a target two frames of these pixels give a network of the
encoder's size that is told the answer. The unsupervised PVE is not told, so a figure here
that is far above the two-true-frames floor (`probe.two_frames`) is a limit of the frames
(their size, their rendering) rather than of the priors. One run, one seed: a reference, not a
bound.

    pip install torch mcap mcap-protobuf-support polars
    python bench/pixel_floor.py datasets/cartpole-static-hold/collect_train datasets/cartpole-static-hold/collect_test
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import polars as pl
import torch
import torch.nn as nn

sys.path.insert(0, str(Path(__file__).parent))
from torch_train_step import encoder  # noqa: E402  (the PVE encoder in PyTorch, one definition)
from velocity_floor import ANGLES  # noqa: E402  (the tasks' angle positions, one table)


def read_collect(root):
    """Frames (episodes x steps x H x W x 3), true targets and their names, and the task."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    root = Path(root)
    try:
        info = json.loads((root / "dataset.json").read_text())["collect"]
    except (OSError, KeyError, ValueError) as e:
        sys.exit(f"{root}/dataset.json: not a collected dataset ({e})")
    task = info["task"]
    frames = {}
    for name in pl.read_parquet(root / "manifest.parquet")["file"].unique().sort():
        by_time = {}
        with open(root / name, "rb") as f:
            for schema, _, msg, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                if schema.name == "pve.State":
                    by_time.setdefault(msg.log_time, {})["state"] = (m.episode, m.step, list(m.qpos), list(m.qvel))
                elif schema.name == "foxglove.RawImage":
                    image = np.frombuffer(m.data, np.uint8).reshape(m.height, m.width, 3)
                    by_time.setdefault(msg.log_time, {})["image"] = image
        for t, v in by_time.items():
            if set(v) != {"state", "image"}:
                sys.exit(f"{root / name}: log time {t} has a {' but no '.join(v) or 'nothing'} (expected a frame and a pve.State)")
            e, s, q, qv = v["state"]
            frames[(e, s)] = (v["image"], q, qv)
    keys = sorted(frames)
    episodes = sorted({e for e, _ in keys})
    steps = len(keys) // len(episodes)
    if len(keys) != len(episodes) * steps or steps < 2:
        sys.exit(f"{root}: {len(keys)} frames over {len(episodes)} episodes: expected equal episodes of 2 or more steps")
    names, columns = [], []
    qpos = np.array([frames[k][1] for k in keys])
    qvel = np.array([frames[k][2] for k in keys])
    for i in range(qpos.shape[1]):
        if i in ANGLES[task]:
            names += [f"cos qpos_{i}", f"sin qpos_{i}"]
            columns += [np.cos(qpos[:, i]), np.sin(qpos[:, i])]
        else:
            names.append(f"qpos_{i}")
            columns.append(qpos[:, i])
    names += [f"qvel_{i}" for i in range(qvel.shape[1])]
    columns += list(qvel.T)
    images = torch.from_numpy(np.stack([frames[k][0] for k in keys]))
    targets = torch.from_numpy(np.stack(columns, 1)).float()
    n = len(episodes)
    return images.reshape(n, steps, *images.shape[1:]), targets.reshape(n, steps, -1), names, info


class Reader(nn.Module):
    """The PVE encoder on each frame, the PVE velocity, the probe's head."""

    def __init__(self, side, state_dim, outputs, alpha):
        super().__init__()
        self.alpha = alpha
        self.encoder = encoder(side, state_dim)
        self.head = nn.Sequential(
            nn.Linear(2 * state_dim, 256), nn.ReLU(),
            nn.Linear(256, 256), nn.ReLU(),
            nn.Linear(256, 256), nn.ReLU(),
            nn.Linear(256, outputs),
        )

    def forward(self, frames):
        """frames: episodes x steps x H x W x 3 (uint8) -> predictions for steps 1.. of each."""
        b, s = frames.shape[:2]
        x = frames.reshape(b * s, *frames.shape[2:]).permute(0, 3, 1, 2).float() / 255.0
        p = self.encoder(x).reshape(b, s, -1)
        return self.head(torch.cat([p[:, 1:], self.alpha * (p[:, 1:] - p[:, :-1])], -1))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("train", help="a collected training split")
    ap.add_argument("test", help="a collected test split of the same task, camera and frame size")
    ap.add_argument("--epochs", type=int, default=15)
    ap.add_argument("--state-dim", type=int, default=5)
    ap.add_argument("--alpha", type=float, default=10.0)
    ap.add_argument("--batch-episodes", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    xtr, ytr, names, info = read_collect(args.train)
    xte, yte, _, info_te = read_collect(args.test)
    for key in ("task", "camera", "size", "supersample"):
        if info.get(key) != info_te.get(key):
            sys.exit(f"{args.train} and {args.test} differ in '{key}' ({info.get(key)} against {info_te.get(key)})")
    side = xtr.shape[2]
    flat = ytr[:, 1:].reshape(-1, ytr.shape[-1])
    mean, std = flat.mean(0), flat.std(0)
    model = Reader(side, args.state_dim, len(names), args.alpha)
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    print(f"{args.train} -> {args.test}: {info['task']} {info['camera']} {side} px, supersample "
          f"{info.get('supersample', 1)}, action hold {info.get('action_hold', 1)}; {xtr.shape[0]} training episodes")
    for epoch in range(args.epochs):
        start = time.time()
        if epoch == int(args.epochs * 0.7):  # a lower step for the last 30% of the epochs
            for g in opt.param_groups:
                g["lr"] = 3e-4
        model.train()
        order = torch.randperm(xtr.shape[0])
        for i in range(0, len(order), args.batch_episodes):
            idx = order[i:i + args.batch_episodes]
            loss = ((model(xtr[idx]) - (ytr[idx, 1:] - mean) / std) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        model.eval()
        with torch.no_grad():
            err = torch.cat([
                ((model(xte[i:i + 20]) - (yte[i:i + 20, 1:] - mean) / std) ** 2).reshape(-1, len(names))
                for i in range(0, xte.shape[0], 20)
            ]).mean(0)
        cells = ", ".join(f"{n} {e:.5f}" for n, e in zip(names, err.tolist()))
        print(f"epoch {epoch + 1}: {cells} ({time.time() - start:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
