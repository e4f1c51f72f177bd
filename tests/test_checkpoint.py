"""Learner checkpoints (round trip, damaged and foreign files refused, atomicity), non-finite
steps skipped, and saved weights loadable with ``--weights`` and checked against their sidecar."""

import contextlib
import json

import numpy as np
import pytest
import torch
from test_learner import frames

from learner_proc import checkpoint as C
from learner_proc.learner import OnlineLearner
from shared.config import LearnerConfig
from shared.digest import state_digest
from shared.weights import WeightsError, load_pretrained, save_weights, sidecar_path

CONFIG = LearnerConfig(buffer_length=2, batch_size=2)


@pytest.fixture(scope="module")
def pretrained():
    return load_pretrained("alexnet3")


def trained(pretrained, n_frames=4, seed=0):
    """A learner that has taken steps: 2 objects, buffers of 2 -> 2 triplets a frame from
    frame 2, one step a frame."""
    learner = OnlineLearner("alexnet3", pretrained, CONFIG)
    for f, p in enumerate(frames(n_frames, 2, seed=seed), start=1):
        learner.observe("s", f, p)
    assert learner.batches >= 2
    return learner


def adam_state(learner):
    return {n: {k: v.clone() for k, v in learner.optimizer.state[p].items()}
            for n, p in learner.model.named_parameters() if p in learner.optimizer.state}


def same_adam(a, b):
    return a.keys() == b.keys() and all(
        a[n].keys() == b[n].keys() and all(torch.equal(a[n][k], b[n][k]) for k in a[n])
        for n in a)


def test_round_trip_resumes_the_identical_state(pretrained, tmp_path):
    learner = trained(pretrained)
    C.write_checkpoint(tmp_path, learner, "test")
    fresh = OnlineLearner("alexnet3", pretrained, CONFIG)
    assert C.resume(tmp_path, fresh, log=print) is not None
    assert state_digest(fresh.state()) == state_digest(learner.state())
    assert (fresh.version, fresh.batches, fresh.skipped) == (learner.version, learner.batches, 0)
    assert same_adam(adam_state(fresh), adam_state(learner))
    # And it goes on as the original would: the same next steps, bit for bit.
    more = list(frames(3, 2, seed=5))
    for f, p in enumerate(more, start=10):
        learner.observe("t", f, p)
        fresh.observe("t", f, p)
    assert learner.batches > fresh.batches - 1 > 0
    assert state_digest(fresh.state()) == state_digest(learner.state())
    assert fresh.losses == learner.losses[-len(fresh.losses):]


def test_checkpoint_before_any_step_has_no_adam_state(pretrained, tmp_path):
    learner = OnlineLearner("alexnet3", pretrained, CONFIG)
    C.write_checkpoint(tmp_path, learner, "test")
    fresh = OnlineLearner("alexnet3", pretrained, CONFIG)
    C.resume(tmp_path, fresh, log=print)
    assert not fresh.optimizer.state and fresh.version == 0


def test_flipped_byte_is_refused_and_the_older_one_loaded(pretrained, tmp_path):
    learner = trained(pretrained, n_frames=3)
    older = C.write_checkpoint(tmp_path, learner, "test")
    older_digest, older_version = state_digest(learner.state()), learner.version
    for f, p in enumerate(frames(2, 2, seed=1), start=20):
        learner.observe("s", f, p)
    newer = C.write_checkpoint(tmp_path, learner, "test")
    assert learner.version > older_version
    data = newer.with_suffix(".npz")
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    data.write_bytes(bytes(raw))
    logs: list[str] = []
    fresh = OnlineLearner("alexnet3", pretrained, CONFIG)
    assert C.resume(tmp_path, fresh, log=logs.append) == older
    assert f"{data}: SHA-256" in logs[0] and "refused" in logs[0]
    assert fresh.version == older_version and state_digest(fresh.state()) == older_digest
    with pytest.raises(C.CheckpointError, match="does not match its manifest"):
        C.read_checkpoint(newer, fresh)


def _rewrite(path, arrays):
    """Replace a checkpoint's arrays and re-sign its manifest: only the shape check is left."""
    data = path.with_suffix(".npz")
    with open(data, "wb") as f:
        np.savez(f, **arrays)
    meta = json.loads(path.read_text())
    meta["sha256"] = C.file_sha256(data)
    path.write_text(json.dumps(meta))


