"""The online learner: buffers per stream, triplets into batches, one Adam step per batch."""

from __future__ import annotations

import time
from collections import OrderedDict, deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from learner_proc.buffers import Buffer, update_buffers, update_track_buffers
from learner_proc.loss import cosine_triplet_loss
from learner_proc.triplets import (
    Triplet,
    batch_patches,
    mine_labelled_triplets,
    mine_triplets,
)
from shared.archs import arch_spec
from shared.config import LearnerConfig
from shared.models import (
    autocast,
    build_model,
    describe,
    embed,
    load_state,
    model_state,
    to_input,
)

TRACK_BUFFERS = 64  # identities a stream's self-labelling remembers, the least recent forgotten


@dataclass
class StreamState:
    """What the learner keeps for one tracker stream."""

    buffers: list[Buffer] = field(default_factory=list)
    last_frame: int | None = None
    frames: int = 0
    triplets: int = 0
    gaps: int = 0
    # Self-labelling from the tracker's identities (OnlineLearner.label): a buffer per
    # identity, and the last frame observed, whose labels come with the next frame.
    tracks: OrderedDict[int, deque] = field(default_factory=OrderedDict)
    last: tuple[int, np.ndarray, np.ndarray, set[int]] | None = field(default=None, repr=False)
    labelled: int = 0  # triplets of the tracker's identities (counted in triplets too)
    # The most patches its buffers hold, when the stream asked for fewer than the learner's
    # (seq_start's buffer_length); 0: the learner's.
    buffer_length: int = 0

    def forget(self) -> None:
        """Drop what was learned from the stream's frames so far: buffers and identities."""
        self.buffers, self.tracks, self.last = [], OrderedDict(), None

    # Wall time of this stream's work (for the log; never sent, so replays stay exact).
    describe_s: float = 0.0
    train_s: float = 0.0
    steps: int = 0  # optimisation steps this stream's frames completed
    step_patches: int = 0  # distinct patches those steps described (3 a triplet at most)


@dataclass(frozen=True)
class StepReport:
    """What observing one frame did."""

    triplets: int  # triplets mined from this frame
    trained: bool  # whether a batch was completed and an optimisation step taken
    loss: float | None = None
    skipped: int = 0  # batches whose step was skipped: a non-finite loss, gradient or weight


