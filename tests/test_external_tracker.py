"""``examples/external_tracker.py``: a client written from docs/PROTOCOL.md alone, against a real
learner process; plus quick checks of its doc-derived pieces against the reference code."""

from __future__ import annotations

import ast
import importlib.util
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest

from shared.digest import state_digest
from tools.synth import make_sequence
from tracker_proc.boxes import box_iou
from tracker_proc.patches import crop_patches

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "external_tracker.py"
ALLOWED_IMPORTS = {"cv2", "msgpack", "numpy", "zmq"}


def _load_example():
    spec = importlib.util.spec_from_file_location("external_tracker", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the class is built
    spec.loader.exec_module(module)
    return module


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _example_env() -> dict[str, str]:
    """No PYTHONPATH to the repository: the example must not need the project's packages."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


def test_example_imports_only_stdlib_zmq_msgpack_numpy_cv2():
    tree = ast.parse(EXAMPLE.read_text())
    top = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            top |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            top.add(node.module.split(".")[0])
    third_party = top - set(sys.stdlib_module_names) - {"__future__"}
    assert third_party <= ALLOWED_IMPORTS, third_party


def test_doc_derived_digest_crop_hungarian_and_iou_match_the_reference():
    from scipy.optimize import linear_sum_assignment

    ext = _load_example()
    rng = np.random.default_rng(0)
    tensors = {"0.weight": rng.random((4, 3, 2, 2), dtype=np.float32),
               "0.bias": np.arange(4, dtype=">f4"), "s": np.float32(2).reshape(()),
               "u": np.ones((2, 3), np.uint8)}
    assert ext.state_digest(tensors) == state_digest(tensors)

    image = rng.integers(0, 256, (90, 120, 3), dtype=np.uint8)
    boxes = np.array([[1, 1, 10, 10], [-5, -5, 20, 30], [110.5, 80.2, 30, 30],
                      [200, 10, 5, 5], [50.3, 20.7, 0.2, 7]])
    ours, kept = ext.crop(image, boxes, 31)
    ref, ref_kept = crop_patches(image, boxes, 31)
    np.testing.assert_array_equal(kept, ref_kept)
    np.testing.assert_array_equal(ours, ref)

    for k in range(200):
        rows, cols = rng.integers(1, 8, 2)
        cost = rng.random((rows, cols))
        if k % 3 == 0:
            cost = np.round(cost * 3)  # ties
        pairs = ext.hungarian(cost)
        r, c = linear_sum_assignment(cost)
        assert len(pairs) == min(rows, cols)
        assert len({p[1] for p in pairs}) == len(pairs)
        assert sum(cost[i, j] for i, j in pairs) == pytest.approx(cost[r, c].sum())

    # The example's IoU takes areas from w*h, the project's from the corners (TrackEval's
    # rounding): equal up to rounding, zero-area boxes and disjoint pairs scoring 0 in both.
    special = np.array([[0, 0, 10, 10], [10, 0, 10, 10], [5, 5, 0, 4], [0, 0, 0, 0],
                        [2.5, 2.5, 5, 5]])  # a box, its neighbour, zero-area, empty, inside
    for k in range(50):
        a = np.round(rng.random((int(rng.integers(1, 6)), 4)) * [40, 40, 20, 20], k % 3)
        b = np.concatenate([special, a, a + rng.normal(0, 1, a.shape) * [1, 1, 0, 0]])
        np.testing.assert_allclose(ext.iou(a, b), box_iou(a, b), rtol=1e-12, atol=0)
    np.testing.assert_allclose(ext.iou(special, special), box_iou(special, special),
                               rtol=1e-12, atol=0)


def test_example_times_out_clearly_without_a_learner(tmp_path):
    seq = make_sequence(tmp_path, num_frames=2, num_objects=1)
    port = _free_port()  # nothing listens here
    proc = subprocess.run(
        [sys.executable, str(EXAMPLE), "--seq", str(seq), "--endpoint", f"tcp://127.0.0.1:{port}",
         "--out", str(tmp_path / "out.txt"), "--timeout", "1"],
        cwd=tmp_path, env=_example_env(), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3, proc.stderr
    assert "no welcome from the learner" in proc.stderr


@pytest.mark.slow
def test_external_tracker_against_a_real_learner(tmp_path):
    # No missed detections: more objects keep full buffers, so the learner takes steps within
    # 40 frames (about 15 s of learner time on two CPU cores).
    seq = make_sequence(tmp_path / "data", num_frames=40, num_objects=5, det_miss_rate=0.0)
    endpoint = f"tcp://127.0.0.1:{_free_port()}"
    out = tmp_path / "results.txt"
    learner_log = tmp_path / "learner.log"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))
    learner = tracker = None
    with open(learner_log, "wb") as log:
        try:
            learner = subprocess.Popen(
                [sys.executable, "-m", "learner_proc", "--endpoint", endpoint, "--once",
                 "--threads", "1"], env=env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
            tracker = subprocess.Popen(
                [sys.executable, str(EXAMPLE), "--seq", str(seq), "--endpoint", endpoint,
                 "--out", str(out), "--timeout", "60"],
                cwd=tmp_path, env=_example_env(), stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, text=True)
            stdout, stderr = tracker.communicate(timeout=150)
            assert tracker.returncode == 0, f"{stderr}\nlearner:\n{learner_log.read_text()}"
            # After the example's bye, a --once learner exits by itself.
            assert learner.wait(timeout=30) == 0, learner_log.read_text()
        finally:
            for proc in (tracker, learner):
                if proc is not None and proc.poll() is None:
                    proc.kill()
                    proc.wait()

    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["frames"] == 40
    rows = [line.split(",") for line in out.read_text().splitlines()]
    assert rows and all(len(r) == 10 for r in rows)
    assert summary["rows"] == len(rows) and summary["tracks"] >= 1
    assert {int(r[0]) for r in rows} <= set(range(1, 41))
    # Learning was on: the weights changed during the run, and the example saw it happen.
    assert summary["learner_batches"] >= 1
    assert len(summary["model_versions"]) > 1
    assert len(summary["weight_digests"]) > 1
    assert summary["latest_weights_version"] == max(summary["model_versions"])


@pytest.mark.parametrize("row, says", [
    ("2,-1,10,20,30", "5 columns, a detection needs 6"),
    ("2,-1,10,nan,30,40,0.9", "the frame must be a whole number and the box finite"),
    ("2.5,-1,10,20,30,40,0.9", "the frame must be a whole number"),
])
def test_example_names_the_det_line_at_fault(tmp_path, row, says):
    ext = _load_example()
    seq = make_sequence(tmp_path, num_frames=2, num_objects=1)
    det = seq / "det" / "det.txt"
    n = len(det.read_text().splitlines())
    det.write_text(det.read_text() + row + "\n")
    with pytest.raises(ValueError, match=rf"det\.txt:{n + 1}: .*{says}"):
        ext.read_sequence(seq)


def test_example_names_an_image_that_is_not_a_frame_number(tmp_path):
    ext = _load_example()
    seq = make_sequence(tmp_path, num_frames=2, num_objects=1)
    (seq / "seqinfo.ini").unlink()  # the frames now come from the image names
    (seq / "img1" / "000001.jpg").rename(seq / "img1" / "first.jpg")
    with pytest.raises(ValueError, match=r"img1/first\.jpg: an image name must be its frame"):
        ext.read_sequence(seq)


class _Learner:
    """The example's Learner, in memory: describes every patch by its mean colour; goes silent
    (LearnerError, as after a timeout) on frame ``fail_at``."""

    fail_at = 3

    def __init__(self, *_args) -> None:
        self.latest_version, self.versions, self.digests = 0, {0}, set()
        self.weights, self.weights_received = None, 0

    def hello(self, model, learn):
        return {"patch_size": 16}

    def seq_start(self, seq):
        pass

    def frame(self, seq, frame, boxes, patches):
        if frame == self.fail_at:
            raise _Learner.Error(f"no ack of frame {frame} from the learner within 1 s")
        return 0

    def describe(self, patches):
        d = patches.reshape(len(patches), -1, 3).mean(axis=1) + 1.0
        return 0, (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)

    def seq_end(self, seq, frames):
        return {"batches": 0, "triplets": 0}

    def close(self, said_hello, clean):
        pass


def test_example_keeps_what_it_tracked_when_the_run_fails(tmp_path, monkeypatch, capsys):
    ext = _load_example()
    _Learner.Error = ext.LearnerError
    monkeypatch.setattr(ext, "Learner", _Learner)
    seq = make_sequence(tmp_path / "data", num_frames=5, num_objects=2, det_miss_rate=0.0)
    out = tmp_path / "res" / "results.txt"
    argv = ["--seq", str(seq), "--endpoint", "tcp://127.0.0.1:1", "--out", str(out),
            "--min-length", "1"]
    assert ext.main(argv) == 3
    err = capsys.readouterr().err
    partial = tmp_path / "res" / "results.partial.txt"
    assert "stopped after frame 2" in err and str(partial) in err and not out.exists()
    frames = {int(line.split(",")[0]) for line in partial.read_text().splitlines()}
    assert frames == {1, 2}
    # A run that ends writes the whole results (and no partial file of its own).
    monkeypatch.setattr(_Learner, "fail_at", 0)
    partial.unlink()
    assert ext.main(argv) == 0 and not partial.exists()
    assert {int(line.split(",")[0]) for line in out.read_text().splitlines()} == set(range(1, 6))


def test_example_speaks_curve_with_key_files(tmp_path):
    import zmq
    import zmq.auth
    from zmq.auth.thread import ThreadAuthenticator

    if not zmq.has("curve"):
        pytest.skip("libzmq without CURVE")
    ext = _load_example()
    server_pub, server_secret = zmq.auth.load_certificate(
        zmq.auth.create_certificates(tmp_path, "server")[1])
    allowed = tmp_path / "allowed"
    allowed.mkdir()
    client_public_file, client_secret_file = zmq.auth.create_certificates(tmp_path, "client")
    Path(client_public_file).rename(allowed / "client.key")
    ctx = zmq.Context()
    auth = ThreadAuthenticator(ctx)
    auth.start()
    try:
        auth.configure_curve(domain="*", location=str(allowed))
        router = ctx.socket(zmq.ROUTER)
        router.curve_server, router.curve_secretkey = True, server_secret
        router.curve_publickey = server_pub
        port = router.bind_to_random_port("tcp://127.0.0.1")
        endpoint = f"tcp://127.0.0.1:{port}"
        keys = ext.curve_keys(str(tmp_path / "server.key"), client_secret_file)
        # Without keys the learner hears nothing; with them hello arrives and is answered.
        plain = ext.Learner(endpoint, "plain", 0.5)
        with pytest.raises(ext.LearnerError, match="no welcome"):
            plain.hello("alexnet3", learn=False)
        plain.close(False, False)
        assert not router.poll(100)
        client = ext.Learner(endpoint, "sealed", 5.0, keys)
        client.send({"type": "hello", "stream": "sealed"})
        assert router.poll(5000)
        ident, header = router.recv_multipart()
        assert msgpack.unpackb(header)["stream"] == "sealed"
        router.send_multipart([ident, msgpack.packb(
            {"v": 1, "type": "error", "code": "bad_call", "about": "hello", "message": "test"})])
        with pytest.raises(ext.LearnerError, match=r"refused hello \(bad_call\): test"):
            client.wait(lambda: False, "anything")
        client.close(False, False)
    finally:
        auth.stop()
        ctx.destroy(linger=0)  # closes the router too, whatever failed
    # A key file without the key asked for is named.
    with pytest.raises(ValueError, match=r"client\.key: holds no CURVE secret key"):
        ext.curve_keys(str(tmp_path / "server.key"), str(allowed / "client.key"))
    (tmp_path / "junk.key").write_text("not a certificate\n")
    with pytest.raises(ValueError, match=r"junk\.key: (holds no CURVE public key|not a ZeroMQ)"):
        ext.curve_keys(str(tmp_path / "junk.key"), client_secret_file)
