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
    assert out.labels is None and "labels" not in msgpack.unpackb(parts[0])  # optional


def test_frame_labels_roundtrip():
    patches = np.zeros((2, 4, 4, 3), np.uint8)
    msg = P.Frame(stream="s", seq="q", frame=7, boxes=np.zeros((2, 4)), patches=patches,
                  labels_frame=6, labels=(3, 0, 12))
    out = roundtrip(msg)
    assert out.labels == (3, 0, 12) and out.labels_frame == 6
    head, _ = P.encode(P.Frame(stream="s", seq="q", frame=2, boxes=np.zeros((0, 4)),
                               patches=np.zeros((0, 4, 4, 3), np.uint8), labels_frame=1,
                               labels=()))
    assert P.decode([head, b""]).labels == ()  # a frame of no patches: none to label


def test_frame_descriptors_roundtrip_and_are_checked():
    """A tracker's own descriptors ride as a second buffer, named by 'dim'; a hello and a
    welcome that do not offer or take them send exactly the bytes they always did."""
    patches = np.zeros((2, 4, 4, 3), np.uint8)
    d = np.eye(2, 5, dtype=np.float32)
    msg = P.Frame(stream="s", seq="q", frame=7, boxes=np.zeros((2, 4)), patches=patches,
                  descriptors=d, descriptors_version=3)
    parts = P.encode(msg)
    assert len(parts) == 3 and msgpack.unpackb(parts[0])["dim"] == 5
    out = roundtrip(msg)
    np.testing.assert_array_equal(out.descriptors, d)
    assert out.descriptors_version == 3
    plain = roundtrip(P.Frame(stream="s", seq="q", frame=7, boxes=np.zeros((2, 4)),
                              patches=patches))
    assert plain.descriptors is None and plain.descriptors_version == 0
    head, pbuf, dbuf = (bytes(memoryview(p).cast("B")) for p in parts)
    with pytest.raises(P.ProtocolError, match="descriptor buffer has 36 bytes"):
        P.decode([head, pbuf, dbuf[:-4]])
    with pytest.raises(P.ProtocolError, match="expected a patch buffer and a descriptor"):
        P.decode([head, pbuf])
    bad = np.full((2, 5), np.nan, np.float32).tobytes()
    with pytest.raises(P.ProtocolError, match="non-finite"):
        P.decode([head, pbuf, bad])
    hello = P.Hello(stream="s", model="alexnet3", patch_size=227)
    assert "descriptors" not in msgpack.unpackb(P.encode(hello)[0])
    offered = roundtrip(P.Hello(stream="s", model="alexnet3", patch_size=227,
                                descriptors=True))
    assert offered.descriptors is True and roundtrip(hello).descriptors is False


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
    P.SeqStart(stream="cam1", seq="PETS", buffer_length=5),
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


def test_seq_start_buffer_length_is_optional_and_never_1():
    """Left out at 0 (a peer that never asks sends the bytes it always did); 1 would make an
    anchor its own positive."""
    plain = P.SeqStart(stream="s", seq="q")
    assert "buffer_length" not in msgpack.unpackb(P.encode(plain)[0])
    assert roundtrip(plain).buffer_length == 0
    head = msgpack.unpackb(P.encode(P.SeqStart(stream="s", seq="q", buffer_length=2))[0])
    assert head["buffer_length"] == 2
    with pytest.raises(P.ProtocolError, match="'buffer_length' must be 0 or at least 2, got 1"):
        P.decode([msgpack.packb({**head, "buffer_length": 1})])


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
    ([header(type="frame", stream="s", seq="q", frame=3, count=0, patch_size=0, boxes=[],
             labels=[1, -2], labels_frame=2), b""], "ints in 0..2"),
    ([header(type="frame", stream="s", seq="q", frame=3, count=0, patch_size=0, boxes=[],
             labels=[True], labels_frame=2), b""], "ints in 0..2"),
    ([header(type="frame", stream="s", seq="q", frame=3, count=0, patch_size=0, boxes=[],
             labels=[1], labels_frame=3), b""], "labels_frame 3 is not before frame 3"),
    ([header(type="frame", stream="s", seq="q", frame=3, count=0, patch_size=0, boxes=[],
             labels=[1]), b""], "missing field 'labels_frame'"),
    ([header(type="frame", stream="s", seq="q", frame=3, count=0, patch_size=0, boxes=[],
             labels=[0] * 513, labels_frame=2), b""], "at most 512"),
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


# ------------------------------------------------------- PROTOCOL.md §2/§4 made exact (issue 6)


