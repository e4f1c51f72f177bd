"""Cross-check ``tracker_proc.metrics`` against TrackEval (MotChallenge2DBox, BENCHMARK='MOT15').

Lays the ground truth and each result file out the way TrackEval wants them in a temporary
folder::

    gt/mot_challenge/MOT15-train/SEQ/gt/gt.txt + seqinfo.ini
    gt/mot_challenge/seqmaps/MOT15-train.txt
    trackers/mot_challenge/MOT15-train/CASE/data/SEQ.txt

runs TrackEval on them (in-process if ``trackeval`` imports, else through the interpreter
given by ``--trackeval-python``, which keeps TrackEval and its opencv/pycocotools out of the
project's environment), runs :func:`tracker_proc.metrics.evaluate_files` on the same files, and
prints both with their differences.

Exit status 1 when any percentage (MOTA, MOTP, IDF1, HOTA, ...) differs by 0.005 or more, or
any count differs; 2 on a usage or TrackEval error.

Examples
--------
Self-made cases built from a sequence's gt and det (nothing is written into the repo)::

    python benchmarks/check_metrics_vs_trackeval.py --seq /work/shared/data/PETS09-S2L1 \\
        --synthetic --trackeval-python /tmp/te_venv/bin/python

A tracker's own output::

    python benchmarks/check_metrics_vs_trackeval.py --gt gt.txt --res out.txt \\
        --trackeval-python /tmp/te_venv/bin/python
"""

from __future__ import annotations

import argparse
import configparser
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tracker_proc.metrics import evaluate_files
from tracker_proc.motformat import read_mot_file, write_results

TOL = 0.005
KEY_METRICS = ("HOTA", "MOTA", "MOTP", "IDF1")
PERCENT_KEYS = ("HOTA", "DetA", "AssA", "LocA", "DetRe", "DetPr", "AssRe", "AssPr",
                "MOTA", "MOTP", "MODA", "sMOTA", "CLR_Re", "CLR_Pr", "MTR", "PTR", "MLR",
                "IDF1", "IDR", "IDP")
COUNT_KEYS = ("TP", "FP", "FN", "IDSW", "MT", "PT", "ML", "Frag", "IDTP", "IDFP", "IDFN",
              "Dets", "GT_Dets", "IDs", "GT_IDs")

# Runs under the TrackEval interpreter: argv[1] is a JSON list of jobs, argv[2] the output.
TRACKEVAL_RUNNER = r"""
import contextlib, io, json, sys
import numpy as np
import trackeval

jobs = json.load(open(sys.argv[1]))
ev_cfg = trackeval.Evaluator.get_default_eval_config()
ev_cfg.update(USE_PARALLEL=False, PRINT_RESULTS=False, PRINT_CONFIG=False,
              TIME_PROGRESS=False, OUTPUT_SUMMARY=False, OUTPUT_DETAILED=False,
              PLOT_CURVES=False, LOG_ON_ERROR=None, BREAK_ON_ERROR=True)
mcfg = {"THRESHOLD": 0.5, "PRINT_CONFIG": False}
try:
    metrics = [trackeval.metrics.HOTA(), trackeval.metrics.CLEAR(mcfg),
               trackeval.metrics.Identity(mcfg)]
except TypeError:  # upstream TrackEval versions whose metrics take no config
    metrics = [trackeval.metrics.HOTA(), trackeval.metrics.CLEAR(),
               trackeval.metrics.Identity()]
results = []
for job in jobs:
    ds_cfg = trackeval.datasets.MotChallenge2DBox.get_default_dataset_config()
    ds_cfg.update(GT_FOLDER=job["gt_folder"], TRACKERS_FOLDER=job["trackers_folder"],
                  OUTPUT_FOLDER=job["output_folder"], TRACKERS_TO_EVAL=job["trackers"],
                  BENCHMARK="MOT15", SPLIT_TO_EVAL="train", SEQMAP_FILE=job["seqmap"],
                  DO_PREPROC=True, PRINT_CONFIG=False)
    with contextlib.redirect_stdout(io.StringIO()):
        dataset = trackeval.datasets.MotChallenge2DBox(ds_cfg)
        out, msg = trackeval.Evaluator(ev_cfg).evaluate([dataset], metrics)
    result = {}
    for name in job["trackers"]:
        r = out["MotChallenge2DBox"][name]["COMBINED_SEQ"]["pedestrian"]
        flat = {}
        for metric in ("HOTA", "CLEAR", "Identity", "Count"):
            for key, val in r[metric].items():
                arr = np.asarray(val, dtype=float)
                flat[key] = float(arr.mean()) if arr.ndim else float(arr)
        result[name] = flat
    results.append(result)
with open(sys.argv[2], "w") as fh:
    json.dump(results, fh)
"""

