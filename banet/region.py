"""The UNet's logits on a box of the grid only, equal to the whole grid's there.

Per-node probabilities read only the cells around the tissue's rest nodes (`banet.grid`), a few
percent of the 64^3 grid. The encoder must still run on the whole grid, since its 4^3
bottleneck sees all of it, but the decoder's fine levels, most of the CPU time, need only a box
around the cells that are read, widened level by level by what its convolutions and the
trilinear interpolation reach. Each level is computed on that wider box with the network's own
modules and cropped, so that the zero padding at a box face that is not a grid face never
reaches the cells kept: the result equals the whole-grid logits on the box to float rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from banet.model import InferenceUNet

__all__ = ["Box", "box_logits"]


@dataclass(frozen=True)
class Box:
    """Cells ``lo[a] <= i < hi[a]`` along each of the three axes of a grid level."""

    lo: tuple[int, int, int]
    hi: tuple[int, int, int]

    def __post_init__(self) -> None:
        lo, hi = tuple(int(v) for v in self.lo), tuple(int(v) for v in self.hi)
        if len(lo) != 3 or len(hi) != 3 or any(not 0 <= a < b for a, b in zip(lo, hi, strict=True)):
            raise ValueError(
                f"box: expected 0 <= lo < hi on 3 axes, got lo={self.lo}, hi={self.hi}"
            )
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    def grow(self, n: int, size: int) -> Box:
        """The box widened by `n` cells on every side, within a level of `size` cells."""
        return Box(tuple(max(0, v - n) for v in self.lo), tuple(min(size, v + n) for v in self.hi))

    def coarse(self, size: int) -> Box:
        """The cells of the next coarser level (`size` cells) to double, with
        ``F.interpolate(scale_factor=2, mode="trilinear")``, into a tensor that is right on this
        box. Fine cell ``2j`` reads coarse cells ``j - 1`` and ``j``, ``2j + 1`` reads ``j`` and
        ``j + 1``. The doubled cut's outermost cells, ``2 lo'`` and ``2 hi' - 1``, clamp where
        the grid goes on beyond the cut; with these bounds they fall outside this box."""
        return Box(
            tuple(max(0, (v - 1) // 2) for v in self.lo),
            tuple(min(size, v // 2 + 1) for v in self.hi),
        )

    def within(self, outer: Box) -> tuple[slice, slice, slice]:
        """Slices that cut this box out of a tensor that covers `outer`."""
        pairs = zip(self.lo, self.hi, outer.lo, outer.hi, strict=True)
        if any(a < c or b > d for a, b, c, d in pairs):
            raise ValueError(f"box: {self} does not lie within {outer}")
        lo, hi = self.lo, self.hi
        return tuple(slice(a - o, b - o) for a, b, o in zip(lo, hi, outer.lo, strict=True))

    def cut(self, t: torch.Tensor, outer: Box) -> torch.Tensor:
        """This box of ``t`` (B, C, X, Y, Z), which covers `outer`."""
        return t[(slice(None), slice(None), *self.within(outer))]


def _level_boxes(box: Box, sizes: list[int], convs: tuple[int, ...]) -> list[tuple[Box, Box]]:
    """Per decoder level, finest first: (the box its output must be right on, the box it is
    computed on). Each of a level's convolutions spoils one cell at a face that is not a grid
    face, so the level is computed on its box grown by its convolution count."""
    boxes = []
    for level in range(len(sizes) - 1):
        work = box.grow(convs[level], sizes[level])
        boxes.append((box, work))
        box = work.coarse(sizes[level + 1])
    return boxes


def box_logits(net: InferenceUNet, x: torch.Tensor, box: Box) -> torch.Tensor:
    """(B, 1, *box size) logits of `net` on `box` of the input grids ``x`` (B, C, D, D, D):
    the same, to float rounding, as ``net(x)`` cut to `box`, in less time (module docstring)."""
    unet = net.net
    unet.check_input(x)
    if len(set(x.shape[2:])) != 1:
        raise ValueError(f"x: expected a cubic grid, got spatial shape {tuple(x.shape[2:])}")
    sizes = [x.shape[2] >> level for level in range(len(unet.enc))]
    if any(v > sizes[0] for v in box.hi):
        raise ValueError(f"box: {box} exceeds the grid of {sizes[0]} cells")
    skips = unet.encode(net.prepare(x))
    boxes = _level_boxes(box, sizes, unet.config.convs)
    have, covers = skips[-1], Box((0, 0, 0), (sizes[-1],) * 3)  # a level's output, its box
    for level in range(len(unet.dec) - 1, -1, -1):
        need, work = boxes[level]
        src = work.coarse(sizes[level + 1])
        up = F.interpolate(src.cut(have, covers), scale_factor=2, mode="trilinear")
        up = unet.drop_up[level](up)
        doubled = Box(tuple(2 * v for v in src.lo), tuple(2 * v for v in src.hi))
        level_box = Box((0, 0, 0), (sizes[level],) * 3)
        inp = torch.cat([work.cut(up, doubled), work.cut(skips[level], level_box)], dim=1)
        have, covers = need.cut(unet.dec[level](inp), work), need
    return unet.head(have).float().contiguous()
