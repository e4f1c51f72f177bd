"""The paper's comparison as a grid: sequences x models x variants (x extra axes) x seeds.

    python benchmarks/experiments.py --seq DIR [DIR ...] --out DIR [--seeds 0 1 2]
        [--variants pretrained delta easy-positives random-negatives] [--models alexnet3 vgg16]
        [--axis NAME=ARGS ...] [--max-frames N] [--cpus-per-cell C] [--ray-address ADDR]
        [--no-ray]

Every cell is one independent ``launch.py`` run in deterministic mode with its own folder,
``OUT/cells/<sequence>-<hash>/<model>/<variant>[/<axis>]/seed<S>/`` (``<sequence>``: the name
the tracker gives its outputs, ``seqinfo.ini``'s; ``<hash>``: of the sequence's path, so two
folders of one name never share cells). A cell that finished holds a ``DONE`` file (its metrics,
fps and ``launch.py`` arguments) and is not run again while its arguments stay the same (other
``--max-frames``, ``--axis`` flags or ``--cpus-per-cell`` run it again); one that failed holds
``FAILED`` (exit status, the end of its log), is reported, and runs again on the next
invocation. When every cell is done the grid writes ``OUT/table.md`` (mean ± std over seeds of
MOTA, IDF1, HOTA, IDSW and the tracker's fps), ``OUT/cells.csv`` (one row per cell) and, with
matplotlib, ``OUT/bars.png``.

Cells run as Ray tasks (the ``experiments`` extra): on this machine by default, each task
holding ``--cpus-per-cell`` cores (:func:`cell_threads` sets ``launch.py --threads``), or on a
running cluster (``--ray-address``), whose nodes must see ``OUT`` and the sequences at the same
paths. ``--axis`` adds an axis of extra ``launch.py`` flags, e.g. ``--axis paper="--tracker paper"
--axis hybrid="--tracker hybrid"``. ``--no-ray`` runs the cells here, one at a time.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import itertools
import json
import math
import os
import shlex
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tracker_proc.motformat import MotFormatError  # noqa: E402
from tracker_proc.sources.folder import find_sequences, load_sequence  # noqa: E402

VARIANTS: dict[str, list[str]] = {
    "pretrained": ["--no-learning"],
    "delta": [],
    "easy-positives": ["--easy-positives"],
    "random-negatives": ["--random-negatives"],
}
METRICS = ("MOTA", "IDF1", "HOTA", "IDSW")
# Measured on the 2-core development machine (PETS09, 2 DELTA cells of 120 frames): side by side
# on one core each 75 s in all, one after the other on both cores 123 s. A cell's start (imports,
# weights) and the tracker's waits for its learner leave cores idle that another cell fills.
DEFAULT_CPUS_PER_CELL = 1
LOG_TAIL = 2000  # characters of a failed cell's log kept in FAILED


def cell_threads(cpus: int, variant: str) -> int:
    """``launch.py --threads`` for a cell that holds ``cpus`` cores: 0 (launch.py's own split,
    tuned for the whole machine) when it holds them all; else every core for a tracker alone,
    half of them each for a tracker and its learner."""
    if cpus >= (os.cpu_count() or 1):
        return 0
    return cpus if "--no-learning" in VARIANTS[variant] else max(1, cpus // 2)


@dataclass(frozen=True)
class Cell:
    """One run of the grid."""

    seq: str  # the sequence folder
    model: str
    variant: str
    axis: str  # name of the extra flags ("" when there is no axis)
    axis_args: tuple[str, ...]
    seed: int
    max_frames: int | None = None
    seq_name: str = ""  # the name the tracker gives its outputs (seqinfo.ini's); see plan()

    @property
    def name(self) -> str:
        return self.seq_name or Path(self.seq).name

    def folder(self, out: Path) -> Path:
        # The path's hash keeps two sequence folders of one name (a/S, b/S) in their own cells.
        tag = hashlib.sha256(self.seq.encode()).hexdigest()[:8]
        parts = [f"{self.name}-{tag}", self.model, self.variant,
                 *([self.axis] if self.axis else [])]
        return out.joinpath("cells", *parts, f"seed{self.seed}")

    def arguments(self, cpus: int) -> list[str]:
        """The cell's ``launch.py`` arguments but ``--out``: what ``DONE`` records, so a cell
        whose arguments changed (``--max-frames``, ``--axis`` flags, threads) runs again."""
        args = ["--seq", self.seq, "--model", self.model, "--seed", str(self.seed),
                "--mode", "deterministic", "--threads", str(cell_threads(cpus, self.variant)),
                *VARIANTS[self.variant], *self.axis_args]
        if self.max_frames is not None:
            args += ["--max-frames", str(self.max_frames)]
        return args

    def command(self, out_dir: Path, cpus: int) -> list[str]:
        """The cell's ``launch.py`` command line, its torch threads fitted to ``cpus`` cores."""
        return [sys.executable, str(ROOT / "launch.py"), "--out", str(out_dir),
                *self.arguments(cpus)]


