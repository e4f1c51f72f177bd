"""What the learner did, as pictures: ``<seq>.learning.png`` and, with ground truth,
``<seq>.metrics.png``. matplotlib (the ``plots`` extra) with its non-interactive Agg backend.

``learning.png``: the triplet loss of every optimisation step; the triplets mined from each frame
(from the learner's trace, ``learner_proc --trace``); the weight swaps the tracker made, against
the frame (the last one's model version marked); and the distribution of the cosine costs of
the tracker's matches over the first and the last fifth of the sequence (a descriptor that
learns pulls the costs of true matches down).

``metrics.png``: MOTA, IDF1 and HOTA of each tenth of the sequence (the results and ground truth
cut to its frames), and the whole sequence's scores.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from tracker_proc.metrics import evaluate
from tracker_proc.motformat import read_mot_file

WINDOWS = 10  # metrics.png: the sequence cut into tenths
COST_SHARE = 0.2  # learning.png: costs of the first and the last fifth of the frames


class PlotsUnavailable(RuntimeError):
    """matplotlib is not installed."""


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend, or :class:`PlotsUnavailable` saying how to get
    it."""
    try:
        import matplotlib
    except ImportError as exc:
        raise PlotsUnavailable(
            "--plots needs matplotlib: pip install 'delta-tracking[plots]' "
            "(or pip install matplotlib)") from exc
    matplotlib.use("Agg")  # no display needed, and never a window
    import matplotlib.pyplot as plt
    return plt


def read_trace(path: Path | None, seq: str, stream: str | None = None) -> dict[int, int]:
    """Triplets per frame of ``seq`` from a learner trace (JSON lines); empty when absent."""
    out: dict[int, int] = {}
    if path is None or not Path(path).is_file():
        return out
    for line in Path(path).read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:  # a learner killed mid-line leaves a torn last line
            continue
        if rec.get("seq") == seq and (stream is None or rec.get("stream") == stream):
            out[int(rec["frame"])] = int(rec["triplets"])
    return out


def cost_split(costs: dict[int, np.ndarray], share: float = COST_SHARE,
               ) -> tuple[np.ndarray, np.ndarray]:
    """The match costs of the first and of the last ``share`` of the frames."""
    frames = sorted(costs)
    if not frames:
        return np.zeros(0), np.zeros(0)
    k = max(1, round(len(frames) * share))
    first = [costs[f] for f in frames[:k]]
    last = [costs[f] for f in frames[-k:]]
    return np.concatenate(first or [np.zeros(0)]), np.concatenate(last or [np.zeros(0)])


def window_metrics(gt: np.ndarray, res: np.ndarray, frames: int, windows: int = WINDOWS,
                   ) -> list[tuple[int, int, dict]]:
    """:func:`evaluate` on each of ``windows`` equal runs of frames: ``(first, last, metrics)``."""
    edges = np.linspace(0, frames, min(windows, max(frames, 1)) + 1).round().astype(int)
    out = []
    for lo, hi in itertools.pairwise(edges):
        if hi <= lo:
            continue
        g = gt[(gt[:, 0] > lo) & (gt[:, 0] <= hi)]
        r = res[(res[:, 0] > lo) & (res[:, 0] <= hi)]
        out.append((int(lo) + 1, int(hi), evaluate(g, r)))
    return out


