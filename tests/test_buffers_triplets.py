import numpy as np
import pytest
import torch

from learner_proc.buffers import Buffer, mutual_nearest_neighbours, update_buffers
from learner_proc.loss import cosine_triplet_loss
from learner_proc.triplets import Triplet, batch_patches, mine_triplets
from shared.distance import cosine_distance_np, paired_cosine_distance_torch


def unit(rows):
    a = np.asarray(rows, dtype=np.float32)
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def patches_for(frame, n):
    # Patch pixels encode (frame, detection) so tests can tell which patch went where.
    p = np.zeros((n, 2, 2, 3), dtype=np.uint8)
    for i in range(n):
        p[i, 0, 0] = (frame, i, 0)
    return p


def ident(patch):
    return int(patch[0, 0, 0]), int(patch[0, 0, 1])


def test_mutual_nearest_neighbours():
    dist = np.array([[0.1, 0.5, 0.9],
                     [0.2, 0.6, 0.3],  # nearest column 0, but column 0 prefers row 0
                     [0.8, 0.7, 0.25]])
    assert mutual_nearest_neighbours(dist) == [(0, 0), (2, 2)]
    assert mutual_nearest_neighbours(np.zeros((0, 3))) == []


def test_buffers_extend_only_mutual_nn_delete_others_start_new():
    d1 = unit([[1, 0, 0], [0, 1, 0]])
    bufs, newest = update_buffers([], d1, patches_for(1, 2), 1, maxlen=19)
    assert len(bufs) == 2 and newest == [0, 1]
    # Frame 2: det 0 close to buffer 0; det 1 nearest to buffer 0 too (not mutual); buffer 1
    # finds a det that prefers buffer 0, so buffer 1 is not extended and is deleted.
    d2 = unit([[1, 0.01, 0], [1, 0.2, 0.0]])
    bufs2, newest2 = update_buffers(bufs, d2, patches_for(2, 2), 2, maxlen=19)
    assert bufs2[0] is bufs[0] and len(bufs2[0]) == 2
    assert [ident(p) for p in bufs2[0].patches] == [(1, 0), (2, 0)]
    assert len(bufs2) == 2 and len(bufs2[1]) == 1 and bufs2[1].started == 2
    assert newest2 == [0, 1]


def test_buffer_keeps_last_L_patches():
    bufs = []
    for f in range(1, 26):
        bufs, _ = update_buffers(bufs, unit([[1, 0]]), patches_for(f, 1), f, maxlen=19)
    assert len(bufs) == 1 and bufs[0].full
    assert [ident(p)[0] for p in bufs[0].patches] == list(range(7, 26))


def full_buffer(frames=range(1, 20)):
    buf = Buffer.start(patches_for(frames[0], 1)[0], unit([[1, 0, 0]])[0], frames[0], 19)
    for f in frames[1:]:
        buf.patches.append(patches_for(f, 1)[0])
    return buf


def test_hard_triplet_anchor_oldest_positive_newest_negative_nearest():
    buf = full_buffer()
    frame = 19
    desc = unit([[1, 0, 0], [0, 1, 0], [0.9, 0.3, 0]])  # det 2 is nearest to the positive
    pats = patches_for(frame, 3)
    buf.patches[-1] = pats[0]
    [t] = mine_triplets([buf], [0], desc, pats)
    assert ident(t.anchor) == (1, 0)
    assert ident(t.positive) == (19, 0)
    assert ident(t.negative) == (19, 2)


def test_easy_positive_anchor_is_one_frame_back():
    buf = full_buffer()
    desc = unit([[1, 0, 0], [0, 1, 0]])
    pats = patches_for(19, 2)
    buf.patches[-1] = pats[0]
    [t] = mine_triplets([buf], [0], desc, pats, easy_positives=True)
    assert ident(t.anchor) == (18, 0) and ident(t.positive) == (19, 0)


