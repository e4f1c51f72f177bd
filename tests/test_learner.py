"""OnlineLearner driven directly: batching, optimisation steps, reset, ablation flags."""

from collections import OrderedDict

import numpy as np
import pytest

from learner_proc.buffers import update_track_buffers
from learner_proc.learner import OnlineLearner
from shared.config import LearnerConfig
from shared.digest import state_digest
from shared.weights import load_pretrained


@pytest.fixture(scope="module")
def pretrained():
    return load_pretrained("alexnet3")


def frames(n_frames, n_objects, seed=0):
    """Near-identical grey objects with noise: buffers extend every frame, and the triplets are
    hard enough (negatives close to the anchor) for the loss to be positive."""
    rng = np.random.default_rng(seed)
    colours = 100 + 20 * np.arange(n_objects)[:, None] + rng.integers(-3, 4, (n_objects, 3))
    for _ in range(n_frames):
        noise = rng.integers(-8, 9, (n_objects, 227, 227, 3))
        yield np.clip(colours[:, None, None, :] + noise, 0, 255).astype(np.uint8)


def test_one_step_per_20_triplets_and_leftovers_wait(pretrained):
    learner = OnlineLearner("alexnet3", pretrained, LearnerConfig(buffer_length=3, batch_size=4))
    before = state_digest(learner.state())
    reports = [learner.observe("s", f, p) for f, p in enumerate(frames(6, 3), start=1)]
    # Buffers are full from frame 3: 3 triplets a frame on frames 3..6 = 12 -> 3 steps of 4.
    assert [r.triplets for r in reports] == [0, 0, 3, 3, 3, 3]
    assert learner.batches == 3 and learner.version == 3 and not learner.pending
    assert [r.trained for r in reports] == [False, False, False, True, True, True]
    assert all(np.isfinite(learner.losses)) and max(learner.losses) > 0
    assert state_digest(learner.state()) != before


def test_descriptors_given_are_used_as_if_computed(pretrained):
    """A caller that described the frame with the current weights may hand the descriptors in:
    the same buffers, triplets and steps as describing here, and no describing is done."""
    config = LearnerConfig(buffer_length=3, batch_size=4)
    own, given = OnlineLearner("alexnet3", pretrained, config), OnlineLearner("alexnet3",
                                                                               pretrained, config)
    for f, p in enumerate(frames(6, 3), start=1):
        d = given.describe(p)  # before this frame's step, as the caller would have them
        a = own.observe("s", f, p)
        b = given.observe("s", f, p, descriptors=d)
        assert (a.triplets, a.trained) == (b.triplets, b.trained)
    assert own.batches == given.batches == 3
    assert state_digest(own.state()) == state_digest(given.state())
    assert given.streams["s"].describe_s == 0 < own.streams["s"].describe_s


def test_the_trackers_identities_label_triplets_across_gaps(pretrained):
    """Frames 1, 3, 5: every gap breaks the selective buffers, which never fill, but the
    tracker's identities do: at the third labelled frame each identity's buffer is full."""
    learner = OnlineLearner("alexnet3", pretrained, LearnerConfig(buffer_length=3, batch_size=4))
    gen = frames(3, 3)
    mined = []
    for f in (1, 3, 5):
        assert learner.observe("s", f, next(gen)).triplets == 0
        mined.append(learner.label("s", f, [7, 0, 9]))
    assert mined == [0, 0, 2] and len(learner.pending) == 2  # identity 0 is none
    st = learner.streams["s"]
    assert st.labelled == st.triplets == 2 and list(st.tracks) == [7, 9]
    assert learner.label("s", 5, [7, 0, 9]) == 0  # labelled once
    assert learner.label("s", 3, [7, 0, 9]) == 0  # not the frame observed last: stale
    learner.observe("s", 6, next(frames(1, 3, seed=1)))
    with pytest.raises(ValueError, match="2 labels for the 3 patches of frame 6"):
        learner.label("s", 6, [7, 9])
    learner.observe("s", 7, np.zeros((0, 227, 227, 3), np.uint8))
    with pytest.raises(ValueError, match="1 labels for the 0 patches of frame 7"):
        learner.label("s", 7, [7])  # a frame of no patches is counted too
    assert learner.label("s", 7, []) == 0


def test_a_stream_may_ask_for_shorter_buffers(pretrained):
    """A stream that asked for buffers of 2 (seq_start's buffer_length: a slow camera) gets
    triplets from its second frame on, its own and its identities', while another stream keeps
    the learner's 3; a longer ask leaves the learner's, a reset keeps the ask, the next sequence
    forgets it."""
    learner = OnlineLearner("alexnet3", pretrained, LearnerConfig(buffer_length=3, batch_size=99),
                            learn=False)
    learner.start_sequence("slow", buffer_length=2)
    learner.start_sequence("long", buffer_length=50)
    own = {name: [] for name in ("slow", "long", "plain")}
    for f, p in enumerate(frames(3, 2), start=1):
        for name in own:
            own[name].append(learner.observe(name, f, p).triplets)
    assert own == {"slow": [0, 2, 2], "long": [0, 0, 2], "plain": [0, 0, 2]}
    assert [learner.buffer_length(n) for n in own] == [2, 3, 3]
    for f in (5, 7):  # gaps: only the identities bridge them
        learner.observe("slow", f, next(frames(1, 2, seed=f)))
        assert learner.label("slow", f, [4, 0]) == (f == 7)
    learner.reset()
    assert learner.buffer_length("slow") == 2
    learner.start_sequence("slow")
    assert learner.buffer_length("slow") == 3


