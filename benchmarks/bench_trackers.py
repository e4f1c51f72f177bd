"""Paper tracker against hybrid tracker, with and without learning, on PETS09-S2L1 (reads
../shared/data; not a test), and with ``--peers`` against maintained peer trackers.

    .venv/bin/python benchmarks/bench_trackers.py [--seq DIR] [--ablations] [--only ROW ...]
        [--precision auto|fp32|bf16]
    .venv/bin/python benchmarks/bench_trackers.py --peers [--seq DIR] [--suite DIR]
        [--cases CASE ...] [--peers-python PY] [--post raw LI GSI LI@30 GSI@30]
        [--only ROW ...] [--max-frames N] [--reuse] [--json FILE]

Every own row is one deterministic ``launch.py`` run at default flags apart from the row's
own (and ``--precision``, if given: the README's tables are fp32, which ``auto`` does not pick
on a CPU with bf16 units). It prints MOTA, IDF1, HOTA, IDSW, FP, FN, frames/s and the
association's share of the tracker's own frame time; ``--ablations`` adds hybrid rows with one
component switched off each, with and without learning. Timings depend on the machine and its
load (the CPU is printed): compare rows of one run only.

``--peers`` prints, for ``--seq`` and with ``--suite`` every sequence that
``benchmarks/variants.py`` wrote there (``--cases`` picks some), one table: the hybrid
tracker with and without learning and the paper tracker without, and boxmot's ByteTrack,
OC-SORT, BoT-SORT without re-identification and DeepOCSORT without its appearance model
(``benchmarks/peers.py``, run by ``--peers-python``: an interpreter with the ``peers`` extra
installed, so that this one needs no boxmot), all on the same frames and detections. Every
row's results are scored as they are (``raw``) and after each ``--post`` processing
(``benchmarks/postprocess.py``): ``LI`` ByteTrack's linear interpolation and ``GSI``
StrongSORT's Gaussian-smoothed interpolation, their frame counts scaled to the sequence's
frame rate; ``LI@30`` and ``GSI@30`` the papers' frame counts as they are. All scores are
:func:`tracker_proc.metrics.evaluate`'s (TrackEval's MOT15 figures), on the frames run.

A sequence whose scores are not probabilities (any outside [0, 1], as ``FALSEPOS``'s) is run
as given, which the peers refuse (the table says so) and the project's trackers accept without
using its scores; then once more from a copy with the scores mapped affinely onto [0, 1]
(lowest 0, highest 1: what a user would do next), for the peers and the hybrid rows.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
from postprocess import (  # this folder is on sys.path when a script here runs
    gaussian_smoothed_interpolation,
    linear_interpolation,
    max_gap_for,
)
from speed import cpu_model

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from shared.runtime import PRECISIONS  # noqa: E402
from tracker_proc.metrics import evaluate  # noqa: E402
from tracker_proc.motformat import read_mot_file  # noqa: E402
from tracker_proc.sources.folder import load_sequence  # noqa: E402

DEFAULT_SEQ = ROOT.parent / "shared" / "data" / "PETS09-S2L1"
DEFAULT_PEERS_PYTHON = ROOT.parent / "peersvenv" / "bin" / "python"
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


# The project's rows beside the peers, and those run again on rescaled scores.
PEER_OWN_ROWS = {k: ROWS[k] for k in ("hybrid, learning", "hybrid, no learning",
                                      "paper, no learning")}
RESCALED_ROWS = ("hybrid, learning", "hybrid, no learning")
POST = ("raw", "LI", "GSI", "LI@30", "GSI@30")
METRICS = ("MOTA", "IDF1", "HOTA", "IDSW", "FP", "FN")


def run(seq: Path, out: Path, flags: list[str], name: str | None = None) -> dict:
    name = name or seq.name
    subprocess.run([sys.executable, str(ROOT / "launch.py"), "--seq", str(seq), "--out",
                    str(out), *flags], check=True, stdout=subprocess.DEVNULL,
                   env=dict(os.environ, PYTHONPATH=str(ROOT)))
    return json.loads((out / f"{name}.run.json").read_text())


def row(label: str, rep: dict) -> str:
    m = rep["metrics"]
    own = rep["frame_ms"].get("p50", 0.0)
    share = rep["stage_ms"].get("associate", 0.0) / own if own else 0.0
    return (f"| {label} | {m['MOTA']:.1f} | {m['IDF1']:.1f} | {m['HOTA']:.1f} | {m['IDSW']} | "
            f"{m['FP']} | {m['FN']} | {rep['fps']:.1f} | {100 * share:.1f}% |")


def postprocessed(rows: np.ndarray, fps: float, how: str) -> np.ndarray:
    """``rows`` after the ``--post`` processing ``how`` (module docstring)."""
    if how == "raw":
        return rows
    at = 30.0 if how.endswith("@30") else fps  # the papers' frame counts, or scaled
    gap = max_gap_for(at)
    if how.startswith("LI"):
        return linear_interpolation(rows, gap)
    return gaussian_smoothed_interpolation(rows, gap, fps=at)


def probabilities(det: np.ndarray) -> bool:
    """Whether every score is a probability or MOTChallenge's -1 (no score)."""
    s = det[:, 6]
    return bool(np.all((s == -1) | ((s >= 0) & (s <= 1))))