def test_wrong_shape_or_names_refused(pretrained, tmp_path):
    learner = trained(pretrained, n_frames=3)
    path = C.write_checkpoint(tmp_path, learner, "test")
    arrays, _ = learner.training_state()
    bad = dict(arrays, **{"model:0.weight": np.zeros((64, 3, 5, 5), np.float32)})
    _rewrite(path, bad)
    with pytest.raises(C.CheckpointError, match=r"'model:0.weight' is float32 \(64, 3, 5, 5\)"):
        C.read_checkpoint(path, learner)
    missing = {k: v for k, v in arrays.items() if k != "adam:3.bias:exp_avg"}
    _rewrite(path, missing)
    with pytest.raises(C.CheckpointError, match="missing"):
        C.read_checkpoint(path, learner)
    nan = dict(arrays, **{"model:0.bias": np.full(64, np.nan, np.float32)})
    _rewrite(path, nan)
    with pytest.raises(C.CheckpointError, match="non-finite"):
        C.read_checkpoint(path, learner)
    fresh = OnlineLearner("alexnet3", pretrained, CONFIG)
    logs: list[str] = []
    assert C.resume(tmp_path, fresh, log=logs.append) is None  # pretrained, nothing loaded
    assert state_digest(fresh.state()) == state_digest(pretrained) and fresh.version == 0
    assert "refused" in logs[0] and "pretrained" in logs[-1]


def test_other_model_or_garbage_manifest_refused(pretrained, tmp_path):
    learner = trained(pretrained, n_frames=3)
    path = C.write_checkpoint(tmp_path, learner, "test")
    meta = json.loads(path.read_text())
    path.write_text(json.dumps({**meta, "model": "vgg16"}))
    with pytest.raises(C.CheckpointError, match="a 'vgg16' checkpoint"):
        C.read_checkpoint(path, learner)
    path.write_text("{not json")
    with pytest.raises(C.CheckpointError, match="unreadable manifest"):
        C.read_checkpoint(path, learner)
    path.write_text(json.dumps({**meta, "file": "../elsewhere.npz"}))  # outside the folder
    with pytest.raises(C.CheckpointError, match=r"elsewhere\.npz"):
        C.read_checkpoint(path, learner)


def _older_and_newer(pretrained, tmp_path):
    """Two checkpoints; returns the older's manifest and version, the newer's manifest."""
    learner = trained(pretrained, n_frames=3)
    older = C.write_checkpoint(tmp_path, learner, "test")
    version = learner.version
    for f, p in enumerate(frames(2, 2, seed=1), start=20):
        learner.observe("s", f, p)
    return older, version, C.write_checkpoint(tmp_path, learner, "test")


def _resumes_the_older(pretrained, tmp_path, older, version, names: str) -> str:
    logs: list[str] = []
    fresh = OnlineLearner("alexnet3", pretrained, CONFIG)
    assert C.resume(tmp_path, fresh, log=logs.append) == older
    assert fresh.version == version and "refused" in logs[0] and names in logs[0], logs
    return logs[0]


def test_manifest_without_a_model_is_refused_and_the_older_one_loaded(pretrained, tmp_path):
    older, version, newer = _older_and_newer(pretrained, tmp_path)
    meta = json.loads(newer.read_text())
    del meta["model"]
    newer.write_text(json.dumps(meta))
    line = _resumes_the_older(pretrained, tmp_path, older, version, str(newer))
    assert "unreadable manifest (KeyError: 'model')" in line


def test_unreadable_data_file_is_refused_and_the_older_one_loaded(pretrained, tmp_path,
                                                                 monkeypatch):
    older, version, newer = _older_and_newer(pretrained, tmp_path)
    data = newer.with_suffix(".npz")
    real = C.file_sha256

    def no_permission(path):
        if path == data:
            raise PermissionError(13, "Permission denied", str(path))
        return real(path)

    monkeypatch.setattr(C, "file_sha256", no_permission)  # root reads any file: a stand-in
    line = _resumes_the_older(pretrained, tmp_path, older, version, str(data))
    assert "Permission denied" in line


