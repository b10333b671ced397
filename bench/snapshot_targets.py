"""Which true positions the position states hold at each training snapshot.

A training run's snapshots.parquet encodes the same frames of its held-out episodes every
`snapshot_every` steps (`snapshot_frames` of them, 200 by default: 10 episodes). For each
snapshot this fits the true positions (cart-pole: x, cos theta, sin theta; pendulum: cos
theta, sin theta) linearly from the position states p, two-fold by episode, and prints the
normalised held-out MSE: 0 means a linear readout, about 1 or more means the states do not
hold the target linearly (they may still hold it nonlinearly, as a probe would show). Read beside the
training log (the phase and alpha columns), it shows when a target is learned, or that it
never is, well before a probe runs. The frames are few, so read it for what is learned, not
for its digits.

    python bench/snapshot_targets.py datasets/cartpole-static-hold/collect_train datasets/cartpole-static-hold/train/snapshots.parquet [--every 500]
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import polars as pl

sys.path.insert(0, str(Path(__file__).parent))
from velocity_floor import ANGLES, dataset_table  # noqa: E402


def targets(truth, qpos, task):
    """The position targets as Table 1 names them: angles through their cos and sin."""
    names = {"cartpole": ["x", "theta"], "pendulum": ["theta"]}.get(task, qpos)
    out = []
    for i, (c, name) in enumerate(zip(qpos, names)):
        if i in ANGLES.get(task, []):
            out += [(f"cos {name}", pl.col(c).cos()), (f"sin {name}", pl.col(c).sin())]
        else:
            out.append((name, pl.col(c)))
    return truth.with_columns(e.alias(n) for n, e in out), [n for n, _ in out]


def held_out_mse(x, y, first_half):
    """Mean over the two folds of the held-out MSE of a ridge-regularised linear fit, over var(y)."""
    x = np.c_[np.ones(len(x)), x]
    errors = []
    for fit in (first_half, ~first_half):
        a = x[fit]
        w = np.linalg.solve(a.T @ a + 1e-2 * np.eye(a.shape[1]), a.T @ y[fit])
        errors.append(((x[~fit] @ w - y[~fit]) ** 2).mean())
    return np.mean(errors) / y.var()


def main(collect, snapshots, every):
    collected = json.loads((Path(collect) / "dataset.json").read_text())["collect"]
    truth, qpos, _ = dataset_table(collect)
    truth, names = targets(truth, qpos, collected["task"])
    for path in snapshots:
        try:
            s = pl.read_parquet(path)
        except Exception as e:  # noqa: BLE001 - any unreadable file gets the same message
            sys.exit(f"{path}: not readable as Parquet ({e})")
        p = sorted(c for c in s.columns if c.startswith("p_") and c[2:].isdigit())
        if not p or not {"train_step", "alpha", "episode", "step"} <= set(s.columns):
            sys.exit(f"{path}: expected a training's snapshots.parquet (train_step, alpha, episode, step, p_*)")
        # The snapshots must be of this collect: the training's config records what it read.
        config = Path(path).parent / "config.json"
        if config.exists():
            trained_on = json.loads(config.read_text()).get("data_collect")
            if trained_on is not None and trained_on != collected:
                sys.exit(f"{path}: trained on another collect ({config}: data_collect {trained_on}, {collect}: {collected})")
        joined = s.join(truth, on=["episode", "step"], how="inner").sort("train_step", maintain_order=True)
        if joined.height != s.height:
            sys.exit(f"{path}: {s.height - joined.height} of {s.height} snapshot frames are not in {collect}")
        print(f"{path}: held-out MSE of a linear fit from {len(p)} position states, per snapshot")
        print("  step   alpha  " + "  ".join(f"{n:>10}" for n in names))
        last = joined["train_step"].max()
        for (step,), g in joined.group_by("train_step", maintain_order=True):
            if step % every and step != last:
                continue
            ep = g["episode"].to_numpy()
            episodes = np.unique(ep)
            if len(episodes) < 2:
                sys.exit(f"{path}: snapshot {step} has frames of {len(episodes)} episode; two folds need two")
            first_half = np.isin(ep, episodes[::2])
            x = g.select(p).to_numpy().astype(np.float64)
            x = (x - x.mean(0)) / (x.std(0) + 1e-12)
            row = [held_out_mse(x, g[n].to_numpy(), first_half) for n in names]
            print(f"  {step:5d}  {g['alpha'][0]:5.2f}  " + "  ".join(f"{v:10.4f}" for v in row))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("collect", help="the collected dataset the run trained on (its true states)")
    parser.add_argument("snapshots", nargs="+", help="one or more snapshots.parquet of trainings on it")
    parser.add_argument("--every", type=int, default=500, help="print every this many steps (and the last)")
    args = parser.parse_args()
    if args.every < 1:
        parser.error("--every: expected a positive number of steps")
    main(args.collect, args.snapshots, args.every)
