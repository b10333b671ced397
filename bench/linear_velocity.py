"""How linear is each true velocity in an encoder's state, with and without `nfq.cross_products`?

NFQ's Q-network has to read the pole's angular velocity out of its input. The true state holds
it; a PVE state [s_p; s_v] holds the change of positions that lie on a closed curve, from
which the rate of the angle is a product of position and velocity. This fits least squares of
each true velocity on the standardised state (as NFQ standardises it: the training split's
mean and std), on the state and its cross products s_p,i s_v,j - s_p,j s_v,i (i < j), and on
the state and every product s_p,i s_v,j, and prints the normalised test MSE (the unit of the
paper's Table 1) for the trained and the untrained encoder, and for the two-frame state (the
true positions and their change since the frame before, NFQ's `two_frames` source):

    .venv/bin/python bench/linear_velocity.py datasets/cartpole-moving-hold-supersample/encode@train.seed=0
"""

import argparse
import itertools

import numpy as np
import polars as pl


NOT_POSITIONS = ("episode", "step", "reward", "action_", "qpos_", "qvel_", "p_", "v_")


def two_frames(df):
    """The table with the encoder's state replaced by the true positions and their change."""
    df = df.sort("episode", "step")
    positions = [c for c in df.columns if not c.startswith(NOT_POSITIONS) and not c.endswith("_dot")]
    change = [(pl.col(c) - pl.col(c).shift(1).over("episode")).alias(f"v_{c}") for c in positions]
    state = [pl.col(c).alias(f"p_{c}") for c in positions]
    return df.drop([c for c in df.columns if c.startswith(("p_", "v_"))]).with_columns(state + change)


def features(df, mean, std, products):
    p_cols = [c for c in df.columns if c.startswith("p_")]
    s = (df.select(p_cols + [c for c in df.columns if c.startswith("v_")]).to_numpy() - mean) / std
    p, v = s[:, : len(p_cols)], s[:, len(p_cols) :]
    cols = [s, np.ones((len(s), 1))]
    pairs = list(itertools.combinations(range(len(p_cols)), 2))
    if products == "cross":
        cols.append(np.stack([p[:, i] * v[:, j] - p[:, j] * v[:, i] for i, j in pairs], 1))
    if products == "all":
        cols.append(np.stack([p[:, i] * v[:, j] for i in range(len(p_cols)) for j in range(len(p_cols))], 1))
    return np.concatenate(cols, 1)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("encoded", help="an encode stage's output folder")
    args = ap.parse_args()
    print("| state source | target | state | state and cross products | state and all products s_p,i s_v,j |")
    print("| --- | --- | --- | --- | --- |")
    for source, table in [("trained", "trained"), ("random", "random"), ("two true frames", "trained")]:
        train, test = (pl.read_parquet(f"{args.encoded}/{table}_{split}.parquet") for split in ["train", "test"])
        if source == "two true frames":
            train, test = two_frames(train), two_frames(test)
        # A velocity state needs two frames: the first step of an episode has none.
        train, test = train.drop_nulls(), test.drop_nulls()
        state = [c for c in train.columns if c.startswith(("p_", "v_"))]
        mean, std = train.select(state).to_numpy().mean(0), train.select(state).to_numpy().std(0)
        targets = [c for c in train.columns if c.endswith("_dot")]
        for target in targets:
            y, y_test = train[target].to_numpy(), test[target].to_numpy()
            row = []
            for products in [None, "cross", "all"]:
                w = np.linalg.lstsq(features(train, mean, std, products), y, rcond=None)[0]
                mse = ((features(test, mean, std, products) @ w - y_test) ** 2).mean() / y_test.var()
                row.append(f"{mse:.4f}")
            print(f"| {source} | {target} | " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