def test_npz_member_that_is_not_an_array_is_refused(pretrained, tmp_path):
    import io
    import zipfile

    older, version, newer = _older_and_newer(pretrained, tmp_path)
    data = newer.with_suffix(".npz")
    with np.load(data) as z:
        arrays = {k: z[k] for k in z.files}
    with zipfile.ZipFile(data, "w") as zf:
        for k, v in arrays.items():
            if k == "model:0.bias":  # not in .npy format: np.load hands its raw bytes back
                zf.writestr(k, v.tobytes())
                continue
            buf = io.BytesIO()
            np.save(buf, v)
            zf.writestr(f"{k}.npy", buf.getvalue())
    meta = json.loads(newer.read_text())
    newer.write_text(json.dumps({**meta, "sha256": C.file_sha256(data)}))
    line = _resumes_the_older(pretrained, tmp_path, older, version, str(data))
    assert "'model:0.bias' is not an array" in line


def test_leftover_tmp_and_manifestless_data_are_ignored(pretrained, tmp_path):
    learner = trained(pretrained, n_frames=3)
    good = C.write_checkpoint(tmp_path, learner, "test")
    # A crash mid-write of a newer checkpoint: a half-written temporary file, and a data file
    # whose manifest (written last) never came.
    (tmp_path / "ckpt-v000000099.npz.x1y2.tmp").write_bytes(b"PK\x03\x04 half")
    (tmp_path / "ckpt-v000000098.json.a1.tmp").write_text('{"version": 98')
    (tmp_path / "ckpt-v000000098.npz").write_bytes(good.with_suffix(".npz").read_bytes())
    assert C.manifests(tmp_path) == [good]
    fresh = OnlineLearner("alexnet3", pretrained, CONFIG)
    assert C.resume(tmp_path, fresh, log=print) == good
    assert C.clear(tmp_path) == 5 and not list(tmp_path.iterdir())


def test_checkpointer_every_k_steps_keeps_the_newest(pretrained, tmp_path):
    learner = OnlineLearner("alexnet3", pretrained, CONFIG)
    ck = C.Checkpointer(tmp_path, every=2, log=print)
    ck.start(learner)
    for f, p in enumerate(frames(9, 2), start=1):
        if learner.observe("s", f, p).trained:
            ck.after_steps(learner)
    assert learner.batches == 8 and ck.written == 4  # at 2, 4, 6, 8 steps
    versions = [json.loads(p.read_text())["version"] for p in C.manifests(tmp_path)]
    assert versions == [8, 6, 4]  # KEEP = 3
    assert len(list(tmp_path.glob("*.npz"))) == 3
    assert ck.save(learner, "exit") is None  # the newest already holds this version


def test_a_failed_write_is_tried_again_k_steps_later(pretrained, tmp_path, monkeypatch):
    learner = OnlineLearner("alexnet3", pretrained, CONFIG)
    ck = C.Checkpointer(tmp_path, every=2, log=print)
    ck.start(learner)
    tries = []

    def full_disk(folder, lr, reason):
        tries.append(lr.batches)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(C, "write_checkpoint", full_disk)
    for f, p in enumerate(frames(7, 2), start=1):  # a step a frame from frame 2
        if learner.observe("s", f, p).trained:
            with contextlib.suppress(OSError):  # the server logs it and goes on
                ck.after_steps(learner)
    assert learner.batches == 6 and tries == [2, 4, 6] and ck.written == 0


# ------------------------------------------------------------------ non-finite steps


def _nan_loss(monkeypatch):
    import learner_proc.learner as L

    real = L.cosine_triplet_loss
    monkeypatch.setattr(L, "cosine_triplet_loss", lambda *a: real(*a) * float("nan"))


def _nan_gradient(learner):
    first = next(learner.model.parameters())
    return first.register_hook(lambda g: g * float("inf"))


def _inf_weight(learner):
    real = learner.optimizer.step

    def step(*a, **k):
        real(*a, **k)
        with torch.no_grad():
            next(learner.model.parameters())[0, 0, 0, 0] = float("inf")
    learner.optimizer.step = step


