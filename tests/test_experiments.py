"""The experiments grid: cells, markers, reruns, the table; a 2-cell grid on Ray."""

from __future__ import annotations

import csv
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from tools.synth import make_sequence
from tracker_proc.sources.folder import load_sequence

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("experiments", ROOT / "benchmarks" /
                                               "experiments.py")
E = importlib.util.module_from_spec(_spec)
sys.modules["experiments"] = E  # dataclasses look their module up
_spec.loader.exec_module(E)


def _fake_launch(tmp_path, fail_once: set[int], metrics: bool = True):
    """A run_cell stand-in's launch.py: writes a run.json named as the tracker names it
    (seqinfo.ini's name), or fails for seeds in fail_once; no metrics without ``metrics``."""
    def call(cmd, stdout, **_):
        out = Path(cmd[cmd.index("--out") + 1])
        seed = int(cmd[cmd.index("--seed") + 1])
        if seed in fail_once:
            fail_once.discard(seed)
            stdout.write("boom\n")
            return 3
        name = load_sequence(cmd[cmd.index("--seq") + 1]).name
        (out / f"{name}.run.json").write_text(json.dumps(
            {"fps": 10.0 + seed, "metrics": {"MOTA": 50.0 + seed, "IDF1": 40.0, "HOTA": 30.0,
                                             "IDSW": 7 + seed} if metrics else {}}))
        return 0
    return call