@dataclass
class Outcome:
    """What running a cell gave: its metrics, or why it failed."""

    ok: bool
    metrics: dict = field(default_factory=dict)
    fps: float = 0.0
    seconds: float = 0.0
    error: str = ""


def run_cell(cell: Cell, out: Path, cpus: int) -> Outcome:
    """Run ``cell`` (one ``launch.py`` on ``cpus`` cores), write its ``DONE`` or ``FAILED``
    marker, return it."""
    folder = cell.folder(out)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "FAILED").unlink(missing_ok=True)
    (folder / "DONE").unlink(missing_ok=True)  # one made with other arguments: this run replaces it
    t0 = time.monotonic()
    with open(folder / "log.txt", "w") as log:
        rc = subprocess.call(cell.command(folder, cpus), stdout=log, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, cwd=ROOT)
    seconds = time.monotonic() - t0
    run_json = folder / f"{cell.name}.run.json"
    if rc == 0 and run_json.is_file():
        report = json.loads(run_json.read_text())
        outcome = Outcome(True, report.get("metrics") or {}, report.get("fps", 0.0), seconds)
        marker = {**asdict(outcome), "arguments": cell.arguments(cpus)}
        (folder / "DONE").write_text(json.dumps(marker, indent=2) + "\n")
        return outcome
    tail = (folder / "log.txt").read_text(errors="replace")[-LOG_TAIL:]
    outcome = Outcome(False, seconds=seconds, error=f"exit status {rc}: {tail}")
    (folder / "FAILED").write_text(json.dumps(asdict(outcome), indent=2) + "\n")
    return outcome


def done(cell: Cell, out: Path, cpus: int) -> Outcome | None:
    """The cell's finished outcome; None when it has none, or one made with other arguments
    (a ``--max-frames 120`` trial, other ``--axis`` flags) that must not stand for this run."""
    path = cell.folder(out) / "DONE"
    if not path.is_file():
        return None
    marker = json.loads(path.read_text())
    if marker.pop("arguments", None) != cell.arguments(cpus):
        return None
    return Outcome(**marker)


def plan(seqs: list[str], models: list[str], variants: list[str],
         axes: list[tuple[str, tuple[str, ...]]], seeds: list[int],
         max_frames: int | None = None, names: dict[str, str] | None = None) -> list[Cell]:
    """Every cell of the grid, in table order; ``names`` maps a sequence folder to the name the
    tracker gives its outputs (default: the folder's name)."""
    names = names or {}
    return [Cell(s, m, v, a, args, seed, max_frames, names.get(s, ""))
            for s, m, v, (a, args), seed in itertools.product(seqs, models, variants, axes, seeds)]


# ------------------------------------------------------------------ running