def test_frame_number_zero_is_malformed_but_ack_frame_zero_is_not():
    head = dict(type="frame", stream="s", seq="q", count=0, patch_size=0, boxes=[])
    with pytest.raises(P.ProtocolError, match=r"'frame' out of range 1\.\."):
        P.decode([header(**head, frame=0), b""])
    assert P.decode([header(**head, frame=1), b""]).frame == 1
    assert P.decode([header(type="ack", stream="s", seq="q", frame=0, model_version=0)]).frame == 0


@pytest.mark.parametrize("boxes", [[-3, -7.5, 10, 20], [-(2**63), 2**64 - 1, 0, -1],
                                   [2**53 + 1, -0.0, 1e300, -1e300]])
def test_box_values_are_any_finite_numbers_negative_ints_included(boxes):
    msg = P.decode([header(type="frame", stream="s", seq="q", frame=1, count=1, patch_size=1,
                           boxes=boxes), b"\0" * 3])
    np.testing.assert_array_equal(msg.boxes, np.asarray(boxes, dtype=np.float64).reshape(1, 4))


@pytest.mark.parametrize("side", [0, 7, 227])
def test_describe_of_no_patches_is_well_formed(side):
    msg = P.decode([header(type="describe", stream="s", request=1, count=0, patch_size=side),
                    b""])
    assert isinstance(msg, P.Describe) and msg.patches.shape[0] == 0
    parts = P.encode(P.Descriptors(stream="s", request=1, model_version=0,
                                   descriptors=np.zeros((0, 9216), np.float32)))
    assert msgpack.unpackb(parts[0])["dim"] == 9216  # D, also for no rows
    out = P.decode([parts[0], np.asarray(parts[1]).tobytes()])
    assert out.descriptors.shape == (0, 9216)


def _bye(*pairs: bytes) -> bytes:
    """A bye header built by hand from already-packed key/value pairs (msgpack-python cannot
    pack a map with a repeated key)."""
    body = [b"\xa1v\x01", b"\xa4type\xa3bye", *pairs]
    return bytes([0x80 | len(body)]) + b"".join(body)


@pytest.mark.parametrize("raw,match", [
    (_bye(b"\xa6stream\xa1s", b"\xa6stream\xa1t"), "'stream' twice"),
    (_bye(b"\xa6stream\xa1s", b"\xa1v\x01"), "'v' twice"),
    (_bye(b"\xa6stream\xa1s", b"\xa1x\x82\xa1a\x01\xa1a\x02"), "'a' twice"),  # nested map
    (_bye(b"\xa6stream\xa1s", b"\xa1x\xc4\x00"), "bin"),  # zero-length bin value
    (_bye(b"\xa6stream\xa1s", b"\xc4\x00\x01"), "str"),  # zero-length bin key
    (_bye(b"\xa6stream\xa1s", b"\xa1x\x92\x01\xc4\x00"), "bin"),  # in an array
    (_bye(b"\xa6stream\xa1s", b"\xa1x\xc7\x00\x05"), "ext"),  # zero-length ext
    (_bye(b"\xa6stream\xa1s", b"\xa1x\xd4\x05\x00"), "ext"),
    (b"\xc7\x00\x05", "ext"),
])
def test_repeated_keys_bin_and_ext_are_refused_at_any_depth(raw, match):
    with pytest.raises(P.ProtocolError, match=match):
        P.decode([raw])


def test_hand_built_header_without_repeats_decodes():
    assert P.decode([_bye(b"\xa6stream\xa1s", b"\xa1x\x82\xa1a\x01\xa1b\x92\x01\xa0")]) == P.Bye(
        stream="s")


def test_repeated_key_in_a_tensor_spec_is_refused():
    tensors = {"w": np.ones(2, np.float32)}
    msg = P.weights_message("alexnet3", 1, tensors)
    parts = [bytes(memoryview(p).cast("B")) for p in P.encode(msg)]
    spec = b"\x83\xa4name\xa1w\xa5dtype\xa3<f4\xa5shape\x91\x02"
    assert spec in parts[0]
    twice = spec.replace(b"\x83", b"\x84", 1) + b"\xa4name\xa1w"
    with pytest.raises(P.ProtocolError, match="'name' twice"):
        P.decode([parts[0].replace(spec, twice), parts[1]])


def test_part_view_of_empty_and_shaped_buffers():
    # A frame without detections sends (0, S, S, 3) patches: recordings and fingerprints take it.
    assert P.part_view(np.zeros((0, 227, 227, 3), np.uint8)).nbytes == 0
    assert P.part_bytes(np.arange(6, dtype="<u2").reshape(2, 3)) == np.arange(6, dtype="<u2"
                                                                             ).tobytes()
    parts = P.encode(P.Frame(stream="s", seq="q", frame=1, boxes=np.zeros((0, 4)),
                             patches=np.zeros((0, 227, 227, 3), np.uint8)))
    assert [P.part_bytes(p) for p in parts][1] == b""
