"""The tracker's command line: the flags ``python -m tracker_proc`` and ``launch.py`` share,
what they mean as objects (the rules of :mod:`tracker_proc.trackers`, the sources of
:mod:`tracker_proc.sources`, the sinks of :mod:`tracker_proc.sinks`), and the same flags as a
command line again (``launch.py`` hands them to the tracker process)."""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from shared.archs import ARCHS
from shared.config import HybridConfig, TrackerConfig
from shared.runtime import PRECISIONS
from tracker_proc.sources import Source
from tracker_proc.sources.detectors import DETECTORS

if TYPE_CHECKING:
    from tracker_proc.sinks import Sink

LEARNER_TRACE = "learner_trace.jsonl"  # in --out: the learner's per-frame trace, for --plots


# ------------------------------------------------------------------ rules


def add_tracker_args(p: argparse.ArgumentParser, seq_required: bool = True) -> None:
    """Flags shared by ``python -m tracker_proc`` and ``launch.py``."""
    p.add_argument("--seq", nargs="+", action="extend", required=seq_required, metavar="DIR",
                   help="MOTChallenge sequence folder(s), or folder(s) of sequences; run one "
                        "after the other, the model reset to pretrained before each")
    p.add_argument("--out", default="out", metavar="DIR",
                   help="where <sequence>.txt (and .metrics.json, .run.json) go (default: out)")
    p.add_argument("--model", default="alexnet3", choices=sorted(ARCHS),
                   help="descriptor CNN: AlexNet conv features (default, as in the paper) or "
                        "VGG-16's")
    p.add_argument("--mode", default="deterministic", choices=["deterministic", "async"],
                   help="deterministic: results are a pure function of inputs, flags and seed "
                        "(weights finished at frame t are applied at frame t+LAG); async: the "
                        "tracker never waits, observations are dropped when the learner lags "
                        "(default: deterministic)")
    p.add_argument("--lag", type=int, default=8,
                   help="deterministic mode: frames the tracker may run ahead of the learner "
                        "(default: 8)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N",
                   help="stop each sequence after N frames (scored on those frames)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed for torch and random negatives (default: 0)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"],
                   help="where the CNNs run (default auto: CUDA when available)")
    p.add_argument("--weights", metavar="PATH",
                   help="pretrained weights to start from: .npz of torchvision 'features' "
                        "tensors or a torchvision .pth; default: ImageNet, fetched and cached")
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads per process (default 0: half the cores with a learner, "
                        "all of them without)")
    p.add_argument("--precision", default="auto", choices=PRECISIONS,
                   help="what the CNNs compute in: auto (default) takes bfloat16 where the "
                        "hardware has bf16 units (AMX, AVX-512 bf16, a recent GPU), float32 "
                        "elsewhere; fp32 is exact everywhere")
    p.add_argument("--tracker", default="hybrid", choices=["hybrid", "paper"],
                   help="hybrid (default): the DELTA descriptor with a Kalman motion model, "
                        "coasting through occlusions and re-identifying by appearance "
                        "(--hybrid-* flags); paper: the paper's appearance-only association")
    g = p.add_argument_group("hybrid tracker (--tracker hybrid)")
    for f in dataclasses.fields(HybridConfig):
        flag = "--hybrid-" + f.name.replace("_", "-")
        if f.type in (bool, "bool"):
            g.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default,
                           help=f"{f.metadata['help']} (default: {f.default})")
        else:
            kind = int if f.type in (int, "int") else float
            g.add_argument(flag, type=kind, default=f.default, metavar="X",
                           help=f"{f.metadata['help']} (default: {f.default:g})")


def tracker_config(args: argparse.Namespace) -> TrackerConfig | HybridConfig:
    """The association rules the flags ask for."""
    if args.tracker == "paper":
        return TrackerConfig()
    return HybridConfig(**{f.name: getattr(args, f"hybrid_{f.name}")
                           for f in dataclasses.fields(HybridConfig)})


def check_tracker_args(args: argparse.Namespace) -> str | None:
    """What is wrong with the ``--hybrid-*`` values, or None."""
    try:
        tracker_config(args)
    except ValueError as exc:
        return str(exc)
    return None


def tracker_flags(args: argparse.Namespace) -> list[str]:
    """``--tracker`` and the ``--hybrid-*`` flags that differ from their defaults, as a command
    line (``launch.py`` hands them to the tracker process)."""
    flags = ["--tracker", args.tracker]
    for f in dataclasses.fields(HybridConfig):
        value = getattr(args, f"hybrid_{f.name}")
        if value == f.default:
            continue
        flag = "--hybrid-" + f.name.replace("_", "-")
        if isinstance(value, bool):
            flags.append(flag if value else "--no-" + flag[2:])
        else:
            flags += [flag, repr(value)]
    return flags


# ------------------------------------------------------------------ sources


def video_sources(args: argparse.Namespace) -> list[str | int]:
    """The ``--video`` files, then the ``--camera``, in the order they are tracked."""
    return [*(args.video or []), *([] if args.camera is None else [args.camera])]


