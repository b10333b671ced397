"""pve's import against the Python peer baseline (bench/py_import.py), alternated, medians.

The bag is written once by `pve bench import --keep`; each round then runs `pve bench import`
(its own copy of the same bag) and the baseline on the kept bag, one after the other, so a
slow spell of the machine hits both alike. Prints each round, then the medians and pve's ratio
(median of the per-round ratios, and its range).

    .venv/bin/python bench/compare_import.py --rounds 5 --frames 2000
"""
import argparse
import statistics
import sys
import tempfile
from pathlib import Path

from compare import rate


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pve", default="target/release/pve")
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--size", type=int, default=64)
    args = ap.parse_args()
    bench = [args.pve, "bench", "import", "--frames", str(args.frames), "--size", str(args.size), "--rounds", "1"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        bag = str(Path(tmp) / "bench.mcap")
        rate([*bench, "--keep", bag], "frames/s (median")
        for r in range(args.rounds):
            row = {
                "pve": rate(bench, "frames/s (median"),
                "python": rate([args.python, "bench/py_import.py", bag, "--size", str(args.size)], "frames/s"),
            }
            rows.append(row)
            print(f"round {r + 1}: pve {row['pve']:.0f}, python {row['python']:.0f} frames/s", flush=True)
    med = {k: statistics.median(row[k] for row in rows) for k in rows[0]}
    ratios = [row["pve"] / row["python"] for row in rows]
    print(
        f"{len(rows)} rounds, median frames/s: pve {med['pve']:.0f}, python {med['python']:.0f}; "
        f"pve / python {statistics.median(ratios):.2f}x (range {min(ratios):.2f}-{max(ratios):.2f})"
    )


if __name__ == "__main__":
    main()
