"""Paper tracker against hybrid tracker, with and without learning, on PETS09-S2L1 (reads
../shared/data; not a test).

    .venv/bin/python benchmarks/bench_trackers.py [--seq DIR] [--ablations] [--only ROW ...]

Every row is one deterministic ``launch.py`` run at default flags apart from the row's own.
It prints MOTA, IDF1, HOTA, IDSW, FP, FN, frames/s and the association's share of the
tracker's own frame time; ``--ablations`` adds hybrid rows with one component switched off
each, with and without learning. Timings depend on the machine and its load (the CPU is
printed): compare rows of one run only.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from speed import cpu_model  # this folder is on sys.path when a script here runs

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SEQ = ROOT.parent / "shared" / "data" / "PETS09-S2L1"
ROWS = {  # the default first
    "hybrid, learning": ["--tracker", "hybrid"],
    "hybrid, no learning": ["--tracker", "hybrid", "--no-learning"],
    "paper, learning": ["--tracker", "paper"],
    "paper, no learning": ["--tracker", "paper", "--no-learning"],
}
# One component of the hybrid tracker off per row.
ABLATIONS = {
    "memory of 1 patch": ["--hybrid-memory", "1"],
    "constant gate 0.59": ["--no-hybrid-adaptive-gate"],
    "no re-identification (coast 1 frame)": ["--hybrid-max-lost-s", "0.15"],
    "noise not scaled to the frame rate": ["--hybrid-reference-fps", "7"],
    "no weak-detection stage": ["--hybrid-low-score", "0.5"],
    "no appearance in the cost (w = 0, gate kept)": ["--hybrid-appearance-weight", "0"],
    "smoothing noise not fitted (the association's)": ["--no-hybrid-fit-noise"],
    "no smoothing (filtered boxes, linear gaps)": ["--no-hybrid-smooth"],
    "no smoothing, no filtering (detections' boxes)": ["--no-hybrid-smooth",
                                                       "--no-hybrid-filtered-boxes"],
    "no coasted frames in the results": ["--no-hybrid-interpolate"],
}


def run(seq: Path, out: Path, flags: list[str]) -> dict:
    subprocess.run([sys.executable, str(ROOT / "launch.py"), "--seq", str(seq), "--out",
                    str(out), *flags], check=True, stdout=subprocess.DEVNULL,
                   env=dict(os.environ, PYTHONPATH=str(ROOT)))
    return json.loads((out / f"{seq.name}.run.json").read_text())


def row(label: str, rep: dict) -> str:
    m = rep["metrics"]
    own = rep["frame_ms"].get("p50", 0.0)
    share = rep["stage_ms"].get("associate", 0.0) / own if own else 0.0
    return (f"| {label} | {m['MOTA']:.1f} | {m['IDF1']:.1f} | {m['HOTA']:.1f} | {m['IDSW']} | "
            f"{m['FP']} | {m['FN']} | {rep['fps']:.1f} | {100 * share:.1f}% |")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seq", type=Path, default=DEFAULT_SEQ)
    p.add_argument("--out", type=Path, default=ROOT / "out" / "bench-trackers")
    p.add_argument("--ablations", action="store_true")
    p.add_argument("--only", nargs="+", metavar="ROW", help="rows whose label contains one "
                                                             "of these strings")
    args = p.parse_args()
    if not (args.seq / "det" / "det.txt").exists():
        print(f"no sequence at {args.seq}", file=sys.stderr)
        return 2
    rows = dict(ROWS)
    if args.ablations:
        for name, flags in ABLATIONS.items():
            rows[f"hybrid, no learning, {name}"] = ["--tracker", "hybrid", "--no-learning",
                                                    *flags]
            rows[f"hybrid, learning, {name}"] = ["--tracker", "hybrid", *flags]
    if args.only:
        rows = {k: v for k, v in rows.items() if any(s in k for s in args.only)}
    print(f"{args.seq.name}, CPU: {cpu_model()}, {os.cpu_count()} cores")
    print("| run | MOTA | IDF1 | HOTA | IDSW | FP | FN | frames/s | associate / frame |")
    print("|---|---|---|---|---|---|---|---|---|")
    for i, (label, flags) in enumerate(rows.items()):
        print(row(label, run(args.seq, args.out / f"row{i}", flags)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
