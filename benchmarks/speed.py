"""Speed of every mode, side by side, on one sequence (a benchmark, not a test).

    .venv/bin/python benchmarks/speed.py [--seq DIR] [--repeats 3] [--max-frames N]
                                         [--modes MODE ...] [--flags "..."]
                                         [--json FILE] [--no-quality]

``--tracker hybrid`` (the default) or ``paper``. Default sequence:
``../shared/data/PETS09-S2L1``, or a generated one when that is absent. Runs, interleaved and
repeated (this machine's speed drifts by up to 30% from minute to minute, so only medians of
interleaved runs compare):

- ``no-learning``, ``deterministic``, ``async``: ``launch.py`` in those modes;
- ``async-realtime``: async with ``--realtime``, the sequence delivered at its own frame rate
  (frames that arrive while the tracker is busy skipped);
- ``deterministic-shared``, ``async-shared``, ``async-realtime-shared``: the same with
  ``--hybrid-share-descriptors`` (the learner builds its buffers from the tracker's
  descriptors instead of describing every frame again); not run by default;
- the paper's tracker only: ``sequential``, the baseline, one process doing the same work in a
  plain loop (read, crop, describe, associate, learn from the frame with the same descriptors,
  swap in the newest weights), with every core; ``async-stopped``, async mode with the learner
  SIGSTOPped once connected.

Each row prints frames/s, the frames' own time (waits for the learner left out) at p50, p90 and
p99, the frames with swap work (staging or putting weights in use) against the others at p50,
and MOTA and IDF1.

Then, once: the CNN's patches/s and the time of one optimisation step, in float32 and in the
precision ``auto`` picks, on one thread and on every core, and from them the most two processes
can gain over the sequential loop (:func:`ceiling`); with ``--quality`` (default) the exact
float32 runs that the default path's MOTA and IDF1 are compared with. Prints one table and the
machine's CPU; ``--json`` writes every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
DEFAULT_SEQ = ROOT.parent / "shared" / "data" / "PETS09-S2L1"
_LEARNER_STOPPED = re.compile(r"stopped: version \d+, (\d+) batches")
# "-shared": the same with --hybrid-share-descriptors (the learner takes the tracker's).
MODES = ("sequential", "no-learning", "deterministic", "deterministic-shared", "async",
         "async-shared", "async-realtime", "async-realtime-shared", "async-stopped")
DEFAULT_MODES = {"hybrid": ("no-learning", "async", "async-realtime", "deterministic"),
                 "paper": ("sequential", "no-learning", "deterministic", "async",
                           "async-stopped")}
_LEARNER_LINE = re.compile(r"(\d+) batches, .*describe ([\d.]+) ms/frame, train (\d+) ms/step, "
                           r"([\d.]+) patches/step \(([\d.]+) s busy\)")


def env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform
    return platform.processor() or platform.machine()


# --------------------------------------------------------------------------------------------
# Workers: run in a subprocess of their own (``--worker``), print one JSON line


def worker_cnn(precision: str, threads: int = 1) -> dict:
    """Patches/s of describing a frame-sized batch and seconds per optimisation step, on
    ``threads`` threads (0: every core)."""
    import numpy as np
    import torch

    from learner_proc.learner import OnlineLearner
    from learner_proc.triplets import Triplet
    from shared.models import build_model, describe, for_inference
    from shared.runtime import configure_torch
    from shared.weights import load_pretrained

    configure_torch("cpu", threads, 0, share=False)
    state = load_pretrained("alexnet3", log=lambda _m: None)
    patches = np.random.default_rng(0).integers(0, 256, (8, 227, 227, 3), dtype=np.uint8)
    model = for_inference(build_model("alexnet3", state), precision)
    describe(model, patches, precision=precision)
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < 5:
        describe(model, patches, precision=precision)
        n += len(patches)
    per_s = n / (time.perf_counter() - t0)
    learner = OnlineLearner("alexnet3", state, precision=precision)
    big = np.random.default_rng(1).integers(0, 256, (60, 227, 227, 3), dtype=np.uint8)
    batch = [Triplet(big[i], big[20 + i], big[40 + i]) for i in range(20)]
    learner.train_step(batch)
    t0 = time.perf_counter()
    for _ in range(3):
        learner.train_step(batch)
    return {"precision": precision, "threads": torch.get_num_threads(), "patches_per_s": per_s,
            "step_s": (time.perf_counter() - t0) / 3}


def worker_sequential(seq_dir: str, max_frames: int | None, precision: str) -> dict:
    """The baseline: the whole method in one plain loop, weights swapped in as soon as made.

    Each frame is described once: the tracker and the learner hold the same weights at every
    frame, so the learner takes the tracker's descriptors. Counts every patch the CNN
    describes, for the ceiling :func:`ceiling` computes."""
    import numpy as np

    from learner_proc.learner import OnlineLearner
    from shared.config import LearnerConfig, TrackerConfig
    from shared.digest import state_digest
    from shared.runtime import configure_torch, resolve_precision
    from shared.weights import load_pretrained
    from tracker_proc.describer import HotSwapDescriber
    from tracker_proc.metrics import evaluate
    from tracker_proc.motformat import read_mot_file, write_results
    from tracker_proc.patches import crop_patches
    from tracker_proc.sources.folder import load_sequence
    from tracker_proc.trackers import redescribe
    from tracker_proc.trackers.paper import PaperTracker

    device = configure_torch("auto", 0, 0, share=False)  # alone on the machine: every core
    precision, _ = resolve_precision(precision, device)
    seq = load_sequence(seq_dir)
    state = load_pretrained("alexnet3", log=lambda _m: None)
    describer = HotSwapDescriber("alexnet3", state, device, precision)
    learner = OnlineLearner("alexnet3", state, LearnerConfig(), device, precision=precision)
    tracker = PaperTracker(TrackerConfig())
    n = seq.num_frames if max_frames is None else min(max_frames, seq.num_frames)
    described = patches_seen = 0

    def describe(patches: np.ndarray) -> np.ndarray:
        nonlocal described
        described += len(patches)
        return describer.describe(patches)

    t0 = time.perf_counter()
    for frame in range(1, n + 1):
        dets = seq.frame_detections(frame)
        patches, kept = crop_patches(seq.read_frame(frame), dets, 227)
        boxes = dets[kept, :4] if len(kept) else np.zeros((0, 4))
        patches_seen += len(patches)
        descriptors = describe(patches)
        tracker.update(frame, boxes, descriptors, patches)
        learner.observe("seq", frame, patches, descriptors)
        if learner.version != describer.version:
            weights = learner.state()
            if describer.swap(weights, learner.version, state_digest(weights)):
                redescribe(tracker, describe)
    seconds = time.perf_counter() - t0
    out: dict = {"fps": n / seconds, "frames": n, "steps": learner.batches,
                 "precision": precision, "patches": patches_seen, "described": described}
    if seq.gt_path is not None:
        gt = read_mot_file(seq.gt_path)
        with tempfile.TemporaryDirectory() as tmp:
            write_results(Path(tmp) / "res.txt", tracker.results())
            out["metrics"] = evaluate(gt[gt[:, 0] <= n], read_mot_file(Path(tmp) / "res.txt"))
    return out


# --------------------------------------------------------------------------------------------
# Runs


def _worker(*args: str) -> dict:
    proc = subprocess.run([sys.executable, __file__, "--worker", *args], env=env(),
                          capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _summary(out: Path, name: str, log: str = "") -> dict:
    rep = json.loads((out / f"{name}.run.json").read_text())
    stopped = _LEARNER_STOPPED.search(log)
    if stopped:  # async: the seq_end may have been dropped, the learner's last word counts
        rep["learner_steps"] = int(stopped[1])
    m = _LEARNER_LINE.search(log)
    if m:
        rep["learner_timing"] = {"steps": int(m[1]), "describe_ms": float(m[2]),
                                 "step_ms": float(m[3]), "step_patches": float(m[4]),
                                 "busy_s": float(m[5])}
    return rep


def run_launch(seq: Path, out: Path, frames: list[str], *flags: str,
               tracker: str = "paper") -> dict:
    proc = subprocess.run([sys.executable, str(ROOT / "launch.py"), "--seq", str(seq), "--out",
                           str(out), "--tracker", tracker, *frames, *flags], env=env(),
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"launch.py {' '.join(flags)} failed:\n{proc.stderr[-2000:]}")
    return _summary(out, seq.name, proc.stderr)


def run_async_stopped(seq: Path, out: Path, frames: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        endpoint = f"ipc://{tmp}/l.sock"
        learner = subprocess.Popen([sys.executable, "-m", "learner_proc", "--endpoint",
                                    endpoint], env=env(), stderr=subprocess.PIPE, text=True)
        try:
            tracker = subprocess.Popen([sys.executable, "-m", "tracker_proc", "--seq", str(seq),
                                        "--out", str(out), "--endpoint", endpoint, "--mode",
                                        "async", "--tracker", "paper", *frames], env=env(),
                                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for line in learner.stderr:
                if "connected" in line:
                    break
            learner.send_signal(signal.SIGSTOP)
            tracker.wait()
        finally:
            learner.kill()
            learner.wait()
    return _summary(out, seq.name)


def run_mode(mode: str, seq: Path, out: Path, max_frames: int | None,
             tracker: str = "paper", extra: Sequence[str] = ()) -> dict:
    """One run of ``mode``; ``extra``: more ``launch.py`` flags (not for the baselines)."""
    frames = ["--max-frames", str(max_frames)] if max_frames else []
    if mode == "sequential":
        return _worker("sequential", str(seq), str(max_frames or 0), "auto")
    if mode == "async-stopped":
        return run_async_stopped(seq, out, frames)
    flags = {"no-learning": ["--no-learning"], "deterministic": [],
             "async": ["--mode", "async"],
             "async-realtime": ["--mode", "async", "--realtime"]}[mode.removesuffix("-shared")]
    if mode.endswith("-shared"):  # the learner builds its buffers from the tracker's descriptors
        flags = [*flags, "--hybrid-share-descriptors"]
    return run_launch(seq, out, frames, *flags, *extra, tracker=tracker)


# --------------------------------------------------------------------------------------------
# The table


def ceiling(sequential: dict, one: dict, every: dict) -> dict:
    """What the CNN's own speed allows two processes against the sequential loop.

    From the sequential run's counts (patches of the frames, patches described, steps) and the
    CNN's rates on one thread (``one``) and on every core (``every``): milliseconds of CNN work
    a frame for one process on every core, and for the two processes (one thread each; the
    learner describes every frame's patches again, the tracker what the loop describes) spread
    perfectly over the cores. Their ratio is the most the parallel design can gain: only what
    the cores lose when one process's threads share them.
    """
    n, cores = sequential["frames"], every["threads"]
    steps = sequential["steps"] / n
    seq_ms = 1000 * (sequential["described"] / n / every["patches_per_s"]
                     + steps * every["step_s"])
    two_ms = 1000 * ((sequential["described"] + sequential["patches"]) / n
                     / one["patches_per_s"] + steps * one["step_s"]) / cores
    return {"cores": cores, "sequential_ms": seq_ms, "two_process_ms": two_ms,
            "ceiling": seq_ms / two_ms,
            "describe_scaling": every["patches_per_s"] / one["patches_per_s"],
            "step_scaling": one["step_s"] / every["step_s"]}


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    values = sorted(values)
    return values[min(len(values) - 1, round(q / 100 * (len(values) - 1)))]


def _row(mode: str, reps: list[dict]) -> str:
    fps = [r["fps"] for r in reps]
    last = reps[-1]
    st, learner = last.get("stage_ms", {}), last.get("learner") or {}
    swaps = [x for r in reps for x in r.get("swap_ms", [])]
    delays = [x for r in reps for x in r.get("swap_delay_ms", [])]
    kb = last.get("wire_bytes", 0) / max(last.get("frames", 1), 1) / 1024
    m = last.get("metrics") or {}
    frame = last.get("frame_ms", {})
    skipped = last.get("frames_skipped")
    cells = [mode, f"{_median(fps):.1f} ({min(fps):.1f}–{max(fps):.1f})"
             + (f", {skipped} skipped" if skipped is not None else "")]
    cells += [f"{frame[q]:.0f}" if q in frame else "–" for q in ("p50", "p90", "p99")]
    cells += [f"{st[s]:.1f}" if s in st else "–" for s in STAGES]
    steps = last.get("steps", learner.get("batches", last.get("learner_steps")))
    cells += ["–" if steps is None else str(steps),
              str(learner["triplets"] - 20 * learner["batches"]) if learner else "–",
              f"{_pct(swaps, 50):.1f} / {_pct(swaps, 99):.1f}" if swaps else "–",
              f"{_pct(delays, 99):.1f}" if delays else "–",
              f"{frame['marked_p50']:.0f} / {frame['unmarked_p50']:.0f}"
              if "marked_p50" in frame and "unmarked_p50" in frame else "–",
              f"{kb:.0f}" if kb else "–",
              f"{m['MOTA']:.1f}" if m else "–", f"{m['IDF1']:.1f}" if m else "–"]
    return "| " + " | ".join(cells) + " |"


STAGES = ("decode", "crop", "describe", "associate", "wire", "learner_wait", "camera_wait",
          "idle_work", "keep_pace", "stage", "swap", "redescribe")


def table(runs: dict[str, list[dict]]) -> str:
    """One row per mode: medians of frames/s, the last run's frame-time percentiles and stage
    milliseconds per frame."""
    head = ["mode", "frames/s median (min–max)", "frame ms p50", "p90", "p99",
            *(f"{s} ms" for s in STAGES), "learner steps",
            "triplet backlog", "swap ms p50 / p99", "taken in → in use ms p99",
            "frame's own ms p50, swap / other", "kB/frame sent",
            "MOTA", "IDF1"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return "\n".join(lines + [_row(mode, reps) for mode, reps in runs.items()])


def targets(runs: dict[str, list[dict]]) -> None:
    """Issue 19's figures, from the medians and the last runs: frame-time p99 / p50 and swap
    frames / other frames with learning, deterministic / no-learning frames/s, and the frames
    --realtime skipped with its IDF1 gain against the deterministic run's."""
    for mode in ("deterministic", "async", "async-realtime"):
        rep = (runs.get(mode) or [None])[-1]
        if not rep:
            continue
        f = rep.get("frame_ms", {})
        parts = [f"p99 / p50 {f['p99'] / f['p50']:.2f}x" if f.get("p50") else ""]
        if f.get("marked_p50") and f.get("unmarked_p50"):
            parts.append(f"swap frames / others (p50) {f['marked_p50'] / f['unmarked_p50']:.2f}x")
        print(f"{mode}: " + ", ".join(p for p in parts if p))
    if runs.get("deterministic") and runs.get("no-learning"):
        ratio = _median([r["fps"] for r in runs["deterministic"]]) / _median(
            [r["fps"] for r in runs["no-learning"]])
        print(f"deterministic / no-learning frames/s: {ratio:.2f}x")
    rt, det, nl = (runs.get(m, [None])[-1] for m in ("async-realtime", "deterministic",
                                                      "no-learning"))
    if rt and det and nl and all(r.get("metrics") for r in (rt, det, nl)):
        gain = det["metrics"]["IDF1"] - nl["metrics"]["IDF1"]
        got = rt["metrics"]["IDF1"] - nl["metrics"]["IDF1"]
        print(f"async --realtime: {rt.get('frames_skipped')} frames skipped; IDF1 gain over no "
              f"learning {got:+.1f} against deterministic {gain:+.1f}"
              + (f" ({got / gain:.0%})" if gain else ""))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seq", type=Path, default=None,
                   help="sequence folder (default: PETS09-S2L1 from ../shared/data, else a "
                        "generated one)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--tracker", choices=sorted(DEFAULT_MODES), default="hybrid")
    p.add_argument("--modes", nargs="+", choices=MODES, default=None,
                   help="default: " + "; ".join(f"{t}: {' '.join(m)}"
                                                for t, m in DEFAULT_MODES.items()))
    p.add_argument("--flags", default="",
                   help="more launch.py flags for every mode's runs, one quoted string (e.g. "
                        "\"--hybrid-swap-spread 8\")")
    p.add_argument("--no-quality", action="store_true",
                   help="skip the exact float32 runs the default path's quality is compared with")
    p.add_argument("--json", type=Path, help="write every figure here")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "speed")
    p.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        kind, *rest = args.worker
        if kind == "cnn":
            result = worker_cnn(rest[0], int(rest[1]))
        else:
            result = worker_sequential(rest[0], int(rest[1]) or None, rest[2])
        print(json.dumps(result))
        return 0

    seq = args.seq or DEFAULT_SEQ
    if not (seq / "det" / "det.txt").is_file():
        from tools.synth import make_sequence
        seq = make_sequence(args.out / "data", name="SYNTH-SPEED", num_frames=300,
                            num_objects=6, seed=0)
    from shared.runtime import cpu_bf16_units, resolve_precision

    precision, why = resolve_precision("auto", "cpu")
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores, bf16 units: "
          f"{', '.join(cpu_bf16_units()) or 'none'}; default path: {precision} ({why})")
    modes = args.modes or list(DEFAULT_MODES[args.tracker])
    if args.tracker != "paper" and {"sequential", "async-stopped"} & set(modes):
        p.error("sequential and async-stopped are the paper tracker's baselines")
    print(f"sequence: {seq}, the {args.tracker} tracker, {args.repeats} interleaved repeats of "
          f"{', '.join(modes)}")
    runs: dict[str, list[dict]] = {m: [] for m in modes}
    for r in range(args.repeats):
        for mode in modes:
            t0 = time.perf_counter()
            rep = run_mode(mode, seq, args.out / mode, args.max_frames, args.tracker,
                           shlex.split(args.flags))
            runs[mode].append(rep)
            print(f"  round {r + 1} {mode}: {rep['fps']:.2f} frames/s "
                  f"({time.perf_counter() - t0:.0f} s wall)", flush=True)
    cnn = {(p, t): _worker("cnn", p, str(t)) for p in dict.fromkeys(["fp32", precision])
           for t in (1, 0)}
    quality = {}
    if not args.no_quality and precision != "fp32":
        frames = ["--max-frames", str(args.max_frames)] if args.max_frames else []
        for mode, flags in (("no-learning", ["--no-learning"]), ("deterministic", [])):
            rep = run_launch(seq, args.out / f"{mode}-fp32", frames, *flags, "--precision",
                             "fp32", tracker=args.tracker)
            quality[mode] = rep
            runs[f"{mode} (fp32, once)"] = [rep]

    print()
    print(table(runs))
    print()
    print("| CNN | threads | patches/s (frames of 8) | one step of 60 patches, s |")
    print("|---|---|---|---|")
    for (name, _), c in cnn.items():
        print(f"| {name} | {c['threads']} | {c['patches_per_s']:.0f} | {c['step_s']:.2f} |")
    print()
    targets(runs)
    det = runs.get("deterministic")
    if det:
        t = det[-1].get("learner_timing")
        if t:
            wall = det[-1]["seconds"]
            print(f"deterministic: the learner was busy {t['busy_s']:.0f} s of the tracker's "
                  f"{wall:.0f} s ({100 * t['busy_s'] / wall:.0f}%): describe "
                  f"{t['describe_ms']:.1f} ms/frame, train {t['step_ms']:.0f} ms/step of "
                  f"{t['step_patches']:.0f} distinct patches; "
                  f"its own ceiling is {det[-1]['frames'] / t['busy_s']:.1f} frames/s")
        if runs.get("sequential"):
            ratio = _median([r["fps"] for r in det]) / _median([r["fps"] for r in
                                                                 runs["sequential"]])
            print(f"deterministic / sequential: {ratio:.2f}x")
            c = ceiling(runs["sequential"][-1], cnn[(precision, 1)], cnn[(precision, 0)])
            print(f"the CNN's work a frame (the sequential run's counts at the rates above): "
                  f"one process on {c['cores']} threads {c['sequential_ms']:.0f} ms; two "
                  f"processes on one thread each, the learner describing every frame again, "
                  f"spread perfectly over the cores {c['two_process_ms']:.0f} ms: a ceiling of "
                  f"{c['ceiling']:.2f}x (from 1 to {c['cores']} threads describing scales "
                  f"{c['describe_scaling']:.2f}x, a step {c['step_scaling']:.2f}x)")
    for mode, rep in quality.items():
        fast = (runs.get(mode) or [None])[-1]
        if fast and fast.get("metrics") and rep.get("metrics"):
            d_mota = fast["metrics"]["MOTA"] - rep["metrics"]["MOTA"]
            d_idf1 = fast["metrics"]["IDF1"] - rep["metrics"]["IDF1"]
            print(f"{mode}: {precision} minus exact fp32: MOTA {d_mota:+.2f}, IDF1 {d_idf1:+.2f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"cpu": cpu_model(), "precision": precision,
                                         "runs": runs, "cnn": list(cnn.values())}, indent=1)
                             + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