def rescaled_copy(seq_dir: Path, dst: Path) -> Path:
    """A copy of the sequence (frames linked, not copied) whose ``det.txt`` scores are mapped
    affinely onto [0, 1], the lowest to 0 and the highest to 1."""
    det = read_mot_file(seq_dir / "det" / "det.txt")
    lo, hi = det[:, 6].min(), det[:, 6].max()
    det[:, 6] = (det[:, 6] - lo) / (hi - lo) if hi > lo else 1.0
    if dst.exists():
        shutil.rmtree(dst)
    (dst / "det").mkdir(parents=True)
    np.savetxt(dst / "det" / "det.txt", det, delimiter=",", fmt="%.6f")
    for name in ("img1", "gt"):
        (dst / name).symlink_to((seq_dir / name).resolve(), target_is_directory=True)
    if (seq_dir / "seqinfo.ini").exists():
        shutil.copy(seq_dir / "seqinfo.ini", dst / "seqinfo.ini")
    return dst


def peer_runs(python: str, seq_dir: Path, out: Path, max_frames: int | None,
              reuse: bool) -> list[dict]:
    """``peers.py`` on one sequence: one report per peer (``results`` or ``error``)."""
    cached = out / "peers.jsonl"
    if reuse and cached.exists():
        return [json.loads(line) for line in cached.read_text().splitlines()]
    cmd = [python, str(ROOT / "benchmarks" / "peers.py"), "--seq", str(seq_dir), "--out",
           str(out)] + (["--max-frames", str(max_frames)] if max_frames else [])
    done = subprocess.run(cmd, check=True, capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    out.mkdir(parents=True, exist_ok=True)
    cached.write_text("".join(line + "\n" for line in lines))
    return [json.loads(line) for line in lines]


def own_run(seq_dir: Path, out: Path, flags: list[str], max_frames: int | None,
            reuse: bool) -> Path:
    """One ``launch.py`` run of the project's trackers; its results file."""
    name = load_sequence(seq_dir).name
    results = out / f"{name}.txt"
    if not (reuse and results.exists()):
        run(seq_dir, out, flags + (["--max-frames", str(max_frames)] if max_frames else []),
            name)
    return results


def score_rows(label: str, scores: str, results: Path | None, error: str | None,
               gt: np.ndarray, fps: float, frames: int, posts: list[str]) -> list[dict]:
    """One table row per ``--post`` processing of a results file (or one for an error)."""
    if results is None:
        return [{"tracker": label, "scores": scores, "post": "-", "error": error}]
    rows = read_mot_file(results)
    gt = gt[gt[:, 0] <= frames]
    out = []
    for how in posts:
        m = evaluate(gt, postprocessed(rows, fps, how))
        out.append({"tracker": label, "scores": scores, "post": how,
                    **{k: m[k] for k in METRICS}})
    return out


def sequence_rows(seq_dir: Path, args: argparse.Namespace) -> list[dict]:
    """Every row of one sequence's table (own runs, then peers), scored."""
    seq = load_sequence(seq_dir)
    frames = min(seq.num_frames, args.max_frames or seq.num_frames)
    gt, fps = seq.gt, seq.info.frame_rate
    out = args.out / seq.name
    given = probabilities(read_mot_file(seq_dir / "det" / "det.txt"))
    runs = [(seq_dir, "given" if given else "raw, as given", PEER_OWN_ROWS)]
    if not given:
        rescaled = rescaled_copy(seq_dir, out / "rescaled" / seq_dir.name)
        runs.append((rescaled, "min-max rescaled",
                     {k: PEER_OWN_ROWS[k] for k in RESCALED_ROWS}))
    table = []
    for i, (src, scores, own) in enumerate(runs):
        for j, (label, flags) in enumerate(own.items()):
            if args.only and not any(o in label for o in args.only):
                continue
            res = own_run(src, out / f"own{i}-{j}", flags + args.own_flags, args.max_frames,
                          args.reuse)
            rep = json.loads(res.with_suffix(".run.json").read_text())
            if rep.get("learner"):  # how much it learned: README's "steps"
                label = f"{label} ({rep['learner']['batches']} steps, {rep['precision']})"
            table += score_rows(label, scores, res, None, gt, fps, frames, args.post)
        for rep in peer_runs(args.peers_python, src, out / f"peers{i}", args.max_frames,
                             args.reuse):
            if args.only and not any(o in rep["label"] for o in args.only):
                continue
            res = Path(rep["results"]) if "results" in rep else None
            table += score_rows(rep["label"], scores, res, rep.get("error"), gt, fps,
                                frames, args.post)
    return table


def peer_row(r: dict) -> str:
    if "error" in r:
        return f"| {r['tracker']} | {r['scores']} | - | refused: {r['error']} | | | | | |"
    return (f"| {r['tracker']} | {r['scores']} | {r['post']} | {r['MOTA']:.1f} | "
            f"{r['IDF1']:.1f} | {r['HOTA']:.1f} | {r['IDSW']} | {r['FP']} | {r['FN']} |")


def summary(results: dict[str, list[dict]]) -> list[str]:
    """One line per sequence and kind of scores: the hybrid rows as they come (``raw``), and
    the best peer row on MOTA and on IDF1 over every peer and post-processing."""
    lines = ["| sequence | scores | hybrid, learning | hybrid, no learning | best peer MOTA | "
             "best peer IDF1 |", "|---|---|---|---|---|---|"]
    for name, table in results.items():
        for scores in dict.fromkeys(r["scores"] for r in table):
            rows = [r for r in table if r["scores"] == scores and "error" not in r]
            own = {r["tracker"].split(" (")[0]: r for r in rows
                   if r["tracker"].startswith("hybrid") and r["post"] == "raw"}
            peer = [r for r in rows if not r["tracker"].startswith(("hybrid", "paper"))]
            cells = [f"{own[k]['MOTA']:.1f} / {own[k]['IDF1']:.1f}" if k in own else "-"
                     for k in ("hybrid, learning", "hybrid, no learning")]
            for key in ("MOTA", "IDF1"):
                best = max(peer, key=lambda r, k=key: r[k], default=None)
                cells.append(f"{best[key]:.1f} ({best['tracker']}, {best['post']})" if best
                             else "refused")
            lines.append(f"| {name} | {scores} | {' | '.join(cells)} |")
    return lines


def suite(args: argparse.Namespace) -> list[Path]:
    """``--seq`` and, with ``--suite``, the sequences there (``--cases``: those ending in
    ``-CASE``)."""
    seqs = [args.seq]
    if args.suite:
        found = sorted(d for d in args.suite.iterdir() if (d / "det" / "det.txt").is_file())
        if args.cases:
            found = [d for d in found if any(d.name.upper().endswith(f"-{c.upper()}")
                                             for c in args.cases)]
        seqs += found
    return seqs


def main_peers(args: argparse.Namespace) -> int:
    try:
        peers = json.loads(subprocess.run(
            [args.peers_python, str(ROOT / "benchmarks" / "peers.py"), "--versions"],
            check=True, capture_output=True, text=True,
            env=dict(os.environ, PYTHONPATH=str(ROOT))).stdout.splitlines()[-1])
    except (OSError, subprocess.CalledProcessError) as exc:
        print(f"--peers-python {args.peers_python}: cannot run benchmarks/peers.py ({exc}); "
              "install the peers extra in a venv of its own (README)", file=sys.stderr)
        return 2
    import torch
    print(f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, CPU: "
          f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"peers: boxmot {peers['boxmot']}, torch {peers['torch']}, numpy {peers['numpy']}; "
          f"project: torch {torch.__version__}, numpy {np.__version__}", flush=True)
    results = {}
    for seq_dir in suite(args):
        seq = load_sequence(seq_dir)
        frames = min(seq.num_frames, args.max_frames or seq.num_frames)
        table = sequence_rows(seq_dir, args)
        results[seq.name] = table
        print(f"\n{seq.name}: {frames} frames, {seq.info.frame_rate:g} frames/s, "
              f"{seq.info.width}x{seq.info.height}")
        print("| tracker | scores | post | MOTA | IDF1 | HOTA | IDSW | FP | FN |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in table:
            print(peer_row(r))
        sys.stdout.flush()
        if args.json:
            args.json.write_text(json.dumps({"peers": peers, "cpu": cpu_model(),
                                             "results": results}, indent=1))
    print("\nMOTA / IDF1 of the hybrid tracker against the best peer:")
    print("\n".join(summary(results)))
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seq", type=Path, default=DEFAULT_SEQ)
    p.add_argument("--out", type=Path, default=ROOT / "out" / "bench-trackers")
    p.add_argument("--ablations", action="store_true")
    p.add_argument("--precision", choices=PRECISIONS, help="the own rows' --precision "
                                                          "(default: launch.py's)")
    p.add_argument("--only", nargs="+", metavar="ROW", help="rows whose label contains one "
                                                             "of these strings")
    peers = p.add_argument_group("peers")
    peers.add_argument("--peers", action="store_true",
                       help="the project's trackers against boxmot's, raw and post-processed")
    peers.add_argument("--peers-python", default=str(DEFAULT_PEERS_PYTHON),
                       help="an interpreter with boxmot (the peers extra) for peers.py "
                            f"(default: {DEFAULT_PEERS_PYTHON})")
    peers.add_argument("--suite", type=Path, help="also every sequence in this folder "
                                                  "(benchmarks/variants.py's --out)")
    peers.add_argument("--cases", nargs="+", metavar="CASE", help="only these suite cases")
    peers.add_argument("--post", nargs="+", choices=POST, default=["raw", "LI", "GSI"])
    peers.add_argument("--max-frames", type=int, help="smoke tests: the first N frames only")
    peers.add_argument("--reuse", action="store_true",
                       help="score the results already in --out (of a run with the same "
                            "--max-frames) instead of running again")
    peers.add_argument("--json", type=Path, help="also write every row to this file")
    args = p.parse_args()
    args.own_flags = ["--precision", args.precision] if args.precision else []
    if not (args.seq / "det" / "det.txt").exists():
        print(f"no sequence at {args.seq}", file=sys.stderr)
        return 2
    if args.peers:
        return main_peers(args)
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
        print(row(label, run(args.seq, args.out / f"row{i}", flags + args.own_flags)),
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