# TrackEval field -> our key; fractions are scaled to percentages.
TE_RENAME = {"CLR_TP": "TP", "CLR_FP": "FP", "CLR_FN": "FN"}


# --------------------------------------------------------------------------- synthetic cases


def greedy_link(det: np.ndarray, iou_min: float = 0.3, max_gap: int = 3,
                min_score: float = 0.5) -> list[tuple[int, int, float, float, float, float]]:
    """Give detections ids with a greedy frame-to-frame IoU linker.

    Each frame, (track, detection) pairs are taken in order of decreasing IoU against the
    track's last box while the IoU is at least ``iou_min``; tracks unseen for more than
    ``max_gap`` frames are dropped; unmatched detections start new ids.

    Parameters
    ----------
    det : np.ndarray
        ``(N, 10)`` detection rows (``frame, -1, x, y, w, h, score, ...``).
    iou_min : float
        Smallest IoU that links a detection to a track.
    max_gap : int
        Frames a track may go unmatched before it is closed.
    min_score : float
        Detections scoring below this are discarded.

    Returns
    -------
    list of tuple
        ``(frame, id, x, y, w, h)`` rows.
    """
    from tracker_proc.boxes import box_iou

    det = det[det[:, 6] >= min_score]
    rows: list[tuple[int, int, float, float, float, float]] = []
    tracks: dict[int, tuple[int, np.ndarray]] = {}  # id -> (last frame, last box)
    next_id = 1
    for frame in np.unique(det[:, 0]).astype(int):
        boxes = det[det[:, 0] == frame][:, 2:6]
        tracks = {k: v for k, v in tracks.items() if frame - v[0] <= max_gap}
        ids = list(tracks)
        assigned: dict[int, int] = {}
        if ids:
            iou = box_iou(np.stack([tracks[k][1] for k in ids]), boxes)
            for flat in np.argsort(-iou, axis=None, kind="stable"):
                ti, di = np.unravel_index(flat, iou.shape)
                if iou[ti, di] < iou_min:
                    break
                if ids[ti] in assigned.values() or di in assigned:
                    continue
                assigned[int(di)] = ids[ti]
        for di, box in enumerate(boxes):
            tid = assigned.get(di)
            if tid is None:
                tid, next_id = next_id, next_id + 1
            tracks[tid] = (frame, box)
            rows.append((int(frame), tid, *map(float, box)))
    return rows


def _gt_rows(gt: np.ndarray) -> np.ndarray:
    return gt[gt[:, 6] != 0][:, :6].copy()


