"""The tracker's descriptor, with weights that can be replaced between frames."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from shared.digest import state_digest
from shared.models import build_model, describe, for_inference, load_state, model_state


class HotSwapDescriber:
    """Two copies of the model: ``describe`` uses the active one, ``swap`` loads new weights into
    the spare and then exchanges references, so a frame is never described with half-loaded
    weights and no weights are copied while describing. ``stage`` and ``commit`` are the two
    halves of a swap, for a caller that describes with the new weights before it uses them
    (:mod:`tracker_proc.swap`).

    Attributes
    ----------
    version : int
        Learner model version of the active weights (0: pretrained, as loaded).
    digest : str
        :func:`shared.digest.state_digest` of the active weights.
    precision : str
        ``"fp32"`` or ``"bf16"`` (:func:`shared.models.autocast`).
    """

    def __init__(self, arch: str, pretrained: Mapping[str, np.ndarray],
                 device: torch.device | str = "cpu", precision: str = "fp32") -> None:
        self.arch = arch
        self.device = torch.device(device)
        self.precision = precision
        self._pretrained = dict(pretrained)
        self._pretrained_digest = state_digest(self._pretrained)
        self.active = for_inference(build_model(arch, pretrained).to(self.device), precision)
        self.spare = for_inference(build_model(arch, pretrained).to(self.device), precision)
        self.version = 0
        self.digest = self._pretrained_digest
        self._staged: tuple[int, str] | None = None  # version, digest in the spare model
        self._unloaded: Mapping[str, np.ndarray] | None = None  # staged, not in the spare yet

    def describe(self, patches: np.ndarray) -> np.ndarray:
        return describe(self.active, patches, self.device, precision=self.precision)

    def state(self) -> dict[str, np.ndarray]:
        """The active weights, as numpy arrays by torchvision ``features`` name."""
        return model_state(self.active)

    def swap(self, tensors: Mapping[str, np.ndarray], version: int, digest: str) -> bool:
        """Make ``tensors`` the active weights; returns False when they already are."""
        if not self.stage(tensors, version, digest):
            return False
        self.commit()
        return True

    def stage(self, tensors: Mapping[str, np.ndarray], version: int, digest: str) -> bool:
        """Stage ``tensors`` for the spare model, for :meth:`describe_staged` and then
        :meth:`commit`; the active weights stay in use meanwhile. Returns False, and stages
        nothing, when they are the active weights already. ``tensors`` must stay unchanged
        until the commit."""
        if digest == self.digest:
            self.version = version
            self._staged = self._unloaded = None
            return False
        # Loaded by the first describe_staged or the commit, whichever comes first: on the
        # thread that re-describes a staged swap, that is off the frame's path.
        self._unloaded = tensors
        self._staged = (version, digest)
        return True

    def describe_staged(self, patches: np.ndarray) -> np.ndarray:
        """Descriptors under the staged weights (any thread: the active model is not used)."""
        self._load()
        return describe(self.spare, patches, self.device, precision=self.precision)

    def commit(self) -> None:
        """Put the staged weights in use: the two models are exchanged."""
        assert self._staged is not None, "nothing staged"
        self._load()
        self.active, self.spare = self.spare, self.active
        (self.version, self.digest), self._staged = self._staged, None

    def _load(self) -> None:
        if self._unloaded is not None:
            load_state(self.spare, self._unloaded)
            self._unloaded = None

    def reset(self) -> bool:
        """Back to the pretrained weights (start of a sequence)."""
        return self.swap(self._pretrained, 0, self._pretrained_digest)