def run_local(cells: list[Cell], out: Path, cpus: int, bar) -> dict[Cell, Outcome]:
    results = {}
    for cell in cells:
        results[cell] = run_cell(cell, out, cpus)
        bar.update(1)
        bar.set_postfix_str(f"{cell.name} {cell.variant} seed{cell.seed}", refresh=False)
    return results


def run_ray(cells: list[Cell], out: Path, cpus: int, address: str | None,
            bar) -> dict[Cell, Outcome]:
    import ray

    if address:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    else:
        ray.init(num_cpus=os.cpu_count() or 1, include_dashboard=False, log_to_driver=False)
    try:
        if __name__ != "__main__":  # imported (tests): workers get this module's code by value
            ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
        task = ray.remote(num_cpus=cpus, max_retries=0)(run_cell)
        pending = {task.remote(c, out, cpus): c for c in cells}
        results = {}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            cell = pending.pop(ready[0])
            try:
                results[cell] = ray.get(ready[0])
            except Exception as exc:  # the task itself died (a node lost): the cell failed
                results[cell] = Outcome(False, error=f"{type(exc).__name__}: {exc}")
            bar.update(1)
            bar.set_postfix_str(f"{cell.name} {cell.variant} seed{cell.seed}", refresh=False)
        return results
    finally:
        ray.shutdown()


