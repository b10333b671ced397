"""How well can any probe recover velocities from the positions of two consecutive frames?

Fits least-squares polynomials (degree 1-3) of the true positions at t and t-1 (differences,
cos/sin of angles) to the true velocities on an encode stage's training table and reports
the normalised test MSE, the unit of the paper's Table 1. A velocity state built from two
frames cannot beat this floor by much: what happened within the last control step (the
random action's push) is not in the positions. `probe.two_frames = true` measures the same
floor with the probe's own regressor (README, "The velocity floors").

With --position-mse the positions are first blurred by independent Gaussian noise per frame
as large as a probe's position errors (normalised MSE, one per qpos, as Table 1 reports
them; for an angle the mean of its cos and sin errors), so the floor is that of an encoder
whose positions are as accurate as the probe measured:

    python bench/velocity_floor.py datasets/cartpole-moving/encode
    python bench/velocity_floor.py datasets/cartpole-static/encode --position-mse 0.00088,0.0013

With --splits the true states come straight from two collected datasets (training and test
split), so a collect setting's floor is measured before any encoder is trained; --inside X
keeps only transitions whose first position (the cart-pole's cart) stays within +-X at t and
t-1, which separates the rail's ends (the cart's stops at +-1.8) from the rest:

    python bench/velocity_floor.py --splits datasets/cartpole-moving-hold/collect_train datasets/cartpole-moving-hold/collect_test --inside 1.75

With --states the same least-squares fit reads the trained encoder's states [s_p; s_v] at t
instead of true positions: a polynomial probe, to set beside the floor (with --inside too).
"""

import argparse
import itertools
import sys

import numpy as np
import polars as pl

ANGLES = {"pendulum": [0], "cartpole": [1], "ball_in_cup": []}


def columns(d):
    qpos = sorted(c for c in d.columns if c.startswith("qpos_"))
    qvel = sorted(c for c in d.columns if c.startswith("qvel_"))
    return d, qpos, qvel


def table(path):
    return columns(pl.read_parquet(path).sort(["episode", "step"]))


def dataset_table(root):
    """A collected dataset's true states (the pve.State messages of its MCAP files)."""
    from pathlib import Path

    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    root = Path(root)
    rows = []
    for name in pl.read_parquet(root / "manifest.parquet")["file"].unique().sort():
        with open(root / name, "rb") as f:
            for schema, _, _, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                if schema.name == "pve.State":
                    rows.append((m.episode, m.step, list(m.qpos), list(m.qvel)))
    if not rows:
        sys.exit(f"{root}: no pve.State messages (is it a collected dataset?)")
    nq, nv = len(rows[0][2]), len(rows[0][3])
    d = pl.DataFrame(
        {
            "episode": [r[0] for r in rows],
            "step": [r[1] for r in rows],
            **{f"qpos_{i}": [r[2][i] for r in rows] for i in range(nq)},
            **{f"qvel_{i}": [r[3][i] for r in rows] for i in range(nv)},
        }
    )
    return columns(d.sort(["episode", "step"]))


def blur(d, qpos, angles, mse, seed):
    """The positions with noise of the given normalised MSE (angles: through cos and sin)."""
    rng = np.random.default_rng(seed)
    out = {}
    for i, (c, m) in enumerate(zip(qpos, mse)):
        q = d[c].to_numpy()
        if i in angles:
            # An angle error e (variance v) moves cos by -sin(q) e and sin by cos(q) e: their
            # normalised MSEs are v E[sin^2] / var(cos) and v E[cos^2] / var(sin), whose mean is m.
            v = 2 * m / ((np.sin(q) ** 2).mean() / np.cos(q).var() + (np.cos(q) ** 2).mean() / np.sin(q).var())
        else:
            v = m * q.var()
        out[c] = q + rng.normal(0.0, np.sqrt(v), len(q))
    return out


def state_features(d, ref, degree):
    """Polynomial features of an encoder's states [s_p; s_v] at t (standardised on `ref`)."""
    ep = d["episode"].to_numpy()
    ok = np.r_[False, ep[1:] == ep[:-1]]
    names = sorted(c for c in d.columns if c[:2] in ("p_", "v_") and c[2:].isdigit())
    if not names:
        sys.exit("--states: the table has no p_* / v_* columns (an encode stage's output is needed)")
    cols = [((d[c].to_numpy() - ref[c].mean()) / (ref[c].std() or 1.0))[ok] for c in names]
    return poly(cols, degree, ok.sum()), ok


def poly(cols, degree, n):
    out = [np.ones(n)]
    for k in range(1, degree + 1):
        for comb in itertools.combinations_with_replacement(range(len(cols)), k):
            out.append(np.prod([cols[i] for i in comb], axis=0))
    return np.stack(out, 1)