def test_failed_cell_is_reported_and_only_it_reruns(tmp_path, monkeypatch, capsys):
    seq = make_sequence(tmp_path / "data", num_frames=3)
    calls = []
    fail = {1}
    fake = _fake_launch(tmp_path, fail)
    monkeypatch.setattr(E.subprocess, "call", lambda cmd, **kw: calls.append(cmd) or
                        fake(cmd, **kw))
    argv = ["--seq", str(seq), "--out", str(tmp_path / "grid"), "--variants", "delta",
            "--seeds", "0", "1", "2", "--no-ray"]
    assert E.main(argv) == 1  # one cell failed
    err = capsys.readouterr().err
    assert "FAILED" in err and "seed1" in err and len(calls) == 3
    cell_dir = E.plan([str(seq.resolve())], ["alexnet3"], ["delta"], [("", ())],
                      [0])[0].folder(tmp_path / "grid").parent
    assert cell_dir.parts[-3].startswith("SYNTH-01-")
    assert (cell_dir / "seed1" / "FAILED").is_file() and (cell_dir / "seed0" / "DONE").is_file()
    assert "--mode" in calls[0] and calls[0][calls[0].index("--mode") + 1] == "deterministic"
    calls.clear()
    assert E.main(argv) == 0
    assert len(calls) == 1 and calls[0][calls[0].index("--seed") + 1] == "1"
    assert not (cell_dir / "seed1" / "FAILED").exists()
    table = (tmp_path / "grid" / "table.md").read_text()
    # MOTA 50, 51, 52: mean 51, sample std 1; IDSW 7, 8, 9.
    assert "| SYNTH-01 | alexnet3 | delta | 51.0 ± 1.0 | 40.0 ± 0.0 | 30.0 ± 0.0 | 8 ± 1 |" in table
    with open(tmp_path / "grid" / "cells.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["seed"] for r in rows] == ["0", "1", "2"] and all(r["ok"] == "1" for r in rows)


def _counting_launch(monkeypatch, tmp_path, **kw):
    calls = []
    fake = _fake_launch(tmp_path, set(), **kw)
    monkeypatch.setattr(E.subprocess, "call", lambda cmd, **k: calls.append(cmd) or
                        fake(cmd, **k))
    return calls


def test_a_done_cell_runs_again_when_its_arguments_change(tmp_path, monkeypatch):
    seq = make_sequence(tmp_path / "data", num_frames=3)
    calls = _counting_launch(monkeypatch, tmp_path)
    base = ["--seq", str(seq), "--out", str(tmp_path / "grid"), "--variants", "pretrained",
            "--seeds", "0", "--no-ray"]
    assert E.main([*base, "--max-frames", "2"]) == 0 and len(calls) == 1
    # The full run is not the 2-frame trial: it runs, and then counts as done.
    assert E.main(base) == 0 and len(calls) == 2 and "--max-frames" not in calls[-1]
    assert E.main(base) == 0 and len(calls) == 2
    # Other flags under the same axis name are another run too.
    assert E.main([*base, "--axis", "t=--tracker paper"]) == 0 and len(calls) == 3
    assert E.main([*base, "--axis", "t=--tracker hybrid"]) == 0 and len(calls) == 4
    assert calls[-1][-2:] == ["--tracker", "hybrid"]
    assert E.main([*base, "--axis", "t=--tracker hybrid"]) == 0 and len(calls) == 4


def test_cells_use_the_trackers_name_and_one_folder_per_sequence_path(tmp_path, monkeypatch):
    # A folder named otherwise than its seqinfo.ini: the tracker writes SYNTH-01.run.json.
    seq = make_sequence(tmp_path / "data", num_frames=3)
    renamed = seq.rename(tmp_path / "data" / "seqA")
    twins = [make_sequence(tmp_path / d, num_frames=3, seed=i) for i, d in enumerate("ab")]
    calls = _counting_launch(monkeypatch, tmp_path)
    argv = ["--seq", str(renamed), *map(str, twins), "--out", str(tmp_path / "grid"),
            "--variants", "pretrained", "--seeds", "0", "--no-ray"]
    assert E.main(argv) == 0 and len(calls) == 3
    folders = {Path(c[c.index("--out") + 1]) for c in calls}
    assert len(folders) == 3 and all((f / "DONE").is_file() for f in folders)
    assert E.main(argv) == 0 and len(calls) == 3  # all done: nothing reruns
    with open(tmp_path / "grid" / "cells.csv") as fh:
        assert [r["sequence"] for r in csv.DictReader(fh)] == ["SYNTH-01"] * 3
    table = (tmp_path / "grid" / "table.md").read_text()
    assert table.count("| SYNTH-01 | alexnet3 | pretrained |") == 3  # one row per sequence


def test_grid_ends_with_its_summary_when_there_is_nothing_to_plot(tmp_path, monkeypatch,
                                                                  capsys):
    seq = make_sequence(tmp_path / "data", num_frames=3)
    argv = ["--seq", str(seq), "--variants", "pretrained", "--seeds", "0", "1", "--no-ray"]
    # Every cell failed: no rows at all.
    monkeypatch.setattr(E.subprocess, "call", _fake_launch(tmp_path, {0, 1}))
    assert E.main([*argv, "--out", str(tmp_path / "failed")]) == 1
    assert "no bars.png: no finished cell" in capsys.readouterr().err
    # Finished cells without ground truth: metrics {} -> NaN means.
    monkeypatch.setattr(E.subprocess, "call", _fake_launch(tmp_path, set(), metrics=False))
    assert E.main([*argv, "--out", str(tmp_path / "nogt")]) == 0
    assert "no bars.png: no finished cell" in capsys.readouterr().err
    assert "| nan ± nan |" in (tmp_path / "nogt" / "table.md").read_text()
    assert not (tmp_path / "nogt" / "bars.png").exists()


def test_bars_skip_the_rows_without_metrics(tmp_path):
    pytest.importorskip("matplotlib")
    nan = float("nan")
    rows = [{"sequence": "A", "model": "m", "variant": "v", "axis": "",
             **{k: (50.0, 1.0) for k in ("MOTA", "IDF1", "HOTA")}},
            {"sequence": "B", "model": "m", "variant": "v", "axis": "",
             **{k: (nan, nan) for k in ("MOTA", "IDF1", "HOTA")}}]
    assert E.bar_plot(tmp_path / "bars.png", rows) is None
    assert (tmp_path / "bars.png").stat().st_size > 0


def test_axis_flags_reach_launch(tmp_path):
    cells = E.plan(["/x/S"], ["alexnet3"], ["pretrained"],
                   [E.parse_axis("paper=--tracker paper"), E.parse_axis("hybrid=--tracker hybrid")],
                   [0])
    cmds = [c.command(tmp_path, 1) for c in cells]
    assert cmds[0][-3:] == ["--no-learning", "--tracker", "paper"]
    assert cells[1].folder(tmp_path).parts[-3:] == ("pretrained", "hybrid", "seed0")


def test_two_cell_grid_on_ray(tmp_path):
    pytest.importorskip("ray", reason="Ray is the experiments extra")
    seq = make_sequence(tmp_path / "data", num_frames=16, num_objects=3)
    cmd = [sys.executable, str(ROOT / "benchmarks" / "experiments.py"), "--seq", str(seq),
           "--out", str(tmp_path / "grid"), "--variants", "pretrained", "--seeds", "0", "1",
           "--max-frames", "14", "--cpus-per-cell", "1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "on Ray" in proc.stderr
    # Deterministic: the two seeds of a run without learning agree exactly.
    row = next(line for line in proc.stdout.splitlines() if "| pretrained |" in line)
    assert row.count("± 0.0") >= 3 and row.endswith("| 2 |")
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert again.returncode == 0 and "2 done, 0 to run" in again.stderr
