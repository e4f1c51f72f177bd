"""Bad input, end to end: every case runs ``python -m tracker_proc`` (no learner) on a generated
sequence broken in one way, and gets one message naming the file and line or frame, and the
choice README.md's table documents: exit status 2 (what was tracked before is kept in
``<name>.partial.txt``), or the rows skipped and counted in ``run.json``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.weights import expected_shapes, save_npz
from tools.synth import make_sequence

ROOT = Path(__file__).resolve().parent.parent
NAME, FRAMES, W, H = "BAD", 20, 160, 120
BAD_FRAME = 16  # late enough that tracks of 12 patches exist, so partial results hold rows


def _state(arch: str, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {k: (0.05 * rng.standard_normal(s)).astype(np.float32)
            for k, s in expected_shapes(arch).items()}


@pytest.fixture(scope="module")
def assets(tmp_path_factory) -> dict[str, Path]:
    """A clean sequence and weight files: random AlexNet3 weights (no download needed),
    VGG-16 weights, an AlexNet3 file with one wrong shape, a corrupt and a truncated file."""
    d = tmp_path_factory.mktemp("assets")
    seq = make_sequence(d / "data", name=NAME, num_frames=FRAMES, num_objects=3, width=W,
                        height=H, seed=3, det_miss_rate=0.0, false_positive_rate=0.0)
    save_npz(d / "alexnet3.npz", _state("alexnet3"))
    save_npz(d / "vgg16.npz", _state("vgg16"))
    shape = _state("alexnet3")
    shape["0.weight"] = shape["0.weight"][:32]
    save_npz(d / "shape.npz", shape)
    (d / "garbage.npz").write_bytes(b"these are not weights\n" * 50)
    good = (d / "alexnet3.npz").read_bytes()
    (d / "truncated.npz").write_bytes(good[: len(good) // 2])
    return {"seq": seq, "dir": d}


def run_tracker(seq: Path, out: Path, weights: Path) -> subprocess.CompletedProcess:
    """The paper's tracker: its rows are the detections' own, so a partial run's rows are a
    subset of the clean run's (the hybrid tracker's are smoothed over what it saw)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "tracker_proc", "--seq", str(seq), "--out", str(out),
         "--weights", str(weights), "--threads", "1", "--precision", "fp32", "--device", "cpu",
         "--tracker", "paper"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def clean_run(assets, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clean")
    proc = run_tracker(assets["seq"], out, assets["dir"] / "alexnet3.npz")
    assert proc.returncode == 0, proc.stderr
    assert "warning" not in proc.stderr  # the clean sequence trips none of the checks
    return out


# ------------------------------------------------------------------ how each case breaks it


def _det(seq: Path) -> Path:
    return seq / "det" / "det.txt"


def _edit_det(edit: Callable[[list[str]], list[str]]) -> Callable[[Path], None]:
    def apply(seq: Path) -> None:
        lines = _det(seq).read_text().splitlines()
        _det(seq).write_text("\n".join(edit(lines)) + "\n")
    return apply


def _set_line(n: int, text: str) -> Callable[[Path], None]:
    def edit(lines: list[str]) -> list[str]:
        lines[n - 1] = text
        return lines
    return _edit_det(edit)


def _set_field(n: int, col: int, value: str) -> Callable[[Path], None]:
    def edit(lines: list[str]) -> list[str]:
        cols = lines[n - 1].split(",")
        cols[col] = value
        lines[n - 1] = ",".join(cols)
        return lines
    return _edit_det(edit)


def _swap_frames(a: int, b: int) -> Callable[[Path], None]:
    """Frame b's rows moved before frame a's: out of order, each frame's rows in their order."""
    def edit(lines: list[str]) -> list[str]:
        frame = [int(s.split(",")[0]) for s in lines]
        first = frame.index(a)
        block_b = [s for s, f in zip(lines, frame, strict=True) if f == b]
        rest = [s for s, f in zip(lines, frame, strict=True) if f != b]
        return rest[:first] + block_b + rest[first:]
    return _edit_det(edit)


def _image(frame: int) -> Callable[[Path], Path]:
    return lambda seq: seq / "img1" / f"{frame:06d}.jpg"


def _write_image(frame: int, data: Callable[[bytes], bytes]) -> Callable[[Path], None]:
    def apply(seq: Path) -> None:
        path = _image(frame)(seq)
        path.write_bytes(data(path.read_bytes()))
    return apply


def _small_image(frame: int) -> Callable[[Path], None]:
    def apply(seq: Path) -> None:
        cv2.imwrite(str(_image(frame)(seq)), np.full((H // 2, W // 2, 3), 128, np.uint8))
    return apply


def _seqinfo(key: str, value: str) -> Callable[[Path], None]:
    def apply(seq: Path) -> None:
        ini = seq / "seqinfo.ini"
        ini.write_text(re.sub(rf"^{key}=.*$", f"{key}={value}", ini.read_text(), flags=re.M))
    return apply


def _both(*steps: Callable[[Path], None]) -> Callable[[Path], None]:
    def apply(seq: Path) -> None:
        for step in steps:
            step(seq)
    return apply


@dataclass(frozen=True)
class Case:
    """A broken input and what it must get: exit status, one message (a regex, ``{seq}``,
    ``{det}``, ``{weights}`` filled in), and for exit 0 the run.json counts, for exit 2 whether
    the sequence was stopped mid-way (a partial file holding rows of earlier frames only)."""

    break_it: Callable[[Path], None] | None
    rc: int
    message: str
    counts: tuple[tuple[str, int], ...] = ()
    partial: bool = False
    weights: str = "alexnet3.npz"
    same_results: bool = False  # results identical to the clean run's


CASES: dict[str, Case] = {
    # det.txt: stop, naming file:line
    "det non-numeric": Case(_set_field(5, 4, "oops"), 2, r"{det}:5: not a number in"),
    "det short row": Case(_set_line(5, "3,-1,10,20"), 2,
                          r"{det}:5: expected 6 to 10 comma-separated numbers, got 4"),
    "det frame not an integer": Case(_set_field(5, 0, "2.5"), 2,
                                     r"{det}:5: frame must be a positive integer"),
    "det NaN": Case(_set_field(5, 2, "nan"), 2, r"{det}:5: non-finite value"),
    "det inf": Case(_set_field(5, 4, "inf"), 2, r"{det}:5: non-finite value"),
    # det.txt: skip and count, one warning naming file:line
    "det negative size": Case(_set_field(5, 4, "-30"), 0,
                              r"warning: {det}:5: a box of zero or negative size \(w -30, h "
                              r"[0-9.]+\): 1 such rows skipped \(run.json invalid_boxes\)",
                              counts=(("invalid_boxes", 1),)),
    "det zero size": Case(_both(_set_field(5, 5, "0"), _set_field(9, 4, "0")), 0,
                          r"warning: {det}:5: a box of zero or negative size \(w [0-9.]+, h 0\): "
                          r"2 such rows skipped", counts=(("invalid_boxes", 2),)),
    "box outside the image": Case(_edit_det(lambda ls: [*ls, "3,-1,500,400,30,40,0.9"]), 0,
                                  rf"frame 3: box 500, 400, 30, 40 lies outside the {W}x{H} "
                                  r"image: skipped", counts=(("empty_boxes", 1),)),
    "det rows out of frame order": Case(_swap_frames(3, 4), 0,
                                        r"warning: {det}:\d+: frame 3 after frame 4: rows are out "
                                        r"of frame order", same_results=True),
    "det score not a probability": Case(_set_field(5, 6, "2.5"), 0,
                                        r"warning: {det}:5: score 2.5 is outside \[0, 1\] \(1 "
                                        r"such rows\): the file's scores are not probabilities",
                                        same_results=True),
    "det frame beyond the images": Case(
        _edit_det(lambda ls: [*ls, f"{FRAMES + 5},-1,10,20,30,40,0.9,-1,-1,-1"]), 0,
        rf"warning: {{det}}:\d+: frame {FRAMES + 5} is beyond the sequence's last frame, "
        rf"{FRAMES}: 1 such rows skipped", counts=(("rows_beyond_end", 1),), same_results=True),
    # images: a missing one is found before tracking; an unreadable one stops mid-way
    "image missing in the middle": Case(lambda s: _image(10)(s).unlink(), 2,
                                        r"{seq}/img1/000010.jpg: frame 10 of BAD is missing \(1 of "
                                        r"the 20 frames named by {seq}/seqinfo.ini"),
    "image missing, no seqinfo": Case(
        _both(lambda s: (s / "seqinfo.ini").unlink(), lambda s: _image(10)(s).unlink()), 2,
        r"{seq}/img1/000010.jpg: frame 10 of BAD is missing \(1 of the 19 frames named by the "
        r"19 images in"),
    "empty JPEG": Case(_write_image(BAD_FRAME, lambda b: b""), 2,
                       rf"img1/0000{BAD_FRAME}.jpg: frame {BAD_FRAME} of BAD is an empty file",
                       partial=True),
    "truncated JPEG": Case(_write_image(BAD_FRAME, lambda b: b[: len(b) // 2]), 2,
                           rf"img1/0000{BAD_FRAME}.jpg: frame {BAD_FRAME} of BAD is unreadable "
                           r"\(truncated, corrupt or not an image\)", partial=True),
    "image of the wrong size": Case(_small_image(BAD_FRAME), 2,
                                    rf"frame {BAD_FRAME} of BAD is {W // 2}x{H // 2}, seqinfo.ini "
                                    rf"says {W}x{H}", partial=True),
    "image of the wrong size, no seqinfo": Case(
        _both(lambda s: (s / "seqinfo.ini").unlink(), _small_image(BAD_FRAME)), 2,
        rf"frame {BAD_FRAME} of BAD is {W // 2}x{H // 2}, frame 1 is {W}x{H}", partial=True),
    # seqinfo.ini against the folder
    "seqinfo longer than the folder": Case(
        _seqinfo("seqLength", "30"), 2,
        r"img1/000021.jpg: frame 21 of BAD is missing \(10 of the 30 frames named by "
        r"{seq}/seqinfo.ini \(seqLength=30, imExt=.jpg\) are absent\)"),
    "seqinfo shorter than the folder": Case(
        _seqinfo("seqLength", "12"), 2,
        r"{seq}/seqinfo.ini: seqLength=12, but {seq}/img1 holds 8 more frames \(up to 20\)"),
    "seqinfo imDir wrong": Case(_seqinfo("imDir", "images"), 2,
                                r"{seq}/images: image folder missing \(imDir=images in "
                                r"{seq}/seqinfo.ini\)"),
    "seqinfo imExt wrong": Case(_seqinfo("imExt", ".png"), 2,
                                r"img1/000001.png: frame 1 of BAD is missing .*holds .jpg images"),
    "seqinfo size wrong": Case(_seqinfo("imWidth", "640"), 2,
                               rf"frame 1 of BAD is {W}x{H}, seqinfo.ini says 640x{H}",
                               partial=True),
    "seqinfo not a number": Case(_seqinfo("seqLength", "twenty"), 2,
                                 r"{seq}/seqinfo.ini: invalid literal for int"),
    # gt/gt.txt: parsed when the sequence is loaded
    "gt malformed": Case(
        lambda s: (s / "gt" / "gt.txt").write_text((s / "gt" / "gt.txt").read_text()
                                                   + "7,2,oops,1,1,1,1,1,1\n"), 2,
        r"{seq}/gt/gt.txt:\d+: not a number in"),
    "seqinfo frameRate 0": Case(_seqinfo("frameRate", "0"), 2,
                                r"{seq}/seqinfo.ini:\d+: frameRate=0 is not a number of frames "
                                r"per second above 0"),
    "seqinfo frameRate NaN": Case(_seqinfo("frameRate", "nan"), 2,
                                  r"{seq}/seqinfo.ini:\d+: frameRate=nan is not a number"),
    # --weights
    "weights corrupt": Case(None, 2, r"--weights {weights}: not a readable .npz",
                            weights="garbage.npz"),
    "weights truncated": Case(None, 2, r"--weights {weights}: not a readable .npz \(truncated",
                              weights="truncated.npz"),
    "weights of another architecture": Case(None, 2, r"--weights {weights}: holds vgg16's "
                                            r"weights, not alexnet3's", weights="vgg16.npz"),
    "weights of a wrong shape": Case(None, 2, r"--weights {weights}: key '0.weight' is float32 "
                                     r"\(32, 3, 11, 11\), expected float \(64, 3, 11, 11\)",
                                     weights="shape.npz"),
}


def rows_of(path: Path) -> list[str]:
    return path.read_text().splitlines()


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input(name, assets, clean_run, tmp_path):
    case = CASES[name]
    seq = tmp_path / NAME
    shutil.copytree(assets["seq"], seq)
    if case.break_it:
        case.break_it(seq)
    weights = assets["dir"] / case.weights
    out = tmp_path / "out"
    proc = run_tracker(seq, out, weights)
    pattern = case.message.format(seq=re.escape(str(seq)), det=re.escape(str(_det(seq))),
                                  weights=re.escape(str(weights)))
    hits = [line for line in proc.stderr.splitlines() if re.search(pattern, line)]
    assert proc.returncode == case.rc and len(hits) == 1, proc.stderr  # one clear message
    assert "Traceback" not in proc.stderr
    results, partial = out / f"{NAME}.txt", out / f"{NAME}.partial.txt"
    if case.rc == 0:
        report = json.loads((out / f"{NAME}.run.json").read_text())
        assert report["frames"] == FRAMES
        for key in ("invalid_boxes", "rows_beyond_end", "empty_boxes"):
            assert report[key] == dict(case.counts).get(key, 0), key
        assert not partial.exists()
        if case.same_results:
            assert rows_of(results) == rows_of(clean_run / f"{NAME}.txt")
        return
    assert not results.exists()
    if case.partial:  # stopped at a frame: what came before it is kept
        stopped_at = int(re.search(r"frame (\d+) of BAD", hits[0]).group(1))
        assert f"interrupted after frame {stopped_at - 1}" not in proc.stderr
        assert f"failed after frame {stopped_at - 1}; what was tracked is in {partial}" \
            in proc.stderr
        rows = rows_of(partial)
        assert all(int(r.split(",")[0]) < stopped_at for r in rows)
        assert bool(rows) == (stopped_at > 12)  # tracks of 12 patches are written
        assert set(rows) <= set(rows_of(clean_run / f"{NAME}.txt"))  # as the clean run tracked
    else:  # refused before the first frame
        assert not partial.exists()


class _ClosedSink:
    """A frame sink that records what it was closed with (a report, or None on a failure)."""

    def __init__(self) -> None:
        self.closed: list = []

    def on_frame(self, view) -> None:
        pass

    def close(self, report) -> None:
        self.closed.append(report)


def test_a_scoring_failure_keeps_run_json_and_closes_the_sinks(assets, tmp_path, monkeypatch):
    import tracker_proc.run as run
    from tracker_proc.describer import HotSwapDescriber
    from tracker_proc.sources.folder import load_sequence

    def broken(gt, res):
        raise ValueError("scoring broke")

    monkeypatch.setattr(run, "evaluate", broken)
    sink = _ClosedSink()
    report = run.track_sequence(load_sequence(assets["seq"]),
                                HotSwapDescriber("alexnet3", _state("alexnet3")), tmp_path,
                                progress=False, sinks=[sink])
    saved = json.loads((tmp_path / f"{NAME}.run.json").read_text())
    assert saved["frames"] == FRAMES and saved["metrics"] is None
    assert saved["metrics_error"] == "ValueError: scoring broke"
    assert sink.closed == [report] and (tmp_path / f"{NAME}.txt").exists()


def test_a_stop_during_the_noise_fit_keeps_the_rows_smoothed_without_it(assets, tmp_path,
                                                                        monkeypatch):
    import tracker_proc.run as run
    import tracker_proc.trackers.hybrid as hybrid
    from shared.config import HybridConfig
    from tracker_proc.describer import HotSwapDescriber
    from tracker_proc.sources.folder import load_sequence

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(hybrid, "fit_noise", stopped)
    sink = _ClosedSink()
    with pytest.raises(KeyboardInterrupt):
        run.track_sequence(load_sequence(assets["seq"]),
                           HotSwapDescriber("alexnet3", _state("alexnet3")), tmp_path,
                           progress=False, sinks=[sink],
                           # every confirmed track: these are under a second (report_min_s)
                           config=HybridConfig(report_min_s=0))
    partial = tmp_path / f"{NAME}.partial.txt"
    assert rows_of(partial) and sink.closed == [None]
    assert not (tmp_path / f"{NAME}.txt").exists()
    # The same rows as a run that never fits: nothing tracked was lost to the stop.
    monkeypatch.undo()
    run.track_sequence(load_sequence(assets["seq"]),
                       HotSwapDescriber("alexnet3", _state("alexnet3")), tmp_path / "plain",
                       progress=False, config=HybridConfig(fit_noise=False, report_min_s=0))
    assert rows_of(partial) == rows_of(tmp_path / "plain" / f"{NAME}.txt")
