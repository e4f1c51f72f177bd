"""Descriptor CNNs: ImageNet conv features ("alexnet3", the paper's default, and "vgg16").

A descriptor is the flattened output of the conv stack (256x6x6 = 9216-d for AlexNet at 227x227),
L2-normalised so that cosine distance is ``1 - a @ b``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
import torchvision
from torch import nn

from shared.archs import arch_spec

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def build_model(arch: str, state: Mapping[str, np.ndarray] | None = None) -> nn.Module:
    """The conv feature stack of ``arch``, with ``state`` (torchvision ``features`` keys) loaded."""
    spec = arch_spec(arch)
    model = getattr(torchvision.models, spec.torchvision)(weights=None).features
    if state is not None:
        load_state(model, state)
    return model


def load_state(model: nn.Module, state: Mapping[str, np.ndarray]) -> None:
    """Copy numpy tensors into ``model`` in place (strict: names and shapes must all match)."""
    tensors = {k: torch.from_numpy(np.array(v, dtype=np.float32, copy=True))
               for k, v in state.items()}
    model.load_state_dict(tensors, strict=True)


def model_state(model: nn.Module) -> dict[str, np.ndarray]:
    """The model's parameters as float32 numpy arrays (copies, safe to send or keep)."""
    return {k: v.detach().cpu().numpy().astype(np.float32, copy=True)
            for k, v in model.state_dict().items()}


def to_input(patches: np.ndarray, device: torch.device | str = "cpu") -> torch.Tensor:
    """``(N, S, S, 3)`` uint8 RGB → ``(N, 3, S, S)`` float ImageNet-normalised tensor (a view of
    the pixels' own layout, so its strides are channels-last)."""
    x = torch.from_numpy(np.ascontiguousarray(patches)).to(device)
    x = x.permute(0, 3, 1, 2).float().div_(255.0)
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


def autocast(device: torch.device | str, precision: str) -> torch.autocast:
    """The context the CNN runs in: bfloat16 autocast for ``"bf16"``, a no-op for ``"fp32"``.

    Under autocast the convolutions run in bfloat16 while the parameters, their gradients and
    Adam's state stay float32 (no loss scaling is needed for bfloat16).
    """
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16,
                          enabled=precision == "bf16")


def embed(model: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Flattened, L2-normalised conv features; differentiable (the learner trains through it).

    The normalisation (and so every distance and loss after it) is float32 whatever the conv
    stack computed in; for a float32 stack ``.float()`` is a no-op.
    """
    f = model(x).flatten(1).float()
    return nn.functional.normalize(f, dim=1, eps=1e-12)


@torch.inference_mode()
def describe(model: nn.Module, patches: np.ndarray, device: torch.device | str = "cpu",
             batch: int = 64, precision: str = "fp32") -> np.ndarray:
    """Descriptors of ``patches`` as an ``(N, D)`` float32 array of unit rows, computed in
    ``precision`` (:func:`autocast`)."""
    if len(patches) == 0:
        return np.zeros((0, 0), dtype=np.float32)
    with autocast(device, precision):
        out = [embed(model, to_input(patches[i:i + batch], device)).cpu().numpy()
               for i in range(0, len(patches), batch)]
    return np.concatenate(out).astype(np.float32, copy=False)


def for_inference(model: nn.Module, precision: str) -> nn.Module:
    """``model`` in eval mode, its weights channels-last for bfloat16 (faster there, measured in
    ``benchmarks/speed.py``; a float32 model is left exactly as it is)."""
    if precision == "bf16":
        model = model.to(memory_format=torch.channels_last)
    return model.eval()


def resolve_device(name: str) -> torch.device:
    """``auto`` picks CUDA when available; asking for CUDA without one is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda was asked for, but torch sees no CUDA device")
    return torch.device(name)
