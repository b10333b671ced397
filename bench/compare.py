"""pve's train step against PyTorch's on this machine, alternated, medians.

Each round runs `pve bench train` and `bench/torch_train_step.py` (NCHW and channels_last) once
per size, one after the other, so a slow spell of the machine hits all of them alike. Prints
every run's median images/s, then per size the median over rounds of each, and pve's ratio to
the faster PyTorch layout (median of the per-round ratios, and its range).

    python3 bench/compare.py --torch-python /path/to/venv/bin/python --rounds 7 --sizes 32 64

`--baseline PATH` adds another pve build (say, of an earlier commit) to every round.
"""
import argparse
import re
import statistics
import subprocess
import sys


def rate(cmd, unit):
    """The number before `unit` (e.g. 'images/s') in what `cmd` prints."""
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    m = re.search(r"([0-9.]+) " + re.escape(unit), out)
    if not m:
        sys.exit(f"no '{unit}' in the output of {' '.join(cmd)}:\n{out}")
    return float(m.group(1))


def images_per_s(cmd):
    return rate(cmd, "images/s")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pve", default="target/release/pve")
    ap.add_argument("--torch-python", default=sys.executable)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--sizes", type=int, nargs="+", default=[32, 64])
    ap.add_argument("--baseline", help="another pve binary to time in every round")
    args = ap.parse_args()
    runs = {}
    for r in range(args.rounds):
        for size in args.sizes:
            steps = ["--size", str(size), "--steps", str(args.steps)]
            torch = [args.torch_python, "bench/torch_train_step.py", "--threads", "2", *steps]
            row = {
                "pve": images_per_s([args.pve, "bench", "train", *steps]),
                "torch NCHW": images_per_s(torch),
                "torch channels_last": images_per_s([*torch, "--channels-last"]),
            }
            if args.baseline:
                row["pve baseline"] = images_per_s([args.baseline, "bench", "train", *steps])
            runs.setdefault(size, []).append(row)
            print(f"round {r + 1} size {size}: " + ", ".join(f"{k} {v:.0f}" for k, v in row.items()), flush=True)
    for size, rows in runs.items():
        med = {k: statistics.median(row[k] for row in rows) for k in rows[0]}
        ratios = [row["pve"] / max(row["torch NCHW"], row["torch channels_last"]) for row in rows]
        print(
            f"size {size}, {len(rows)} rounds, median images/s: "
            + ", ".join(f"{k} {v:.0f}" for k, v in med.items())
            + f"; pve / faster torch: median {statistics.median(ratios):.2f}x (range {min(ratios):.2f}-{max(ratios):.2f})"
        )


if __name__ == "__main__":
    main()