def noisy_gt(gt: np.ndarray, seed: int = 0) -> list[tuple]:
    """Ground truth corrupted the way a tracker would corrupt it.

    Gaussian box jitter, 10% of rows dropped, two id swaps half-way through, a short-lived
    fragment id, false positives, and the gt's flag-0 boxes reported as if they were people.
    """
    rng = np.random.default_rng(seed)
    rows = _gt_rows(gt)
    rows[:, 2:4] += rng.normal(0.0, 0.08, (len(rows), 2)) * rows[:, 4:6]
    rows[:, 4:6] *= np.exp(rng.normal(0.0, 0.05, (len(rows), 2)))
    rows = rows[rng.random(len(rows)) > 0.10]
    ids = np.unique(rows[:, 1])
    mid = np.median(rows[:, 0])
    for a, b in ((ids[0], ids[1]), (ids[2], ids[3])):
        late = rows[:, 0] > mid
        ma, mb = late & (rows[:, 1] == a), late & (rows[:, 1] == b)
        rows[ma, 1], rows[mb, 1] = b, a
    frag = (rows[:, 1] == ids[4]) & (rows[:, 0] % 50 < 10)
    rows[frag, 1] = 9000
    fp = rows[rng.choice(len(rows), len(rows) // 20, replace=False)].copy()
    fp[:, 2] += rng.uniform(60, 200, len(fp))
    fp[:, 1] = 5000 + np.arange(len(fp)) // 7
    ignored = gt[gt[:, 6] == 0][:, :6]
    ignored[:, 1] += 7000
    out = np.concatenate([rows, fp, ignored])
    # Keep ids unique per frame (the fp ids are shared by at most 7 rows, maybe in one frame).
    keys = out[:, 0] * 1e5 + out[:, 1]
    _, first = np.unique(keys, return_index=True)
    return [tuple(r) for r in out[np.sort(first)]]


def half_overlap(gt: np.ndarray) -> list[tuple]:
    """Every other frame shifts each box right by a third of its width (IoU right at 0.5)."""
    rows = _gt_rows(gt)
    odd = rows[:, 0] % 2 == 1
    rows[odd, 2] += rows[odd, 4] / 3.0
    return [tuple(r) for r in rows]


def duplicated(gt: np.ndarray) -> list[tuple]:
    """Each gt box reported twice under two ids that trade places every 20 frames (ties)."""
    rows = _gt_rows(gt)
    twin = rows.copy()
    flip = (rows[:, 0] // 20) % 2 == 1
    twin[:, 1] += 1000
    rows[flip, 1], twin[flip, 1] = twin[flip, 1], rows[flip, 1].copy()
    return [tuple(r) for r in np.concatenate([rows, twin])]


def synthetic_cases(gt_path: Path, det_path: Path | None, folder: Path) -> dict[str, Path]:
    """Write the self-made result files into ``folder``; returns case name -> file."""
    gt = read_mot_file(gt_path)
    cases: dict[str, list] = {
        "perfect": [tuple(r) for r in _gt_rows(gt)],
        "noisy_gt": noisy_gt(gt),
        "half_overlap": half_overlap(gt),
        "duplicated": duplicated(gt),
        "empty": [],
    }
    if det_path is not None and det_path.is_file():
        cases["det_greedy_linker"] = greedy_link(read_mot_file(det_path))
    out = {}
    for name, rows in cases.items():
        path = folder / f"{name}.txt"
        write_results(path, rows)
        out[name] = path
    return out


# --------------------------------------------------------------------------- TrackEval


def _seq_length(gt_path: Path, res_paths: list[Path]) -> int:
    frames = [1]
    for p in [gt_path, *res_paths]:
        arr = read_mot_file(p)
        if len(arr):
            frames.append(int(arr[:, 0].max()))
    return max(frames)


def layout(root: Path, seq: str, gt_path: Path, seqinfo: Path | None,
           results: dict[str, Path], seq_length: int) -> dict:
    """Build TrackEval's folder layout under ``root``; returns the runner's job."""
    gt_folder = root / "gt" / "mot_challenge"
    seq_dir = gt_folder / "MOT15-train" / seq
    (seq_dir / "gt").mkdir(parents=True)
    shutil.copyfile(gt_path, seq_dir / "gt" / "gt.txt")
    ini = configparser.ConfigParser()
    ini.optionxform = str  # keep camelCase keys
    if seqinfo is not None and seqinfo.is_file():
        ini.read(seqinfo)
    if "Sequence" not in ini:
        ini["Sequence"] = {}
    ini["Sequence"]["name"] = seq
    ini["Sequence"]["seqLength"] = str(max(seq_length, int(ini["Sequence"].get("seqLength", 0))))
    with open(seq_dir / "seqinfo.ini", "w") as fh:
        ini.write(fh)
    seqmap = gt_folder / "seqmaps" / "MOT15-train.txt"
    seqmap.parent.mkdir(parents=True)
    seqmap.write_text(f"name\n{seq}\n")
    trackers = root / "trackers" / "mot_challenge"
    for name, path in results.items():
        data = trackers / "MOT15-train" / name / "data"
        data.mkdir(parents=True)
        shutil.copyfile(path, data / f"{seq}.txt")
    return {"gt_folder": str(gt_folder), "trackers_folder": str(trackers),
            "output_folder": str(root / "out"), "trackers": list(results),
            "seqmap": str(seqmap)}


def run_trackeval(jobs: list[dict], python: str | None,
                  work: Path) -> list[dict[str, dict[str, float]]]:
    """TrackEval's COMBINED_SEQ figures per job and tracker, in our key names and units."""
    job_json, out_json = work / "trackeval_jobs.json", work / "trackeval_out.json"
    job_json.write_text(json.dumps(jobs))
    if python is None:
        try:
            import trackeval  # noqa: F401
        except ImportError:
            sys.exit("trackeval is not importable here; pass --trackeval-python PY")
        python = sys.executable
    proc = subprocess.run([python, "-c", TRACKEVAL_RUNNER, str(job_json), str(out_json)],
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-4000:])
        sys.exit(2)
    converted = []
    for raw in json.loads(out_json.read_text()):
        per_tracker = {}
        for name, fields in raw.items():
            conv = {}
            for key, val in fields.items():
                key = TE_RENAME.get(key, key)
                if key in PERCENT_KEYS:
                    conv[key] = 100.0 * val
                elif key in COUNT_KEYS:
                    conv[key] = round(val)
            per_tracker[name] = conv
        converted.append(per_tracker)
    return converted


# --------------------------------------------------------------------------- fuzz


def fuzz_case(rng: np.random.Generator, folder: Path) -> tuple[Path, Path]:
    """A small random gt/result pair on an integer grid, written under ``folder``.

    Integer coordinates and a handful of box sizes make exact IoU ties, IoU right at 0.5,
    identical boxes, frames with only gt or only results, flag-0 rows and id gaps common:
    the places where tie-breaking and epsilons decide the outcome.
    """
    n_frames = int(rng.integers(1, 25))
    n_gt, n_tr = int(rng.integers(0, 7)), int(rng.integers(0, 9))
    sizes = np.array([[2, 2], [3, 3], [4, 2], [2, 4], [4, 4], [6, 3]], dtype=float)

    def rows_for(n_ids: int, id_base: int, gt: bool) -> np.ndarray:
        out = []
        ids = id_base + rng.choice(40, n_ids, replace=False)
        for tid in ids:
            life = rng.random() < 0.7
            pos = rng.integers(0, 10, 2).astype(float)
            size = sizes[rng.integers(len(sizes))]
            for f in range(1, n_frames + 1):
                if rng.random() < (0.2 if life else 0.6):
                    continue
                pos = np.clip(pos + rng.integers(-1, 2, 2), 0, 12)
                flag = float(rng.random() > 0.15) if gt else 1.0
                out.append([f, tid, *pos, *size, flag, 1 if gt else -1, -1, -1])
        return np.asarray(out, dtype=float).reshape(-1, 10)

    gt = rows_for(n_gt, 1, True)
    res = rows_for(n_tr, 100, False)
    if len(gt) and rng.random() < 0.5:  # copy some gt boxes into the results, maybe jittered
        take = gt[rng.random(len(gt)) < 0.5].copy()
        take[:, 1] += 500 + rng.integers(0, 2, len(take)) * 17
        take[:, 2:4] += rng.integers(-1, 2, (len(take), 2))
        take[:, 6:] = [1, -1, -1, -1]
        res = np.concatenate([res, take])
    keys = res[:, 0] * 1e4 + res[:, 1]
    res = res[np.sort(np.unique(keys, return_index=True)[1])] if len(res) else res
    gt_path, res_path = folder / "gt.txt", folder / "res.txt"
    with open(gt_path, "w") as fh:
        for r in gt:
            fh.write(f"{int(r[0])},{int(r[1])},{r[2]:g},{r[3]:g},{r[4]:g},{r[5]:g},"
                     f"{int(r[6])},1,-1,-1\n")
    write_results(res_path, [tuple(r[:6]) for r in res])
    return gt_path, res_path


# --------------------------------------------------------------------------- report


def compare(name: str, ours: dict, theirs: dict) -> tuple[bool, float, list[str]]:
    """Whether one case agrees, its largest percentage difference, and its table lines."""
    lines = [f"== {name}", f"{'metric':<8} {'ours':>14} {'TrackEval':>14} {'diff':>10}"]
    ok = True
    worst = 0.0
    for key in PERCENT_KEYS + COUNT_KEYS:
        a, b = ours[key], theirs[key]
        diff = a - b
        bad = abs(diff) >= TOL if key in PERCENT_KEYS else a != b
        ok &= not bad
        if key in PERCENT_KEYS:
            worst = max(worst, abs(diff))
        if key in PERCENT_KEYS:
            lines.append(f"{key:<8} {a:>14.4f} {b:>14.4f} {diff:>10.2e}{'  <-- MISMATCH' * bad}")
        else:
            lines.append(f"{key:<8} {a:>14d} {b:>14d} {diff:>10d}{'  <-- MISMATCH' * bad}")
    return ok, worst, lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--seq", type=Path, help="sequence folder with gt/gt.txt and seqinfo.ini")
    src.add_argument("--gt", type=Path, help="ground-truth file")
    ap.add_argument("--res", type=Path, action="append", default=[],
                    help="result file to check (repeatable)")
    ap.add_argument("--synthetic", action="store_true",
                    help="also check self-made cases built from the gt (and det/det.txt)")
    ap.add_argument("--fuzz", type=int, default=0, metavar="N",
                    help="also check N small random gt/result pairs (tie and epsilon cases)")
    ap.add_argument("--seed", type=int, default=0, help="seed for --fuzz")
    ap.add_argument("--trackeval-python", default=None,
                    help="interpreter that can import trackeval (default: this one)")
    ap.add_argument("--keep", type=Path, default=None,
                    help="keep the generated files and TrackEval layout in this folder")
    ap.add_argument("--quiet", action="store_true", help="print only the summary table")
    args = ap.parse_args(argv)

    gt_path: Path | None = None
    seqinfo: Path | None = None
    det_path: Path | None = None
    seq = "SEQ-01"
    if args.seq is not None:
        gt_path, seqinfo = args.seq / "gt" / "gt.txt", args.seq / "seqinfo.ini"
        det_path = args.seq / "det" / "det.txt"
        seq = args.seq.resolve().name
        if seqinfo.is_file():
            ini = configparser.ConfigParser()
            ini.read(seqinfo)
            seq = ini["Sequence"].get("name", seq)
    elif args.gt is not None:
        gt_path = args.gt
    if gt_path is not None and not gt_path.is_file():
        ap.error(f"{gt_path}: no such file")
    if gt_path is None and (args.res or args.synthetic):
        ap.error("--res and --synthetic need --seq or --gt")
    if not (args.res or args.synthetic or args.fuzz):
        ap.error("nothing to check: give --res FILE, --synthetic and/or --fuzz N")

    tmp = tempfile.TemporaryDirectory(prefix="metrics_check_")
    work = Path(tmp.name) if args.keep is None else args.keep
    work.mkdir(parents=True, exist_ok=True)

    # (case name, gt file, result file, job index); one TrackEval job per ground truth.
    cases: list[tuple[str, Path, Path, int]] = []
    jobs: list[dict] = []
    if gt_path is not None:
        results: dict[str, Path] = {f"res{i}_{p.stem}": p for i, p in enumerate(args.res)}
        if args.synthetic:
            gen = work / "cases"
            gen.mkdir(exist_ok=True)
            results.update(synthetic_cases(gt_path, det_path, gen))
        jobs.append(layout(work / "trackeval" / "main", seq, gt_path, seqinfo, results,
                           _seq_length(gt_path, list(results.values()))))
        cases += [(name, gt_path, path, 0) for name, path in results.items()]
    rng = np.random.default_rng(args.seed)
    for k in range(args.fuzz):
        folder = work / "fuzz" / f"{k:04d}"
        folder.mkdir(parents=True, exist_ok=True)
        fgt, fres = fuzz_case(rng, folder)
        name = f"fuzz{k:04d}"
        jobs.append(layout(work / "trackeval" / name, "FUZZ-01", fgt, None, {name: fres},
                           _seq_length(fgt, [fres])))
        cases.append((name, fgt, fres, len(jobs) - 1))

    theirs = run_trackeval(jobs, args.trackeval_python, work)

    n_ok = {"named": 0, "fuzz": 0}
    n_all = {"named": 0, "fuzz": 0}
    worst = 0.0
    summary = [f"{'case':<24} " + " ".join(f"{k + ' ours/TE':>22}" for k in KEY_METRICS)
               + f" {'IDSW':>11} {'FP':>11} {'FN':>11}  agree"]
    for name, case_gt, case_res, job in cases:
        ours = evaluate_files(case_gt, case_res)
        t = theirs[job][name]
        ok, case_worst, lines = compare(name, ours, t)
        is_fuzz = name.startswith("fuzz")
        kind = "fuzz" if is_fuzz else "named"
        n_ok[kind] += ok
        n_all[kind] += 1
        worst = max(worst, case_worst)
        if not ok or not (args.quiet or is_fuzz):
            print("\n".join(lines) + "\n")
        if not ok or not is_fuzz:
            summary.append(f"{name:<24} "
                           + " ".join(f"{ours[k]:>10.3f}/{t[k]:<11.3f}" for k in KEY_METRICS)
                           + " ".join(f" {ours[k]:>5d}/{t[k]:<5d}" for k in ("IDSW", "FP", "FN"))
                           + f"  {'yes' if ok else 'NO'}")
    print("\n".join(summary))
    if args.fuzz:
        print(f"fuzz: {n_ok['fuzz']}/{n_all['fuzz']} random cases agree (seed {args.seed})")
    all_ok = n_ok == n_all
    print(f"\n{'ALL AGREE' if all_ok else 'DISAGREEMENT'}: "
          f"{n_ok['named'] + n_ok['fuzz']}/{len(cases)} cases; largest percentage difference "
          f"{worst:.2e} (tolerance {TOL}; counts must be equal)")
    tmp.cleanup()
    return 0 if all_ok else 1


if __name__ == "__main__":
    sys.exit(main())
