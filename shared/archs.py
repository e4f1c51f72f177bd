"""The descriptor architectures, one table: what trackers, the learner, the weights loader and
the command lines know about each. Imports neither torch nor numpy, so CLIs can use it cheaply.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ArchSpec:
    """One descriptor CNN: torchvision's conv ``features`` stack of ``torchvision`` (a model name).

    Attributes
    ----------
    name
        Our name for it (``--model``).
    torchvision
        The torchvision model whose ``features`` this is (``torchvision.models.<torchvision>``).
    patch_size
        Side of the square RGB patches fed to it.
    dim
        Length of its descriptor (the flattened conv output at ``patch_size``).
    conv_layers
        Indices of the conv layers inside ``features``.
    conv_shapes
        ``(out_channels, in_channels, kernel_size)`` of each conv layer, in ``conv_layers`` order.
    norm
        Input normalisation the patches get.
    """

    name: str
    torchvision: str
    patch_size: int
    dim: int
    conv_layers: tuple[int, ...]
    conv_shapes: tuple[tuple[int, int, int], ...]
    norm: str = "imagenet"

    def __post_init__(self) -> None:
        if len(self.conv_layers) != len(self.conv_shapes):
            raise ValueError(f"{self.name}: {len(self.conv_layers)} conv layers, "
                             f"{len(self.conv_shapes)} conv shapes")

    def state_shapes(self) -> dict[str, tuple[int, ...]]:
        """Shape of every tensor of the ``features`` state_dict, in torchvision's key order."""
        shapes: dict[str, tuple[int, ...]] = {}
        for layer, (cout, cin, k) in zip(self.conv_layers, self.conv_shapes, strict=True):
            shapes[f"{layer}.weight"] = (cout, cin, k, k)
            shapes[f"{layer}.bias"] = (cout,)
        return shapes

    @property
    def params(self) -> int:
        """Number of parameters of the conv stack."""
        return sum(cout * cin * k * k + cout for cout, cin, k in self.conv_shapes)


ARCHS: dict[str, ArchSpec] = {
    "alexnet3": ArchSpec(
        "alexnet3", "alexnet", 227, 256 * 6 * 6,
        conv_layers=(0, 3, 6, 8, 10),
        conv_shapes=((64, 3, 11), (192, 64, 5), (384, 192, 3), (256, 384, 3), (256, 256, 3)),
    ),
    "vgg16": ArchSpec(
        "vgg16", "vgg16", 224, 512 * 7 * 7,
        conv_layers=(0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28),
        conv_shapes=(
            (64, 3, 3), (64, 64, 3),
            (128, 64, 3), (128, 128, 3),
            (256, 128, 3), (256, 256, 3), (256, 256, 3),
            (512, 256, 3), (512, 512, 3), (512, 512, 3),
            (512, 512, 3), (512, 512, 3), (512, 512, 3),
        ),
    ),
}  # fmt: skip


def arch_spec(arch: str) -> ArchSpec:
    """The spec of ``arch``; ``ValueError`` naming the known ones if there is none."""
    try:
        return ARCHS[arch]
    except KeyError:
        raise ValueError(f"unknown model {arch!r}; choose one of {', '.join(ARCHS)}") from None
