import msgpack
import numpy as np
import pytest

from shared import protocol as P
from shared.digest import state_digest


def roundtrip(msg):
    parts = [bytes(memoryview(p).cast("B")) if not isinstance(p, bytes) else p
             for p in P.encode(msg)]
    return P.decode(parts)


def test_frame_roundtrip_is_raw_uint8_buffer():
    rng = np.random.default_rng(0)
    patches = rng.integers(0, 256, (3, 227, 227, 3), dtype=np.uint8)
    boxes = rng.random((3, 4)) * 100
    msg = P.Frame(stream="s", seq="q", frame=7, boxes=boxes, patches=patches)
    parts = P.encode(msg)
    assert len(parts) == 2 and parts[1].nbytes == patches.nbytes
    assert np.shares_memory(parts[1], patches)  # no copy on the way out
    out = roundtrip(msg)
    assert out.frame == 7 and out.stream == "s" and out.seq == "q"
    np.testing.assert_array_equal(out.patches, patches)
    np.testing.assert_allclose(out.boxes, boxes)


def test_weights_roundtrip_checks_digest():
    tensors = {"0.weight": np.arange(24, dtype=np.float32).reshape(2, 3, 2, 2),
               "0.bias": np.ones(2, dtype=np.float32)}
    msg = P.weights_message("alexnet3", 5, tensors, stream="s", seq="q", frame=9)
    out = roundtrip(msg)
    assert out.version == 5 and out.digest == state_digest(tensors) and out.frame == 9
    for k, v in tensors.items():
        np.testing.assert_array_equal(out.tensors[k], v)
    parts = [bytes(memoryview(p).cast("B")) if not isinstance(p, bytes) else p
             for p in P.encode(msg)]
    corrupt = bytearray(parts[1])
    corrupt[0] ^= 1
    with pytest.raises(P.ProtocolError, match="digest"):
        P.decode([parts[0], bytes(corrupt), parts[2]])


def test_digest_depends_on_names_values_and_shapes():
    a = {"x": np.zeros(4, np.float32)}
    assert state_digest(a) == state_digest({"x": np.zeros(4, np.float32)})
    assert state_digest(a) != state_digest({"y": np.zeros(4, np.float32)})
    assert state_digest(a) != state_digest({"x": np.zeros((2, 2), np.float32)})
    assert state_digest(a) != state_digest({"x": np.array([0, 0, 0, 1e-30], np.float32)})


@pytest.mark.parametrize("msg", [
    P.Hello(stream="cam1", model="alexnet3", patch_size=227, norm="imagenet"),
    P.SeqStart(stream="cam1", seq="PETS", reset=False),
    P.Ack(stream="cam1", seq="PETS", frame=3, model_version=2),
    P.SeqEnd(stream="cam1", seq="PETS", frames=10),
    P.SeqDone(stream="cam1", seq="PETS", frames=10, triplets=40, batches=2, model_version=3,
              losses=[0.25, 0.125]),
    P.GetWeights(stream="cam1"),
    P.Bye(stream="cam1"),
    P.Error(code="bad_message", message="nope", about="frame"),
    P.Welcome(stream="c", model="alexnet3", patch_size=227, norm="imagenet", model_version=0,
              digest="ab", batch_size=20, buffer_length=19),
])
def test_plain_messages_roundtrip(msg):
    assert roundtrip(msg) == msg


def test_descriptors_roundtrip():
    d = np.random.default_rng(1).random((4, 16)).astype(np.float32)
    out = roundtrip(P.Descriptors(stream="s", request=3, model_version=1, descriptors=d))
    np.testing.assert_array_equal(out.descriptors, d)


def header(**fields):
    return msgpack.packb({"v": P.PROTOCOL_VERSION, **fields})


@pytest.mark.parametrize("parts,match", [
    ([], "empty"),
    ([b"\xc1"], "msgpack"),
    ([msgpack.packb([1, 2])], "map"),
    ([msgpack.packb({"v": 99, "type": "hello"})], "version 99"),
    ([header(type="nope")], "unknown message type"),
    ([header(type="hello", stream="s", model="alexnet3", norm="imagenet")], "patch_size"),
    ([header(type="hello", stream="s", model="alexnet3", norm="imagenet", patch_size="227")],
     "must be int"),
    ([header(type="ack", stream="s", seq="q", frame=True, model_version=1)], "bool"),
    ([header(type="ack", stream="s", seq="q", frame=-1, model_version=1)], "out of range"),
    ([header(type="frame", stream="s", seq="q", frame=1, count=2, patch_size=4,
             boxes=[0] * 8), b"x" * 10], "patch buffer has 10 bytes"),
    ([header(type="frame", stream="s", seq="q", frame=1, count=1, patch_size=2,
             boxes=[0, 0, 1]), b"x" * 12], "4 numbers"),
    ([header(type="frame", stream="s", seq="q", frame=1, count=1, patch_size=2,
             boxes=[0, 0, 1, float("nan")]), b"x" * 12], "non-finite"),
    ([header(type="frame", stream="s", seq="q", frame=1, count=9999, patch_size=2,
             boxes=[])], "count"),
    ([header(type="bye", stream="s"), b"extra"], "no buffers"),
    ([header(type="bye", stream="")], "characters"),
    ([header(type="weights", model="a", version=1, digest="x", frame=0,
             tensors=[{"name": "w", "dtype": "<f4", "shape": [2]}]), b"\0" * 7], "needs 8"),
    ([header(type="weights", model="a", version=1, digest="x", frame=0,
             tensors=[{"name": "w", "dtype": "O", "shape": [2]}]), b"\0" * 8], "dtype"),
])
def test_malformed_messages_are_refused_with_a_reason(parts, match):
    with pytest.raises(P.ProtocolError, match=match):
        P.decode(parts)
