"""Accuracy, speed and replay figures on PETS09-S2L1 (reads ../shared/data; not a test).

    .venv/bin/python benchmarks/bench_pets.py [--seq ../shared/data/PETS09-S2L1] [--only NAME ...]

Runs of the paper's tracker (``--tracker paper``), each printing its figures:

- ``no-learning``: pretrained AlexNet3, compared with the reference implementation's
  MOTA 56.6 / IDF1 30.7 / IDSW 137 (tolerance 1.5 MOTA points)
- ``learning``: DELTA in deterministic mode, against MOTA 55.5 / IDF1 32.0 / IDSW 103
  (tolerance 2.5), run twice to check the results are byte-identical
- ``async-stopped``: async mode with the learner SIGSTOPped once connected, alternated three
  times with a no-learning run on the same frames (this machine's speed drifts by 30% from
  minute to minute, so only interleaved medians compare); the medians should match
- ``replay``: a recorded 200-frame deterministic run replayed on both sides, then a corrupted
  copy, which must be reported with its first divergence

Exit status 1 if any check fails.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from speed import run_async_stopped  # this folder is on sys.path when a script here runs

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SEQ = ROOT.parent / "shared" / "data" / "PETS09-S2L1"
REFERENCE = {"no-learning": {"MOTA": 56.6, "IDF1": 30.7, "IDSW": 137, "tol": 1.5},
             "learning": {"MOTA": 55.5, "IDF1": 32.0, "IDSW": 103, "tol": 2.5}}


def env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")


def launch(*args: str) -> float:
    """A ``launch.py`` run of the paper's tracker, whose figures the reference pins."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, str(ROOT / "launch.py"), "--tracker", "paper", *args],
                   env=env(), check=True)
    return time.perf_counter() - t0


def report(out: Path, name: str) -> dict:
    return json.loads((out / f"{name}.run.json").read_text())


def check_accuracy(label: str, rep: dict, failures: list[str]) -> None:
    ref, m = REFERENCE[label], rep["metrics"]
    delta = m["MOTA"] - ref["MOTA"]
    print(f"{label:>12}: MOTA {m['MOTA']:.1f} (ref {ref['MOTA']}, {delta:+.1f}), "
          f"IDF1 {m['IDF1']:.1f} (ref {ref['IDF1']}), IDSW {m['IDSW']} (ref {ref['IDSW']}), "
          f"HOTA {m['HOTA']:.1f}, MOTP {m['MOTP']:.1f}, FP {m['FP']}, FN {m['FN']}, "
          f"{rep['fps']:.2f} frames/s, {len(rep['swaps'])} swaps")
    if abs(delta) > ref["tol"]:
        failures.append(f"{label}: MOTA {m['MOTA']:.2f} is more than {ref['tol']} from "
                        f"{ref['MOTA']}")


def run_no_learning(seq: Path, out: Path, max_frames: int) -> dict:
    subprocess.run([sys.executable, "-m", "tracker_proc", "--seq", str(seq), "--out", str(out),
                    "--tracker", "paper", "--max-frames", str(max_frames)], env=env(), check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return report(out, seq.name)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seq", type=Path, default=DEFAULT_SEQ)
    p.add_argument("--only", nargs="+", choices=["no-learning", "learning", "async-stopped",
                                                  "replay"])
    p.add_argument("--out", type=Path, default=ROOT / "out" / "bench")
    args = p.parse_args()
    if not (args.seq / "det" / "det.txt").exists():
        print(f"no sequence at {args.seq}", file=sys.stderr)
        return 2
    todo = set(args.only or ["no-learning", "learning", "async-stopped", "replay"])
    name, failures = args.seq.name, []
    fps = {}

    if "no-learning" in todo:
        out = args.out / "no-learning"
        wall = launch("--seq", str(args.seq), "--out", str(out), "--no-learning")
        rep = report(out, name)
        fps["no-learning"] = rep["fps"]
        check_accuracy("no-learning", rep, failures)
        print(f"{'':>12}  wall time with start-up {wall:.0f}s")

    if "learning" in todo:
        outs = [args.out / "learning-1", args.out / "learning-2"]
        for out in outs:
            wall = launch("--seq", str(args.seq), "--out", str(out))
            print(f"{'':>12}  wall time with start-up {wall:.0f}s")
        rep = report(outs[0], name)
        fps["learning"] = rep["fps"]
        check_accuracy("learning", rep, failures)
        print(f"{'':>12}  {rep['learner']['batches']} batches, "
              f"{rep['learner']['triplets']} triplets")
        same = all((outs[0] / f"{name}{ext}").read_bytes() == (outs[1] / f"{name}{ext}")
                   .read_bytes() for ext in (".txt", ".metrics.json"))
        print(f"{'':>12}  two deterministic runs byte-identical: {same}")
        if not same:
            failures.append("learning: two deterministic runs differ")

    if "async-stopped" in todo:
        n = 400
        pairs = [(run_no_learning(args.seq, args.out / "alt-no-learning", n)["fps"],
                  run_async_stopped(args.seq, args.out / "async-stopped",
                                    ["--max-frames", str(n)]))
                 for _ in range(3)]
        base = sorted(p[0] for p in pairs)[1]
        stopped = sorted(p[1]["fps"] for p in pairs)[1]
        rep = pairs[-1][1]
        print(f"async-stopped: {n} frames, median {stopped:.2f} frames/s against no-learning "
              f"{base:.2f} in alternation (runs: "
              + ", ".join(f"{a:.1f}/{b['fps']:.1f}" for a, b in pairs)
              + f"); last run {rep['sent']} observations sent, {rep['dropped']} dropped")
        if stopped < 0.85 * base:
            failures.append(f"async-stopped: {stopped:.2f} frames/s, no-learning {base:.2f}")

    if "replay" in todo:
        out = args.out / "replay"
        rec = out / "run.rec"
        launch("--seq", str(args.seq), "--out", str(out), "--max-frames", "200",
               "--record", str(rec))
        t0 = time.perf_counter()
        ok = subprocess.run([sys.executable, str(ROOT / "launch.py"), "--replay", str(rec)],
                            env=env()).returncode == 0
        print(f"replay: recording {rec.stat().st_size / 2**20:.0f} MiB, exact match: {ok}, "
              f"{time.perf_counter() - t0:.0f}s")
        if not ok:
            failures.append("replay: no exact match")
        bad = out / "corrupt.rec"
        data = bytearray(rec.read_bytes())
        data[len(data) // 2] ^= 0xFF  # one flipped bit pattern in the middle of the file
        bad.write_bytes(bytes(data))
        proc = subprocess.run([sys.executable, "-m", "delta_tracking.replay", str(bad)], env=env(),
                              capture_output=True, text=True)
        print(f"corrupted recording: exit {proc.returncode}: {proc.stderr.strip()[-400:]}")
        if proc.returncode == 0:
            failures.append("replay: a corrupted recording was not detected")

    for f in failures:
        print(f"FAILED {f}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