@pytest.mark.parametrize("fault", ["loss", "gradient", "weight"])
def test_non_finite_step_is_skipped_and_the_model_kept(fault, pretrained, monkeypatch):
    learner = trained(pretrained, n_frames=3)  # Adam has state: the restore must keep it too
    before = state_digest(learner.state())
    adam, version, batches = adam_state(learner), learner.version, learner.batches
    if fault == "loss":
        _nan_loss(monkeypatch)
    elif fault == "gradient":
        _nan_gradient(learner)
    else:
        _inf_weight(learner)
    report = learner.observe("s", 4, list(frames(4, 2))[3])  # the same objects, one more frame
    assert report.skipped == 1 and not report.trained and report.loss is None
    assert learner.skipped == 1 and learner.last_skip == f"non-finite {fault}"
    assert (learner.version, learner.batches) == (version, batches)
    assert state_digest(learner.state()) == before
    assert same_adam(adam_state(learner), adam)
    assert all(np.isfinite(learner.losses))


def test_skipped_step_before_the_first_leaves_adam_empty(pretrained):
    learner = OnlineLearner("alexnet3", pretrained, CONFIG)
    _inf_weight(learner)
    for f, p in enumerate(frames(2, 2), start=1):
        learner.observe("s", f, p)
    assert learner.skipped == 1 and learner.batches == 0 and not learner.optimizer.state
    assert state_digest(learner.state()) == state_digest(pretrained)


def test_skipped_steps_reach_seq_done(pretrained, monkeypatch):
    from shared import protocol as P

    done = P.SeqDone(stream="s", seq="q", frames=3, triplets=4, batches=0, model_version=2,
                     skipped=2)
    assert P.decode(P.encode(done)) == done
    # Absent when 0: a run without faults sends the bytes it always did.
    plain = P.SeqDone(stream="s", seq="q", frames=3, triplets=4, batches=0, model_version=2)
    assert b"skipped" not in bytes(P.encode(plain)[0]) and P.decode(P.encode(plain)) == plain


# ------------------------------------------------------------------ saved weights


def test_saved_weights_load_with_their_digest_checked(pretrained, tmp_path):
    learner = trained(pretrained, n_frames=3)
    path = tmp_path / "SEQ.weights.npz"
    digest = save_weights(path, "alexnet3", learner.state(), version=learner.version)
    meta = json.loads(sidecar_path(path).read_text())
    assert meta["digest"] == digest and meta["model"] == "alexnet3"
    assert state_digest(load_pretrained("alexnet3", path, log=print)) == digest
    # One changed value: the file still loads as an .npz, but not as these weights.
    state = learner.state()
    state["0.bias"][0] += 1.0
    with open(path, "wb") as f:
        np.savez(f, **state)
    with pytest.raises(WeightsError, match="does not match its sidecar"):
        load_pretrained("alexnet3", path, log=print)
    sidecar_path(path).write_text(json.dumps({**meta, "model": "vgg16"}))
    with pytest.raises(WeightsError, match="says 'vgg16' weights"):
        load_pretrained("alexnet3", path, log=print)
    sidecar_path(path).unlink()  # without a sidecar: the names and shapes are still checked
    assert state_digest(load_pretrained("alexnet3", path, log=print)) == state_digest(state)


# ------------------------------------------------------------------ served: seq_start reset


def test_a_reset_is_checkpointed_before_its_ack(tmp_path):
    from test_server_replies import Server, empty_frame

    from shared import protocol as P

    srv = Server(CONFIG, checkpointer=C.Checkpointer(tmp_path, every=1, log=print))
    try:
        lr = srv.learner
        pretrained = state_digest(lr.state())
        for f, p in enumerate(frames(3, 2), start=1):  # the previous sequence's training
            lr.observe("earlier", f, p)
        srv.server.checkpointer.after_steps(lr)
        trained_state = lr.state()
        assert lr.batches >= 1 and state_digest(trained_state) != pretrained
        sock, name = srv.session()
        ack = srv.ask(sock, P.encode(P.SeqStart(stream=name, seq="second", reset=True)))
        assert isinstance(ack, P.Ack) and ack.model_version == lr.version
        # A learner that dies now (before the sequence's first checkpoint) resumes the reset.
        newest = C.manifests(tmp_path)[0]
        assert json.loads(newest.read_text())["version"] == ack.model_version
        fresh = OnlineLearner("alexnet3", trained_state, CONFIG)
        assert C.resume(tmp_path, fresh, log=print) == newest
        assert state_digest(fresh.state()) == pretrained and not fresh.optimizer.state
        assert isinstance(srv.ask(sock, empty_frame(name, "second", 1)), P.Ack)
    finally:
        srv.close()
