"""How well can any probe recover velocities from the positions of two consecutive frames?

Fits least-squares polynomials (degree 1-3) of the true positions at t and t-1 (differences,
cos/sin of angles) to the true velocities on an encode stage's training table and reports
the normalised test MSE, the unit of the paper's Table 1. A velocity state built from two
frames cannot beat this floor by much: what happened within the last control step (the
random action's push) is not in the positions.

    python bench/velocity_floor.py datasets/cartpole-moving/encode
"""

import itertools
import sys

import numpy as np
import polars as pl

ANGLES = {"pendulum": [0], "cartpole": [1], "ball_in_cup": []}


def table(path):
    d = pl.read_parquet(path).sort(["episode", "step"])
    qpos = sorted(c for c in d.columns if c.startswith("qpos_"))
    qvel = sorted(c for c in d.columns if c.startswith("qvel_"))
    return d, qpos, qvel


def features(d, qpos, angles, degree):
    ep = d["episode"].to_numpy()
    ok = np.r_[False, ep[1:] == ep[:-1]]
    cols = []
    for i, c in enumerate(qpos):
        q = d[c].to_numpy()
        diff = np.r_[0.0, np.diff(q)]
        if i in angles:
            diff = np.r_[0.0, np.angle(np.exp(1j * np.diff(q)))]
            cols += [np.cos(q), np.sin(q)]
        else:
            cols.append(q)
        cols.append(diff / 0.05)  # per second, at the tasks' 0.05 s control step
    cols = [c[ok] for c in cols]
    out = [np.ones(ok.sum())]
    for k in range(1, degree + 1):
        for comb in itertools.combinations_with_replacement(range(len(cols)), k):
            out.append(np.prod([cols[i] for i in comb], axis=0))
    return np.stack(out, 1), ok


def main(encode_dir):
    train, qpos, qvel = table(f"{encode_dir}/trained_train.parquet")
    test, _, _ = table(f"{encode_dir}/trained_test.parquet")
    task = "cartpole" if len(qpos) == 2 else "pendulum" if len(qpos) == 1 else "ball_in_cup"
    print(f"{encode_dir} ({task}): normalised test MSE of velocities from true positions at t and t-1")
    for degree in (1, 2, 3):
        ftr, oktr = features(train, qpos, ANGLES[task], degree)
        fte, okte = features(test, qpos, ANGLES[task], degree)
        row = []
        for c in qvel:
            ytr, yte = train[c].to_numpy()[oktr], test[c].to_numpy()[okte]
            coef, *_ = np.linalg.lstsq(ftr, ytr, rcond=None)
            row.append(f"{c} {((yte - fte @ coef) ** 2).mean() / ytr.var():.4f}")
        print(f"  degree {degree}: " + ", ".join(row))


if __name__ == "__main__":
    main(sys.argv[1])