class OnlineLearner:
    """Trains one descriptor model from the frames of any number of streams.

    Each stream has its own selective buffers; triplets from all streams fill one shared batch,
    and every full batch costs one Adam step, after which it is discarded. ``version`` counts the
    distinct weight states the learner has held: it increases on every step and every reset.

    A step whose loss, gradients or resulting weights are not all finite is skipped: the model
    and Adam's state stay as they were before it (``skipped`` counts them, ``last_skip`` says
    why), the version does not move, and its batch is discarded like any other.

    Parameters
    ----------
    arch : "alexnet3" or "vgg16"
    pretrained : the state every reset returns to
    config : LearnerConfig
    device : where the model runs
    precision : "fp32" or "bf16", what the CNN computes in (:func:`shared.models.autocast`)
    train_threads : torch threads for optimisation steps (0: those of the process). A tracker
        that waits for the learner leaves its core idle while the learner trains, so steps may
        use more threads than describing does; a fixed count keeps results repeatable.
    learn : False observes and mines but never steps (for measurements)
    """

    def __init__(self, arch: str, pretrained: Mapping[str, np.ndarray],
                 config: LearnerConfig | None = None, device: torch.device | str = "cpu",
                 learn: bool = True, precision: str = "fp32", train_threads: int = 0) -> None:
        self.arch = arch
        self.config = config or LearnerConfig()
        self.device = torch.device(device)
        self.precision = precision
        self.train_threads = train_threads
        self.learn = learn
        self._pretrained = {k: np.array(v, dtype=np.float32, copy=True)
                            for k, v in pretrained.items()}
        self.model = build_model(arch, self._pretrained).to(self.device)
        self.streams: dict[str, StreamState] = {}
        self.version = 0
        self.batches = 0
        self.step_patches = 0  # distinct patches the last step described
        self.skipped = 0
        self.last_skip = ""
        self.losses: list[float] = []
        self.reset(bump=False)

    def reset(self, bump: bool = True) -> None:
        """Back to the pretrained weights with a fresh optimiser and no pending triplets."""
        load_state(self.model, self._pretrained)
        self.model.train()
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.config.lr)
        self.pending: list[Triplet] = []
        self.rng = np.random.default_rng(self.config.seed)
        for state in self.streams.values():
            state.forget()
        if bump:
            self.version += 1

    def stream(self, name: str) -> StreamState:
        return self.streams.setdefault(name, StreamState())

    def start_sequence(self, name: str, buffer_length: int = 0) -> None:
        """Forget a stream's buffers: a new sequence shares no objects with the last. With
        ``buffer_length``, its buffers hold at most that many patches (never more than the
        config's): a slow camera's frames lie further apart in time, so that the paper's 19
        would put positives far from their anchors and leave short tracks without triplets."""
        self.streams[name] = StreamState(buffer_length=buffer_length)

    def buffer_length(self, stream: str) -> int:
        """Patches a full buffer of ``stream`` holds."""
        asked = self.stream(stream).buffer_length
        own = self.config.buffer_length
        return min(asked, own) if asked else own

    def drop_stream(self, name: str) -> None:
        self.streams.pop(name, None)

    def state(self) -> dict[str, np.ndarray]:
        return model_state(self.model)

    def describe(self, patches: np.ndarray) -> np.ndarray:
        """Descriptors of ``(N, S, S, 3)`` uint8 RGB ``patches`` with the current weights: an
        ``(N, D)`` float32 array of unit rows (``(0, D)`` for no patches). Learns nothing and
        changes no buffer, triplet or version."""
        if len(patches) == 0:
            return np.zeros((0, arch_spec(self.arch).dim), dtype=np.float32)
        self.model.eval()
        return describe(self.model, patches, self.device, precision=self.precision)

    def observe(self, stream: str, frame: int, patches: np.ndarray,
                descriptors: np.ndarray | None = None) -> StepReport:
        """Take in one frame of one stream; maybe take an optimisation step.

        A frame number that does not follow the stream's previous one (frames dropped upstream)
        breaks every buffer of that stream, since mutual nearest neighbours across a gap are not
        the same evidence. ``descriptors``: the patches' descriptors under the current weights,
        where the caller has them already (a single-process loop that just described the frame
        with them); otherwise they are computed here.
        """
        st = self.stream(stream)
        if st.last_frame is not None and frame != st.last_frame + 1:
            st.buffers = []
            st.gaps += 1
        st.last_frame = frame
        st.frames += 1
        if len(patches) == 0:
            st.buffers = []
            st.last = (frame, patches, np.zeros((0, 0), np.float32), set())  # labels: none
            return StepReport(0, False)
        if descriptors is None:
            t0 = time.perf_counter()
            descriptors = self.describe(patches)
            st.describe_s += time.perf_counter() - t0
        st.buffers, newest = update_buffers(st.buffers, descriptors, patches, frame,
                                            self.buffer_length(stream))
        mined = mine_triplets(st.buffers, newest, descriptors, patches,
                              easy_positives=self.config.easy_positives,
                              random_negatives=self.config.random_negatives, rng=self.rng)
        st.last = (frame, patches, descriptors,
                   {p for b, p in zip(st.buffers, newest, strict=True) if b.full})
        st.triplets += len(mined)
        if not self.learn:
            return StepReport(len(mined), False)
        self.pending.extend(mined)
        trained, loss, skipped = False, None, 0
        # A frame can in principle complete more than one batch (many objects, small batches).
        while len(self.pending) >= self.config.batch_size:
            batch = self.pending[:self.config.batch_size]
            self.pending = self.pending[self.config.batch_size:]
            t0 = time.perf_counter()
            value = self.train_step(batch)
            st.train_s += time.perf_counter() - t0
            st.step_patches += self.step_patches
            if value is None:
                skipped += 1
                continue
            loss = value
            st.steps += 1
            trained = True
        return StepReport(len(mined), trained, loss, skipped)

    def label(self, stream: str, frame: int, labels: Sequence[int]) -> int:
        """Self-label triplets from the tracker's identities of the patches of ``frame``, the
        frame last observed on ``stream`` (labels of any other frame are stale: ignored).

        Each identity keeps a buffer of its last :meth:`buffer_length` patches
        (:func:`~learner_proc.buffers.update_track_buffers`); a full one gives a triplet by
        the paper's rule (:func:`~learner_proc.triplets.mine_labelled_triplets`), unless a
        selective buffer made one of the same positive. The triplets join the pending batch;
        the next :meth:`observe` steps when it is full. Returns how many were mined.
        """
        st = self.stream(stream)
        if st.last is None or st.last[0] != frame:
            return 0
        _, patches, descriptors, used = st.last
        if len(labels) != len(patches):
            raise ValueError(f"{len(labels)} labels for the {len(patches)} patches of frame "
                             f"{frame}")
        st.last = None  # labelled once
        full = update_track_buffers(st.tracks, labels, patches, self.buffer_length(stream),
                                    TRACK_BUFFERS)
        mined = mine_labelled_triplets(full, descriptors, patches, used)
        st.triplets += len(mined)
        st.labelled += len(mined)
        if self.learn:
            self.pending.extend(mined)
        return len(mined)

    def train_step(self, batch: list[Triplet]) -> float | None:
        """One Adam step on the mean cosine triplet loss of ``batch``; returns the loss, or None
        when the step was skipped because something was not finite (class docstring)."""
        threads = torch.get_num_threads()
        if self.train_threads:
            torch.set_num_threads(self.train_threads)
        try:
            return self._step(batch)
        finally:
            torch.set_num_threads(threads)

    def _step(self, batch: list[Triplet]) -> float | None:
        self.model.train()
        patches, index = batch_patches(batch)  # each distinct patch described once
        self.step_patches = len(patches)
        with autocast(self.device, self.precision):
            emb = embed(self.model, to_input(patches, self.device))
        rows = torch.from_numpy(index).to(emb.device)
        loss = cosine_triplet_loss(emb[rows[0]], emb[rows[1]], emb[rows[2]], self.config.margin)
        self.optimizer.zero_grad(set_to_none=True)
        # Checked before Adam sees anything, so a bad batch leaves its moments untouched.
        if not bool(torch.isfinite(loss.detach())):
            return self._skip("loss")
        loss.backward()
        params = [p for p in self.model.parameters() if p.grad is not None]
        if not _all_finite(p.grad for p in params):
            self.optimizer.zero_grad(set_to_none=True)
            return self._skip("gradient")
        # Finite gradients can still overflow Adam's second moment into non-finite weights
        # (|g| > 1.8e19): keep what the step changes, to put it back (a few ms a step).
        saved = self._save_step_state()
        self.optimizer.step()
        if not _all_finite(p.detach() for p in self.model.parameters()):
            self._restore_step_state(saved)
            return self._skip("weight")
        self.version += 1
        self.batches += 1
        value = float(loss.detach().cpu())
        self.losses.append(value)
        return value

    def _skip(self, what: str) -> None:
        self.skipped += 1
        self.last_skip = f"non-finite {what}"
        return None

    def _save_step_state(self) -> tuple[list[torch.Tensor], dict]:
        params = list(self.model.parameters())
        adam = {p: {k: v.clone() for k, v in self.optimizer.state[p].items()}
                for p in params if p in self.optimizer.state}
        return [p.detach().clone() for p in params], adam

    def _restore_step_state(self, saved: tuple[list[torch.Tensor], dict]) -> None:
        values, adam = saved
        with torch.no_grad():
            for p, v in zip(self.model.parameters(), values, strict=True):
                p.copy_(v)
                if p in adam:
                    self.optimizer.state[p] = adam[p]
                else:  # no step yet: Adam initialises its moments at the next one
                    self.optimizer.state.pop(p, None)
        self.optimizer.zero_grad(set_to_none=True)

    # ---------------------------------------------------------------- checkpoints

    def training_state(self) -> tuple[dict[str, np.ndarray], dict[str, int]]:
        """Everything a resumed learner needs to continue as this one would: the weights
        (``model:<name>``), Adam's moments and step count per parameter
        (``adam:<name>:<what>``, none before the first step), and the counters. Buffers,
        pending triplets and the random-negatives generator are not part of it."""
        arrays = {f"model:{k}": v for k, v in self.state().items()}
        for name, p in self.model.named_parameters():
            for k, v in self.optimizer.state.get(p, {}).items():
                arrays[f"adam:{name}:{k}"] = v.detach().cpu().numpy().astype(np.float32)
        return arrays, {"version": self.version, "batches": self.batches,
                        "skipped": self.skipped}

    def training_shapes(self) -> tuple[dict[str, tuple[int, ...]], dict[str, tuple[int, ...]]]:
        """The shapes :meth:`training_state` holds: the weights' (always present) and Adam's
        (all present or none)."""
        spec = arch_spec(self.arch).state_shapes()
        model = {f"model:{k}": tuple(s) for k, s in spec.items()}
        adam = {}
        for name, p in self.model.named_parameters():
            adam[f"adam:{name}:step"] = ()
            adam[f"adam:{name}:exp_avg"] = tuple(p.shape)
            adam[f"adam:{name}:exp_avg_sq"] = tuple(p.shape)
        return model, adam

    def load_training_state(self, arrays: Mapping[str, np.ndarray],
                            counters: Mapping[str, int]) -> None:
        """Continue from :meth:`training_state`'s output (checked by the caller's reader,
        :mod:`learner_proc.checkpoint`): weights, Adam's state and counters; pending triplets
        are dropped and every stream's buffers forgotten."""
        load_state(self.model, {k.split(":", 1)[1]: v for k, v in arrays.items()
                                if k.startswith("model:")})
        self.model.train()
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.config.lr)
        for name, p in self.model.named_parameters():
            if f"adam:{name}:step" in arrays:
                # The dtypes and devices Adam gives its own state (step: a float32 scalar).
                self.optimizer.state[p] = {
                    "step": torch.tensor(float(arrays[f"adam:{name}:step"]),
                                         dtype=torch.float32),
                    "exp_avg": torch.from_numpy(np.array(arrays[f"adam:{name}:exp_avg"],
                                                         dtype=np.float32)).to(p.device),
                    "exp_avg_sq": torch.from_numpy(np.array(arrays[f"adam:{name}:exp_avg_sq"],
                                                            dtype=np.float32)).to(p.device)}
        self.pending = []
        for state in self.streams.values():
            state.forget()
        self.version = int(counters["version"])
        self.batches = int(counters["batches"])
        self.skipped = int(counters.get("skipped", 0))


def _all_finite(tensors) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in tensors)