def add_video_args(p: argparse.ArgumentParser) -> None:
    """Flags for video and camera sources, shared by ``python -m tracker_proc`` and
    ``launch.py``."""
    g = p.add_argument_group("video and camera input")
    g.add_argument("--video", nargs="+", action="extend", metavar="FILE",
                   help="video file(s) (anything OpenCV reads), tracked in order after --seq")
    g.add_argument("--camera", type=int, metavar="N",
                   help="camera index N; runs until Ctrl-C (or --max-frames), then writes results")
    g.add_argument("--det", metavar="FILE",
                   help="detections for the (single) video in MOT format; without it the "
                        "built-in --detector runs on every frame")
    g.add_argument("--gt", metavar="FILE", help="ground truth for the (single) video, MOT format")
    g.add_argument("--detector", default="motion", choices=DETECTORS,
                   help="built-in detector: motion (default: background subtraction, static "
                        "cameras, offline), hog (OpenCV 4's HOG people detector), torchvision "
                        "(Faster R-CNN, COCO weights fetched once)")
    g.add_argument("--min-person", type=float, metavar="PX",
                   help="smallest person height to detect, in source pixels (default: motion "
                        "1/24 of the frame height; hog 96, the frame at its own size)")
    g.add_argument("--detector-weights", metavar="PATH",
                   help="local copy of the torchvision detector's .pth")
    g.add_argument("--realtime", action="store_true",
                   help="deliver --seq folders and --video files at their own frame rate, as "
                        "a camera would: frames that arrive while the tracker is busy are "
                        "skipped (run.json frames_skipped, skipped); with learning, needs "
                        "--mode async (deterministic mode waits for the learner)")


def video_flags(args: argparse.Namespace) -> list[str]:
    """The video flags of ``args`` as a command line (``launch.py`` passes them on)."""
    flags: list[str] = []
    if args.video:
        flags += ["--video", *(str(Path(v).resolve()) for v in args.video)]
    if args.camera is not None:
        flags += ["--camera", str(args.camera)]
    for opt in ("det", "gt", "detector_weights"):
        if getattr(args, opt):
            flags += [f"--{opt.replace('_', '-')}", str(Path(getattr(args, opt)).resolve())]
    flags += ["--detector", args.detector]
    if args.min_person is not None:
        flags += ["--min-person", str(args.min_person)]
    if args.realtime:
        flags.append("--realtime")
    return flags


def check_realtime(args: argparse.Namespace, learning: bool) -> str | None:
    """What is wrong with ``--realtime`` here, or None: a deterministic run waits for its
    learner, so which frames a camera's pace skips would depend on timing, and its results
    would no longer be a pure function of its inputs."""
    if args.realtime and learning and args.mode == "deterministic":
        return ("--realtime skips the frames that arrive while the tracker is busy, which "
                "depends on timing: with learning it needs --mode async")
    return None


def check_video_args(args: argparse.Namespace) -> str | None:
    """What is wrong with the video flags, if anything (for ``parser.error``)."""
    n = len(args.video or []) + (args.camera is not None)
    if (args.det or args.gt) and n != 1:
        return "--det and --gt name the detections of exactly one --video or --camera"
    for opt in ("det", "gt"):
        path = getattr(args, opt)
        if path and not os.path.isfile(path):
            return f"--{opt} {path}: no such file"
    for v in args.video or []:
        if not os.path.isfile(v):
            return f"--video {v}: no such file"
    return None


def open_videos(args: argparse.Namespace, device: str = "cpu",
                log=print) -> list[Callable[[], Source]]:
    """One opener per ``--video`` and ``--camera``: each returns a fresh
    :class:`~tracker_proc.sources.video.VideoSequence` (with a fresh detector, whose state
    belongs to one stream)."""
    from tracker_proc.motformat import load_detections, read_mot_file
    from tracker_proc.sources.detectors import make_detector
    from tracker_proc.sources.video import VideoSequence

    # Vetted as a folder's det.txt; the length is unknown (the container's is an estimate), so
    # rows after the last frame are not counted.
    dets, skipped, notes = load_detections(Path(args.det), None) if args.det else (None, {}, [])
    gt_path = Path(args.gt) if args.gt else None
    gt = read_mot_file(gt_path) if gt_path else None  # a malformed line stops before tracking
    sources = video_sources(args)

    def opener(src: str | int):
        def open_one() -> Source:
            detector = None if dets is not None else make_detector(
                args.detector, args.min_person, device, args.detector_weights, log=log)
            return VideoSequence(src, dets, detector, gt_path, gt=gt, skipped=skipped,
                                 notes=notes)
        return open_one

    return [opener(s) for s in sources]


# ------------------------------------------------------------------ outputs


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


def make_sinks(args: argparse.Namespace, seq: Source, out_dir: Path, several: bool,
               trace: Path | None = None, stream: str | None = None) -> list[Sink]:
    """The sinks the flags ask for, for one sequence ``seq`` (``several``: more than one
    sequence in this run, so file names take the sequence's)."""
    sinks: list[Sink] = []
    if args.save_video or args.save_frames:
        from tracker_proc.sinks.annotate import Annotator

        video = Path(args.save_video) if args.save_video else None
        if video and several:
            video = video.with_name(f"{video.stem}_{seq.name}{video.suffix or '.mp4'}")
        frames = Path(args.save_frames) if args.save_frames else None
        if frames and several:
            frames = frames / seq.name
        sinks.append(Annotator(video, frames, fps=seq.info.frame_rate))
    if args.plots:
        from tracker_proc.sinks.plots import PlotSink

        sinks.append(PlotSink(out_dir, seq.name, seq.gt_path, trace, stream))
    return sinks


def preflight(args: argparse.Namespace, log=print) -> None:
    """Fail before any process starts when a requested detector or matplotlib is missing
    (:class:`~tracker_proc.sources.detectors.DetectorError`,
    :class:`~tracker_proc.sinks.plots.PlotsUnavailable`); fetches the torchvision detector's
    weights into the cache."""
    if args.plots:
        from tracker_proc.sinks.plots import pyplot
        pyplot()
    if (args.video or args.camera is not None) and not args.det:
        from tracker_proc.sources.detectors import HogDetector, load_detection_weights
        if args.detector == "hog":
            HogDetector(args.min_person)
        elif args.detector == "torchvision":
            load_detection_weights(args.detector_weights, log=log)