# ------------------------------------------------------------------ reporting


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for a single value)."""
    n = len(values)
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    return mean, std


def groups(cells: list[Cell], results: dict[Cell, Outcome]) -> list[dict]:
    """One row per (sequence, model, variant, axis): mean and std over its finished seeds."""
    rows = []
    key = lambda c: (c.seq, c.model, c.variant, c.axis)  # noqa: E731
    for k, members in itertools.groupby(cells, key=key):
        members = list(members)
        got = [results[c] for c in members if c in results and results[c].ok]
        if not got:
            continue
        row = dict(zip(("sequence", "model", "variant", "axis"), (members[0].name, *k[1:]),
                       strict=True))
        row["seeds"] = len(got)
        for m in METRICS:
            row[m] = mean_std([float(o.metrics.get(m, float("nan"))) for o in got])
        row["fps"] = mean_std([o.fps for o in got])
        rows.append(row)
    return rows


def markdown(rows: list[dict]) -> str:
    axis = any(r["axis"] for r in rows)
    head = ["sequence", "model", "variant", *(["axis"] if axis else []), *METRICS, "fps",
            "seeds"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["sequence"], r["model"], r["variant"], *([r["axis"]] if axis else [])]
        for m in (*METRICS, "fps"):
            mean, std = r[m]
            cells.append(f"{mean:.0f} ± {std:.0f}" if m == "IDSW" else f"{mean:.1f} ± {std:.1f}")
        cells.append(str(r["seeds"]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_csv(path: Path, cells: list[Cell], results: dict[Cell, Outcome]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["sequence", "model", "variant", "axis", "seed", "ok", *METRICS, "fps",
                    "seconds"])
        for c in cells:
            o = results.get(c)
            if o is None:
                continue
            w.writerow([c.name, c.model, c.variant, c.axis, c.seed, int(o.ok),
                        *(o.metrics.get(m, "") for m in METRICS), round(o.fps, 3),
                        round(o.seconds, 1)])


def bar_plot(path: Path, rows: list[dict]) -> str | None:
    """MOTA, IDF1 and HOTA per row with ±std error bars; None when written, else why not
    (matplotlib missing, or no finite value: every cell failed, or no sequence has ground
    truth)."""
    tops = [r[m][0] + r[m][1] for r in rows for m in ("MOTA", "IDF1", "HOTA")]
    tops = [t for t in tops if math.isfinite(t)]
    if not tops:
        return "no finished cell has MOTA, IDF1 or HOTA (failed, or no gt)"
    try:
        from tracker_proc.sinks.plots import PlotsUnavailable, pyplot
        plt = pyplot()
    except PlotsUnavailable:
        return "matplotlib missing"
    import numpy as np

    labels = ["\n".join(filter(None, (r["sequence"], r["model"], r["variant"], r["axis"])))
              for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(rows)), 4))
    for i, m in enumerate(("MOTA", "IDF1", "HOTA")):
        ax.bar(x + (i - 1) * 0.27, [r[m][0] for r in rows], 0.27,
               yerr=[r[m][1] for r in rows], capsize=3, label=m)
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_ylabel("%")
    ax.set_ylim(0, 1.2 * max(tops) if max(tops) > 0 else 1.0)
    ax.legend(loc="upper center", ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return None


# ------------------------------------------------------------------ command line


def parse_axis(text: str) -> tuple[str, tuple[str, ...]]:
    name, sep, flags = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"--axis {text!r}: expected NAME=FLAGS")
    return name, tuple(shlex.split(flags))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="benchmarks/experiments.py",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--seq", nargs="+", required=True, metavar="DIR",
                   help="sequence folder(s) or folder(s) of sequences")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--models", nargs="+", default=["alexnet3"], choices=["alexnet3", "vgg16"])
    p.add_argument("--axis", action="append", type=parse_axis, default=[], metavar="NAME=FLAGS",
                   help="one value of an extra axis: NAME and the launch.py flags it adds")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--cpus-per-cell", type=int, default=None,
                   help=f"cores per cell, and launch.py --threads (default "
                        f"{DEFAULT_CPUS_PER_CELL}, at most the machine's)")
    p.add_argument("--ray-address", help="a running Ray cluster (default: a local one)")
    p.add_argument("--no-ray", action="store_true", help="run the cells here, one at a time")
    p.add_argument("--progress", action="store_true", default=None,
                   help="show the grid's bar even when not on a terminal")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from tqdm import tqdm

    try:  # the tracker names its outputs after seqinfo.ini's name, not the folder's
        seqs = [str(s.resolve()) for s in find_sequences(args.seq)]
        names = {s: load_sequence(s).name for s in seqs}
    except MotFormatError as exc:
        print(f"[experiments] error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    cells = plan(seqs, args.models, args.variants, args.axis or [("", ())], args.seeds,
                 args.max_frames, names)
    cpus = max(1, min(args.cpus_per_cell or DEFAULT_CPUS_PER_CELL, os.cpu_count() or 1))
    results = {c: o for c in cells if (o := done(c, out, cpus)) is not None}
    todo = [c for c in cells if c not in results]
    print(f"[experiments] {len(cells)} cells: {len(results)} done, {len(todo)} to run"
          + ("" if args.no_ray or not todo else f" on Ray, {cpus} cores each"), file=sys.stderr)
    t0 = time.monotonic()
    if todo:
        if not args.no_ray:
            try:
                import ray  # noqa: F401
            except ImportError:
                print("[experiments] error: Ray is not installed: pip install "
                      "'delta-tracking[experiments]' (or pip install ray), or give --no-ray",
                      file=sys.stderr)
                return 2
        with tqdm(total=len(todo), desc="grid", unit="cell",
                  disable=None if args.progress is None else False) as bar:
            if args.no_ray:
                results.update(run_local(todo, out, cpus, bar))
            else:
                results.update(run_ray(todo, out, cpus, args.ray_address, bar))
    failed = [c for c in cells if not results[c].ok]
    for c in failed:
        print(f"[experiments] FAILED {c.folder(out)} ({results[c].error[:300].strip()}); "
              "it runs again on the next invocation", file=sys.stderr)
    rows = groups(cells, results)
    table = markdown(rows)
    (out / "table.md").write_text(table)
    write_csv(out / "cells.csv", cells, results)
    no_plot = bar_plot(out / "bars.png", rows)
    print(table, end="")
    print(f"[experiments] {len(todo)} cells run in {time.monotonic() - t0:.0f} s; "
          f"{out / 'table.md'}, {out / 'cells.csv'}"
          + (f" (no bars.png: {no_plot})" if no_plot else f", {out / 'bars.png'}"),
          file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