def test_a_crowd_beyond_capacity_keeps_every_identity_it_labels():
    tracks: OrderedDict = OrderedDict()
    patches = np.zeros((6, 2, 2, 3), np.uint8)
    update_track_buffers(tracks, [1, 2], patches[:2], maxlen=3, capacity=4)
    for _ in range(3):
        full = update_track_buffers(tracks, [3, 4, 5, 6, 7, 8], patches, maxlen=3, capacity=4)
    assert list(tracks) == [3, 4, 5, 6, 7, 8]  # 1 and 2 went first; none of this frame's
    assert [i for _, i in full] == [0, 1, 2, 3, 4, 5]  # all six fill, in three frames


def test_labels_add_no_triplet_a_selective_buffer_already_made(pretrained):
    learner = OnlineLearner("alexnet3", pretrained, LearnerConfig(buffer_length=3, batch_size=99))
    own = []
    for f, p in enumerate(frames(5, 3), start=1):
        own.append(learner.observe("s", f, p).triplets)
        assert learner.label("s", f, [1, 2, 3]) == 0
    assert own == [0, 0, 3, 3, 3]  # the same positives the identities' buffers would give
    assert learner.streams["s"].labelled == 0 and len(learner.streams["s"].tracks) == 3


def test_a_step_on_distinct_patches_equals_the_step_on_all_of_them(pretrained):
    """Negatives that are other triplets' positives are described once: the loss and the
    weights after the step are those of the step that describes all 3 x 20 patches."""
    import torch

    from learner_proc.loss import cosine_triplet_loss
    from learner_proc.triplets import Triplet
    from shared.models import build_model, embed, to_input

    p = np.random.default_rng(3).integers(0, 256, (21, 227, 227, 3), dtype=np.uint8)
    # Each triplet's negative is the next one's positive, as in a frame with many full buffers.
    batch = [Triplet(p[20 - i], p[i], p[(i + 1) % 20]) for i in range(20)]
    learner = OnlineLearner("alexnet3", pretrained)
    loss = learner.train_step(batch)
    assert learner.step_patches == 21  # not 60

    torch.manual_seed(0)
    model = build_model("alexnet3", pretrained)
    optimizer = torch.optim.Adam(model.parameters(), lr=LearnerConfig().lr)
    x = to_input(np.stack([t.anchor for t in batch] + [t.positive for t in batch]
                          + [t.negative for t in batch]))
    emb = embed(model.train(), x)
    ref = cosine_triplet_loss(emb[:20], emb[20:40], emb[40:], LearnerConfig().margin)
    ref.backward()
    optimizer.step()
    assert loss == pytest.approx(float(ref.detach()), rel=1e-5)
    # Adam moves a weight by about lr at most: a twentieth of that is rounding (the two
    # describe batches of different sizes), a wrong gradient would move it by a whole step.
    mine, lr = learner.state(), LearnerConfig().lr
    for k, v in model.state_dict().items():
        np.testing.assert_allclose(mine[k], v.detach().numpy(), rtol=1e-4, atol=lr / 20)


def test_reset_restores_pretrained_and_bumps_version(pretrained):
    learner = OnlineLearner("alexnet3", pretrained, LearnerConfig(buffer_length=2, batch_size=2))
    for f, p in enumerate(frames(3, 2), start=1):
        learner.observe("s", f, p)
    assert learner.batches >= 1
    v = learner.version
    learner.reset()
    assert learner.version == v + 1
    assert state_digest(learner.state()) == state_digest(pretrained)
    assert learner.streams["s"].buffers == []


def test_frame_gap_breaks_buffers(pretrained):
    learner = OnlineLearner("alexnet3", pretrained, LearnerConfig(buffer_length=3), learn=False)
    gen = frames(4, 2)
    learner.observe("s", 1, next(gen))
    learner.observe("s", 2, next(gen))
    assert max(len(b) for b in learner.streams["s"].buffers) == 2
    learner.observe("s", 4, next(gen))  # frame 3 never arrived
    assert max(len(b) for b in learner.streams["s"].buffers) == 1
    assert learner.streams["s"].gaps == 1
    assert learner.batches == 0  # learn=False mines but never steps


def test_streams_have_their_own_buffers(pretrained):
    learner = OnlineLearner("alexnet3", pretrained, LearnerConfig(buffer_length=2, batch_size=100))
    a, b = frames(2, 2, seed=1), frames(2, 3, seed=2)
    learner.observe("a", 1, next(a))
    learner.observe("b", 1, next(b))
    learner.observe("a", 2, next(a))
    assert len(learner.streams["a"].buffers) == 2 and len(learner.streams["b"].buffers) == 3
    assert learner.streams["a"].triplets == 2 and len(learner.pending) == 2
