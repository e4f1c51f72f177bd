"""The golden comparison: float payloads to a tolerance, everything else exactly, whole messages
byte for byte only on the float platform that made the golden file."""

from __future__ import annotations

import numpy as np

from delta_tracking.replay import platform_note
from shared import protocol as P
from shared.runtime import float_platform
from tools.golden import LOSS_RTOL, UPDATE_RTOL, compare, sketch, summarize
from tracker_proc.sinks.recording import Record, Recorder, fingerprint, read_recording

REF = {"w": np.linspace(-1, 1, 5000, dtype=np.float32).reshape(50, 100),
       "b": np.zeros(50, np.float32)}


def record(direction: str, msg: P.Message, index: int = 0) -> Record:
    parts = [P.part_bytes(p) for p in P.encode(msg)]
    return Record(index, direction, "S", 3, 0, parts)


def weights(scale: float, version: int = 1, noise: float = 0.0) -> P.Weights:
    rng = np.random.default_rng(0)
    step = {k: rng.standard_normal(v.shape) * 1e-3 for k, v in REF.items()}
    jitter = np.random.default_rng(1)
    tensors = {k: (REF[k] + scale * step[k] * (1 + noise * jitter.standard_normal(v.shape)))
               .astype(np.float32) for k, v in REF.items()}
    return P.weights_message("alexnet3", version, tensors, stream="t", seq="S", frame=3)


def summaries(*msgs: tuple[str, P.Message]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {"t2l": [], "l2t": [], "result": []}
    for i, (direction, msg) in enumerate(msgs):
        out[direction].append(summarize(record(direction, msg, i), REF))
    return out


def done(losses: list[float], triplets: int = 40) -> P.SeqDone:
    return P.SeqDone(stream="t", seq="S", frames=3, triplets=triplets, batches=len(losses),
                     model_version=len(losses), losses=losses)


def test_sketch_is_linear_and_estimates_norms():
    rng = np.random.default_rng(7)
    a, b = rng.standard_normal(100_000), rng.standard_normal(100_000)
    np.testing.assert_allclose(sketch(a + 2 * b), sketch(a) + 2 * sketch(b), atol=1e-9)
    ratios = [np.linalg.norm(sketch(rng.standard_normal(10_000))) / 100 for _ in range(50)]
    assert 0.9 < np.mean(ratios) < 1.1  # E|s(x)|^2 = |x|^2 (|x| ~ 100 here)
    assert sketch(np.zeros(10)).tolist() == [0.0] * 64


def test_kernel_noise_passes_and_a_learning_change_fails():
    want = summaries(("l2t", weights(1.0)), ("l2t", done([0.25, 0.2])))
    # Float noise far below the tolerance, as another CPU's kernels give: agrees.
    near = summaries(("l2t", weights(1.0, noise=1e-4)), ("l2t", done([0.25, 0.2 * (1 + 1e-6)])))
    assert compare(want, near, bit_exact=False) == []
    # But it is not byte-identical, which the platform that made the golden file requires.
    problems = compare(want, near, bit_exact=True)
    assert problems and "not byte-identical" in problems[0]
    # A 3% larger step (a learning-rate change, say) is not noise.
    bigger = summaries(("l2t", weights(1.03)), ("l2t", done([0.25, 0.2])))
    problems = compare(want, bigger, bit_exact=False)
    assert problems and f"tolerance {UPDATE_RTOL:g}" in problems[0]
    lossy = summaries(("l2t", weights(1.0)), ("l2t", done([0.25, 0.2 * (1 + 10 * LOSS_RTOL)])))
    assert "losses" in compare(want, lossy, bit_exact=False)[0]


def test_integers_and_tracker_messages_must_match_exactly():
    want = summaries(("l2t", weights(1.0)), ("l2t", done([0.25, 0.2])))
    got = summaries(("l2t", weights(1.0, version=2)), ("l2t", done([0.25, 0.2])))
    assert "differs from the golden run" in compare(want, got, bit_exact=False)[0]
    got = summaries(("l2t", weights(1.0)), ("l2t", done([0.25, 0.2], triplets=41)))
    assert "'triplets': 41" in compare(want, got, bit_exact=False)[0]
    frame = P.Frame(stream="t", seq="S", frame=3, boxes=np.ones((1, 4)),
                    patches=np.zeros((1, 2, 2, 3), np.uint8))
    other = P.Frame(stream="t", seq="S", frame=3, boxes=np.ones((1, 4)),
                    patches=np.ones((1, 2, 2, 3), np.uint8))
    assert compare(summaries(("t2l", frame)), summaries(("t2l", other)), bit_exact=False)
    assert compare(summaries(("t2l", frame)), summaries(("t2l", frame)), bit_exact=True) == []
    short = compare(summaries(("t2l", frame), ("t2l", frame)), summaries(("t2l", frame)),
                    bit_exact=False)
    assert short == ["t2l: 1 messages, golden has 2"]


def test_replay_says_when_a_recording_comes_from_another_float_platform():
    here = float_platform()
    assert platform_note({"meta": {"platform": here}}) is None
    note = platform_note({"meta": {"platform": {**here, "cpu_capability": "OTHER"}}})
    assert note and "cpu_capability 'OTHER'" in note and "bit for bit" in note
    assert "does not name" in platform_note({"meta": {}})


def test_a_frame_without_detections_is_recorded(tmp_path):
    empty = P.Frame(stream="t", seq="S", frame=1, boxes=np.zeros((0, 4)),
                    patches=np.zeros((0, 227, 227, 3), np.uint8))
    parts = P.encode(empty)
    rec = Recorder(tmp_path / "r.rec", stream="t")
    rec.write("out", parts, "S", 1, 0)
    rec.close()
    _, records = read_recording(tmp_path / "r.rec")
    (got,) = list(records)
    assert got.parts[1] == b"" and got.fingerprint() == fingerprint(parts)
    assert P.decode(got.parts).patches.shape == (0, 227, 227, 3)