def features(d, qpos, angles, degree, noisy=None):
    ep = d["episode"].to_numpy()
    ok = np.r_[False, ep[1:] == ep[:-1]]
    cols = []
    for i, c in enumerate(qpos):
        q = d[c].to_numpy() if noisy is None else noisy[c]
        diff = np.r_[0.0, np.diff(q)]
        if i in angles:
            diff = np.r_[0.0, np.angle(np.exp(1j * np.diff(q)))]
            cols += [np.cos(q), np.sin(q)]
        else:
            cols.append(q)
        cols.append(diff / 0.05)  # per second, at the tasks' 0.05 s control step
    return poly([c[ok] for c in cols], degree, ok.sum()), ok


def inside_mask(d, ok, bound):
    """Transitions whose first position lies within +-bound at t and t-1."""
    x = np.abs(d["qpos_0"].to_numpy()) <= bound
    return (x & np.r_[False, x[:-1]])[ok]


def main(source, mse=None, inside=None, states=False):
    if isinstance(source, tuple):
        (train, qpos, qvel), (test, _, _) = dataset_table(source[0]), dataset_table(source[1])
        label = f"{source[0]} + {source[1]}"
    else:
        label = source
        train, qpos, qvel = table(f"{source}/trained_train.parquet")
        test, _, _ = table(f"{source}/trained_test.parquet")
    task = "cartpole" if len(qpos) == 2 else "pendulum" if len(qpos) == 1 else "ball_in_cup"
    angles = ANGLES[task]
    what = "true positions"
    noisy_train = noisy_test = None
    if mse is not None:
        if len(mse) != len(qpos):
            sys.exit(f"--position-mse: {len(mse)} values, expected one per qpos ({', '.join(qpos)})")
        noisy_train, noisy_test = blur(train, qpos, angles, mse, 0), blur(test, qpos, angles, mse, 1)
        what = f"positions with noise of normalised MSE {', '.join(map(str, mse))}"
    what = "the encoder's states [s_p; s_v] at t" if states else f"{what} at t and t-1"
    print(f"{label} ({task}): normalised test MSE of velocities from {what}")
    for degree in (1, 2, 3):
        if states:
            (ftr, oktr), (fte, okte) = state_features(train, train, degree), state_features(test, train, degree)
        else:
            ftr, oktr = features(train, qpos, angles, degree, noisy_train)
            fte, okte = features(test, qpos, angles, degree, noisy_test)
        keep_tr, keep_te = np.ones(oktr.sum(), bool), np.ones(okte.sum(), bool)
        if inside is not None:
            keep_tr, keep_te = inside_mask(train, oktr, inside), inside_mask(test, okte, inside)
        row = []
        for c in qvel:
            # Normalised by the whole training split's variance, as Table 1 is, also under --inside.
            ytr, yte = train[c].to_numpy()[oktr], test[c].to_numpy()[okte]
            coef, *_ = np.linalg.lstsq(ftr[keep_tr], ytr[keep_tr], rcond=None)
            err = (yte[keep_te] - fte[keep_te] @ coef) ** 2
            row.append(f"{c} {err.mean() / ytr.var():.4f}")
        kept = "" if inside is None else f" (within +-{inside}: {keep_te.mean():.1%} of the test transitions)"
        print(f"  degree {degree}: " + ", ".join(row) + kept)


def mse_list(text):
    values = [float(v) for v in text.split(",")]
    if any(not v >= 0 for v in values):
        raise argparse.ArgumentTypeError(f"'{text}': expected non-negative MSEs, comma-separated")
    return values


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("encode_dir", nargs="?", help="an encode stage's output directory")
    parser.add_argument("--splits", nargs=2, metavar=("TRAIN", "TEST"), help="two collected datasets instead")
    parser.add_argument("--position-mse", type=mse_list, help="per qpos, the probe's normalised position MSE")
    parser.add_argument("--inside", type=float, help="keep transitions with |qpos_0| <= this at t and t-1")
    parser.add_argument("--states", action="store_true", help="fit from the trained encoder's states instead (a polynomial probe)")
    args = parser.parse_args()
    if (args.encode_dir is None) == (args.splits is None):
        parser.error("give exactly one of: an encode directory, --splits TRAIN TEST")
    if args.states and (args.splits or args.position_mse):
        parser.error("--states reads an encode directory's states; it takes neither --splits nor --position-mse")
    main(tuple(args.splits) if args.splits else args.encode_dir, args.position_mse, args.inside, args.states)
