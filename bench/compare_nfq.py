"""pve's NFQ fit against PyTorch's on this machine, alternated, medians.

Each round runs `pve bench nfq` and `bench/torch_nfq_fit.py` (2 threads) once per batch size,
one after the other, so a slow spell of the machine hits both alike. Prints every run's
transition-passes/s, then per size the medians and pve's ratio to PyTorch (median of the
per-round ratios, and its range).

    python3 bench/compare_nfq.py --torch-python /path/to/venv/bin/python --rounds 5 --transitions 3000 15000

`--pve` takes several binaries (two builds, say): each is run in every round and compared
with PyTorch.
"""
import argparse
import statistics
import sys

from compare import rate


def passes_per_s(cmd):
    return rate(cmd, "transition-passes/s")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pve", nargs="+", default=["target/release/pve"])
    ap.add_argument("--torch-python", default=sys.executable)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--transitions", type=int, nargs="+", default=[3000, 15000])
    args = ap.parse_args()
    runs = {}
    for r in range(args.rounds):
        for n in args.transitions:
            size = ["--transitions", str(n), "--rounds", "3"]
            row = {pve: passes_per_s([pve, "bench", "nfq", *size]) for pve in args.pve}
            row["torch"] = passes_per_s([args.torch_python, "bench/torch_nfq_fit.py", "--threads", "2", *size])
            runs.setdefault(n, []).append(row)
            print(f"round {r + 1}, {n} transitions: " + ", ".join(f"{k} {v:.0f}" for k, v in row.items()), flush=True)
    for n, rows in runs.items():
        torch = statistics.median(r["torch"] for r in rows)
        for pve in args.pve:
            ratios = [row[pve] / row["torch"] for row in rows]
            print(
                f"{n} transitions, {len(rows)} rounds, median transition-passes/s: {pve} "
                f"{statistics.median(r[pve] for r in rows):.0f}, torch {torch:.0f}; "
                f"{pve} / torch: median {statistics.median(ratios):.2f}x (range {min(ratios):.2f}-{max(ratios):.2f})"
            )


if __name__ == "__main__":
    main()
