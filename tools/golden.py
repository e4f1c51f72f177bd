"""Golden summaries of a recording: what a run must reproduce on any machine, and what only on
the machine kind that made it.

A deterministic run is bit-identical to itself on one float platform
(:func:`shared.runtime.float_platform`). Another CPU dispatches to other float kernels (AVX2
instead of AVX-512, say), so the learner's weights, losses and descriptors move in their last
bits, and so do the digests over them. Everything else must not move at all. A summary
therefore keeps, per message:

- ``fingerprint``: the whole message's bytes (:func:`tracker_proc.sinks.recording.fingerprint`),
  compared only when both sides ran on the same float platform;
- ``exact``: what must be equal everywhere. Every tracker message (patches and detector boxes
  are integers and inputs), every results file, and the header of every learner message minus
  its float-derived fields (``digest``, ``losses``);
- ``floats``: the float payloads, compared to a stated tolerance. A tensor is reduced to the
  norm of its change from a reference (the pretrained weights) and a 64-bucket signed
  count-sketch of that change, whose norm estimates the norm of a difference without storing
  the tensor (the sketch is linear and preserves norms in expectation).

Tolerances, set from a measurement: forcing AVX2 kernels (``ATEN_CPU_CAPABILITY=avx2
ONEDNN_MAX_CPU_ISA=AVX2``) on an AVX-512 machine changed the weight updates of the golden run
(4 Adam steps) by at most 1.0e-3 of their norm and its losses by at most 2.3e-6 relative. The
tolerances below are 10x and 400x that: loose enough for any CPU's kernels, tight enough that
a change to the learning arithmetic fails (a learning rate 2% higher fails at the first
weights message; a change to the triplets changes their counts, which must match exactly).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import msgpack
import numpy as np

from delta_tracking.replay import message_type
from shared import protocol as P
from tracker_proc.sinks.recording import Record

SKETCH_BUCKETS = 64
UPDATE_RTOL = 1e-2  # of the norm of a tensor's change from the reference
LOSS_RTOL = 1e-3
_FLOAT_FIELDS = {"weights": ("digest",), "welcome": ("digest",), "seq_done": ("losses",)}


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser on uint64: a hash of each index that any numpy computes alike."""
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def sketch(values: np.ndarray, buckets: int = SKETCH_BUCKETS) -> np.ndarray:
    """Signed count-sketch of ``values``: ``s[j] = sum of ±values[i]`` over the ``i`` hashed to
    bucket ``j``. Linear, and ``E |s(x)|² = |x|²``, so ``|s(a) - s(b)|`` estimates ``|a - b|``.
    """
    flat = np.asarray(values, dtype=np.float64).ravel()
    with np.errstate(over="ignore"):  # uint64 arithmetic wraps on purpose
        h = _mix(np.arange(flat.size, dtype=np.uint64))
    signs = np.where(h & np.uint64(1), 1.0, -1.0)
    return np.bincount((h >> np.uint64(1)) % np.uint64(buckets), weights=signs * flat,
                       minlength=buckets)


def _floats(x: np.ndarray, reference: np.ndarray | None) -> dict:
    delta = np.asarray(x, np.float64) - (0.0 if reference is None else reference)
    return {"norm": float(np.linalg.norm(delta)), "sketch": sketch(delta).tolist()}


def summarize(rec: Record, reference: Mapping[str, np.ndarray]) -> dict:
    """The golden summary of one recorded message (see the module docstring)."""
    kind = "result" if rec.direction == "result" else message_type(rec.parts)
    out = {"type": kind, "seq": rec.seq,
           # A learner message's position is the tracker frame it arrived during: timing, not
           # content. Only its order among the learner's messages is deterministic.
           "frame": None if rec.direction == "l2t" else rec.frame,
           "fingerprint": rec.fingerprint()}
    if rec.direction != "l2t":
        out["exact"] = rec.fingerprint()
        return out
    head = msgpack.unpackb(rec.parts[0], raw=False)
    for key in _FLOAT_FIELDS.get(out["type"], ()):
        head.pop(key, None)
    out["exact"] = head
    msg = P.decode(rec.parts)
    if isinstance(msg, P.Weights):
        out["floats"] = {k: _floats(v, reference.get(k)) for k, v in sorted(msg.tensors.items())}
    elif isinstance(msg, P.SeqDone):
        out["floats"] = {"losses": list(msg.losses)}
    elif isinstance(msg, P.Descriptors):
        out["floats"] = {"descriptors": _floats(msg.descriptors, None)}
    return out


def _float_differences(where: str, want: dict, got: dict) -> list[str]:
    if set(want) != set(got):
        return [f"{where}: float payloads {sorted(got)}, golden has {sorted(want)}"]
    out = []
    for name, w in want.items():
        g = got[name]
        if name == "losses":
            bad = [i for i, (a, b) in enumerate(zip(w, g, strict=False))
                   if not math.isclose(a, b, rel_tol=LOSS_RTOL)]
            if len(w) != len(g) or bad:
                out.append(f"{where}: losses {g} differ from the golden {w} by more than "
                           f"{LOSS_RTOL:g} relative")
            continue
        err = float(np.linalg.norm(np.subtract(g["sketch"], w["sketch"])))
        scale = max(w["norm"], 1e-12)
        if err > UPDATE_RTOL * scale or not math.isclose(g["norm"], w["norm"],
                                                         rel_tol=UPDATE_RTOL, abs_tol=1e-12):
            out.append(f"{where}: {name!r} changed by |Δ| {g['norm']:.6g} (golden "
                       f"{w['norm']:.6g}), differing from the golden by ~{err / scale:.2e} of "
                       f"that, tolerance {UPDATE_RTOL:g}")
    return out


def compare(want: Mapping[str, list[dict]], got: Mapping[str, list[dict]], *,
            bit_exact: bool) -> list[str]:
    """Differences between two recordings' summaries, per direction; empty when they agree.

    ``bit_exact``: both were made on the same float platform, so whole messages must also be
    byte-identical.
    """
    problems: list[str] = []
    for direction in ("t2l", "l2t", "result"):
        w, g = want.get(direction, []), got.get(direction, [])
        for i, (a, b) in enumerate(zip(w, g, strict=False)):
            where = f"{direction} message {i} ({a['type']}, sequence {a['seq']!r}, frame " \
                    f"{a['frame']})"
            if (a["type"], a["seq"], a["frame"]) != (b["type"], b["seq"], b["frame"]):
                problems.append(f"{where}: got {b['type']} of {b['seq']!r} at frame {b['frame']}")
            elif a["exact"] != b["exact"]:
                problems.append(f"{where}: differs from the golden run: {b['exact']} vs "
                                f"{a['exact']}")
            else:
                problems += _float_differences(where, a.get("floats", {}), b.get("floats", {}))
                if bit_exact and a["fingerprint"] != b["fingerprint"]:
                    problems.append(f"{where}: not byte-identical on the platform that made "
                                    f"the golden file ({b['fingerprint'][:16]} vs "
                                    f"{a['fingerprint'][:16]})")
            if problems:
                return problems  # the first divergence explains the rest
        if len(w) != len(g):
            return [f"{direction}: {len(g)} messages, golden has {len(w)}"]
    return problems