def learning_figure(report: dict, costs: dict[int, np.ndarray], triplets: dict[int, int],
                    path: Path) -> None:
    """Write ``learning.png`` for one sequence's ``run.json`` dict ``report``."""
    plt = pyplot()
    fig, ax = plt.subplots(2, 2, figsize=(11, 7.5))
    learner = report.get("learner") or {}
    losses = learner.get("losses") or []
    a = ax[0, 0]
    if losses:
        a.plot(np.arange(1, len(losses) + 1), losses, ".-", lw=1, ms=3)
    else:
        a.text(0.5, 0.5, "no optimisation steps", ha="center", va="center",
               transform=a.transAxes)
    a.set(title="triplet loss per optimisation step", xlabel="step", ylabel="loss")
    a = ax[0, 1]
    if triplets:
        f = np.array(sorted(triplets))
        n = np.array([triplets[i] for i in f])
        a.bar(f, n, width=1.0, color="tab:green", alpha=0.6, label="per frame")
        b = a.twinx()
        b.plot(f, np.cumsum(n), color="tab:green", lw=1.5, label="cumulative")
        b.set_ylabel("cumulative")
    else:
        a.text(0.5, 0.5, "no learner trace" if not learner else "no triplets",
               ha="center", va="center", transform=a.transAxes)
    a.set(title="triplets mined per frame", xlabel="frame", ylabel="triplets")
    a = ax[1, 0]
    swaps = [s for s in report.get("swaps") or [] if s["version"] > 0]  # not the reset
    frames = [1, *(s["frame"] for s in swaps), max(1, report.get("frames", 0))]
    counts = list(range(len(swaps) + 1))
    a.step(frames, [*counts, counts[-1]], where="post")
    if swaps:
        a.plot(frames[1:-1], counts[1:], "|", ms=8, color="tab:red")
        a.annotate(f"v{swaps[-1]['version']}", (frames[-2], counts[-1]), fontsize=8,
                   xytext=(3, 3), textcoords="offset points")
    a.set(title=f"weight swaps over time ({len(swaps)})", xlabel="frame",
          ylabel="swaps so far")
    a = ax[1, 1]
    first, last = cost_split(costs)
    bins = np.linspace(0, max(0.6, float(max(first.max(initial=0), last.max(initial=0)))), 31)
    if len(first):
        a.hist(first, bins=bins, alpha=0.5, density=True,
               label=f"first {COST_SHARE:.0%} of frames (median {np.median(first):.3f})")
    if len(last):
        a.hist(last, bins=bins, alpha=0.5, density=True,
               label=f"last {COST_SHARE:.0%} of frames (median {np.median(last):.3f})")
    if len(first) or len(last):
        a.legend(fontsize=8)
    a.set(title="cosine cost of the matches made", xlabel="cosine distance",
          ylabel="density")
    fig.suptitle(f"{report.get('sequence', '')}: {report.get('frames', 0)} frames, "
                 f"{learner.get('triplets', 0)} triplets, {learner.get('batches', 0)} steps")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def metrics_figure(report: dict, gt_path: Path, res_path: Path, path: Path) -> None:
    """Write ``metrics.png``: scores per tenth of the sequence, and over all of it."""
    plt = pyplot()
    gt = read_mot_file(gt_path)
    res = read_mot_file(res_path)
    frames = int(report.get("frames", 0))
    gt = gt[gt[:, 0] <= frames]
    parts = window_metrics(gt, res, frames)
    fig, ax = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [2, 1]})
    mids = [(lo + hi) / 2 for lo, hi, _ in parts]
    for key in ("MOTA", "IDF1", "HOTA"):
        ax[0].plot(mids, [m[key] for _, _, m in parts], "o-", label=key)
    ax[0].set(title=f"per tenth of the sequence ({len(parts)} windows)", xlabel="frame",
              ylabel="%")
    ax[0].legend()
    total = report.get("metrics") or evaluate(gt, res)
    keys = ("MOTA", "MOTP", "IDF1", "HOTA", "DetA", "AssA")
    ax[1].bar(keys, [total[k] for k in keys], color="tab:blue")
    for i, k in enumerate(keys):
        ax[1].text(i, total[k], f"{total[k]:.1f}", ha="center", va="bottom", fontsize=8)
    ax[1].set(title=f"whole sequence (IDSW {total['IDSW']})", ylabel="%")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


class PlotSink:
    """A sink of :func:`tracker_proc.run.track_sequence`: keeps each frame's match costs and,
    when the sequence is done, writes its plots next to its results.

    Parameters
    ----------
    out_dir : where the results go
    seq : the sequence's name
    gt_path : its ground truth, if any
    trace : the learner's trace file, if any
    stream : this tracker's stream id in the trace
    """

    def __init__(self, out_dir: Path, seq: str, gt_path: Path | None = None,
                 trace: Path | None = None, stream: str | None = None) -> None:
        pyplot()  # fail before tracking, not after
        self.out_dir, self.seq, self.gt_path = Path(out_dir), seq, gt_path
        self.trace, self.stream = trace, stream
        self.costs: dict[int, np.ndarray] = {}
        self.written: list[Path] = []

    def on_frame(self, view) -> None:
        self.costs[view.frame] = np.asarray(view.costs, dtype=np.float64)

    def close(self, report) -> None:
        if report is None:
            return
        rep = asdict(report) if not isinstance(report, dict) else report
        path = self.out_dir / f"{self.seq}.learning.png"
        learning_figure(rep, self.costs, read_trace(self.trace, self.seq, self.stream), path)
        self.written = [path]
        if self.gt_path is not None and rep.get("results") and not rep.get("metrics_error"):
            path = self.out_dir / f"{self.seq}.metrics.png"
            metrics_figure(rep, self.gt_path, Path(rep["results"]), path)
            self.written.append(path)

