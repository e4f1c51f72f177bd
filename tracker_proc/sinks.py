"""What a run writes besides its results, from the command line: the annotated video and frames
(:mod:`tracker_proc.draw`) and the plots (:mod:`tracker_proc.plots`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from shared.config import HybridConfig, TrackerConfig

LEARNER_TRACE = "learner_trace.jsonl"  # in --out: the learner's per-frame trace, for --plots


def add_output_args(p: argparse.ArgumentParser) -> None:
    """Flags for annotated output and plots, shared by ``python -m tracker_proc`` and
    ``launch.py``."""
    g = p.add_argument_group("annotated output")
    g.add_argument("--save-video", metavar="PATH.mp4",
                   help="draw each frame's tracks (box, id, trail) and a status line into an "
                        "MP4 (with several sequences: PATH_<sequence>.mp4)")
    g.add_argument("--save-frames", metavar="DIR",
                   help="the same frames as PNG files DIR/000001.png ... (with several "
                        "sequences: DIR/<sequence>/)")
    g.add_argument("--plots", action="store_true",
                   help="write OUT/<sequence>.learning.png (loss, triplets, swaps, match costs) "
                        "and, with ground truth, OUT/<sequence>.metrics.png (needs matplotlib: "
                        "the plots extra)")


def output_flags(args: argparse.Namespace) -> list[str]:
    """The output flags of ``args`` as a command line (``launch.py`` passes them on)."""
    flags: list[str] = []
    if args.save_video:
        flags += ["--save-video", str(Path(args.save_video).resolve())]
    if args.save_frames:
        flags += ["--save-frames", str(Path(args.save_frames).resolve())]
    if args.plots:
        flags.append("--plots")
    return flags


def make_sinks(args: argparse.Namespace, seq, out_dir: Path, several: bool,
               trace: Path | None = None, stream: str | None = None,
               config: TrackerConfig | HybridConfig | None = None) -> list:
    """The sinks the flags ask for, for one sequence ``seq`` (``several``: more than one
    sequence in this run, so file names take the sequence's; ``config``: the tracker's
    rules, which say when a track is reported and when it has ended)."""
    sinks: list = []
    if args.save_video or args.save_frames:
        from tracker_proc.draw import Annotator

        video = Path(args.save_video) if args.save_video else None
        if video and several:
            video = video.with_name(f"{video.stem}_{seq.name}{video.suffix or '.mp4'}")
        frames = Path(args.save_frames) if args.save_frames else None
        if frames and several:
            frames = frames / seq.name
        sinks.append(Annotator(video, frames, fps=seq.info.frame_rate, config=config))
    if args.plots:
        from tracker_proc.plots import PlotSink

        sinks.append(PlotSink(out_dir, seq.name, seq.gt_path, trace, stream))
    return sinks


def preflight(args: argparse.Namespace, log=print) -> None:
    """Fail before any process starts when a requested detector or matplotlib is missing
    (:class:`~tracker_proc.detector.DetectorError`, :class:`~tracker_proc.plots.PlotsUnavailable`);
    fetches the torchvision detector's weights into the cache."""
    if args.plots:
        from tracker_proc.plots import pyplot
        pyplot()
    if (args.video or args.camera is not None) and not args.det:
        from tracker_proc.detector import HogDetector, load_detection_weights
        if args.detector == "hog":
            HogDetector(args.min_person)
        elif args.detector == "torchvision":
            load_detection_weights(args.detector_weights, log=log)