def test_random_negative_is_another_detection_and_seeded():
    buf = full_buffer()
    desc = unit([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]])
    pats = patches_for(19, 4)
    buf.patches[-1] = pats[0]
    picks = [ident(mine_triplets([buf], [0], desc, pats, random_negatives=True,
                                 rng=np.random.default_rng(s))[0].negative)[1]
             for s in range(40)]
    assert 0 not in picks and set(picks) == {1, 2, 3}
    again = [ident(mine_triplets([buf], [0], desc, pats, random_negatives=True,
                                 rng=np.random.default_rng(s))[0].negative)[1]
             for s in range(40)]
    assert picks == again
    with pytest.raises(ValueError):
        mine_triplets([buf], [0], desc, pats, random_negatives=True)


def test_no_triplet_from_short_buffer_or_lonely_frame():
    buf = full_buffer(range(1, 10))
    desc = unit([[1, 0, 0], [0, 1, 0]])
    assert mine_triplets([buf], [0], desc, patches_for(9, 2)) == []
    assert mine_triplets([full_buffer()], [0], desc[:1], patches_for(19, 1)) == []


def test_triplet_formed_every_frame_while_full():
    bufs = []
    count = 0
    for f in range(1, 30):
        d = unit([[1, 0, 0], [0, 1, 0]])
        bufs, newest = update_buffers(bufs, d, patches_for(f, 2), f, maxlen=19)
        count += len(mine_triplets(bufs, newest, d, patches_for(f, 2)))
    assert count == 2 * (29 - 19 + 1)


def test_a_batch_describes_each_distinct_patch_once():
    pats = patches_for(19, 3)
    copy = pats[1].copy()  # equal pixels elsewhere in memory are the same patch
    batch = [Triplet(pats[0], pats[1], pats[2]), Triplet(pats[2], pats[0], copy)]
    unique, index = batch_patches(batch)
    assert len(unique) == 3
    for role, name in enumerate(("anchor", "positive", "negative")):
        for i, t in enumerate(batch):
            assert np.array_equal(unique[index[role, i]], getattr(t, name))
    assert index.tolist() == [[0, 2], [1, 0], [2, 1]]  # first seen, first row


def test_cosine_triplet_loss():
    a = torch.tensor([[1.0, 0.0]])
    p = torch.tensor([[1.0, 0.0]])
    n_far = torch.tensor([[-1.0, 0.0]])
    n_near = torch.tensor([[0.0, 1.0]])
    assert cosine_triplet_loss(a, p, n_far).item() == pytest.approx(0.0)
    # D(a,p)=0, D(a,n)=1: margin satisfied -> 0; with margin 1.5 -> 0.5.
    assert cosine_triplet_loss(a, p, n_near).item() == pytest.approx(0.0)
    assert cosine_triplet_loss(a, p, n_near, margin=1.5).item() == pytest.approx(0.5)
    # Mean over the batch: one active (0.3 + 0 - 0) and one inactive.
    loss = cosine_triplet_loss(torch.cat([a, a]), torch.cat([p, p]), torch.cat([a, n_far]))
    assert loss.item() == pytest.approx(0.15)


def test_paired_cosine_distance_is_row_by_row_and_agrees_with_numpy():
    a = unit([[1, 0], [1, 1], [0, 1]])
    b = unit([[1, 0], [-1, -1], [1, 0]])
    paired = paired_cosine_distance_torch(torch.from_numpy(a), torch.from_numpy(b))
    assert paired.shape == (3,)
    np.testing.assert_allclose(paired.numpy(), [0, 2, 1], atol=1e-6)
    np.testing.assert_allclose(paired.numpy(), np.diag(cosine_distance_np(a, b)), atol=1e-6)


def test_loss_gradient_pulls_positive_pushes_negative():
    a = torch.nn.functional.normalize(torch.tensor([[1.0, 0.2]]), dim=1)
    p = torch.nn.functional.normalize(torch.tensor([[0.5, 1.0]]), dim=1).requires_grad_()
    n = torch.nn.functional.normalize(torch.tensor([[1.0, 0.3]]), dim=1).requires_grad_()
    cosine_triplet_loss(a, p, n).backward()
    assert (p.grad @ a.T).item() < 0  # moving p along a lowers the loss
    assert (n.grad @ a.T).item() > 0
