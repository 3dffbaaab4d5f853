"""The grid's symmetries: mirroring x, mirroring y and swapping x with y.

Gravity points along -z and attachments lie on the lowest surface, so a tissue mirrored in a
vertical plane, or turned about the vertical axis by a multiple of 90 degrees, is as likely a
sample as the original: the tissue generator's shapes, twists and bends are drawn
symmetrically, and the materials are isotropic. These 8 transforms (the dihedral group of the
square) act on a grid ``(..., X, Y, Z)`` by flipping or transposing its x and y axes; on the
input's displacement channels (1-3 = x, y, z) they also negate or swap the components. Used to
augment training (`random_symmetry`) and to average predictions over the group
(`symmetric_probabilities`).

The grid centres the tissue's box on cell ``R // 2`` (`banet.grid`), so the mirror that maps
a tissue to its mirror image *as the grid would place it* sends cell ``i`` to ``(R - i) mod R``:
a flip followed by a roll of one cell. Cell 0, free space by the grid's margin, maps to itself.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch

__all__ = [
    "SYMMETRIES",
    "Symmetry",
    "invert_field",
    "random_symmetry",
    "symmetric_probabilities",
    "transform_field",
    "transform_input",
]


@dataclass(frozen=True)
class Symmetry:
    """One element of the group: optionally swap x and y, then mirror x, then mirror y."""

    swap: bool = False
    mirror_x: bool = False
    mirror_y: bool = False


SYMMETRIES: tuple[Symmetry, ...] = tuple(
    Symmetry(s, mx, my) for s, mx, my in itertools.product((False, True), repeat=3)
)
"""The 8 elements; ``SYMMETRIES[0]`` is the identity."""

# Spatial axes counted from the end: (..., X, Y, Z).
_X, _Y = -3, -2


def _check_spatial(t: torch.Tensor, name: str) -> None:
    if t.dim() < 3 or t.shape[_X] != t.shape[_Y]:
        raise ValueError(f"{name} must end in (X, Y, Z) with X == Y, got shape {tuple(t.shape)}")


def _mirror(field: torch.Tensor, g: Symmetry) -> torch.Tensor:
    """Cell i -> (R - i) mod R along each mirrored axis (an involution)."""
    dims = [d for d, on in ((_X, g.mirror_x), (_Y, g.mirror_y)) if on]
    if not dims:
        return field
    return field.flip(dims).roll([1] * len(dims), dims)


def transform_field(field: torch.Tensor, g: Symmetry) -> torch.Tensor:
    """A scalar field ``(..., X, Y, Z)`` (labels, logits, the SDF) under `g`."""
    _check_spatial(field, "field")
    return _mirror(field.transpose(_X, _Y) if g.swap else field, g)


def invert_field(field: torch.Tensor, g: Symmetry) -> torch.Tensor:
    """Undo `transform_field` (the mirrors first, then the swap)."""
    _check_spatial(field, "field")
    field = _mirror(field, g)
    return field.transpose(_X, _Y) if g.swap else field


def transform_input(x: torch.Tensor, g: Symmetry) -> torch.Tensor:
    """Network inputs ``(B, 4, X, Y, Z)`` under `g`: channel 0 (SDF) moves as a scalar field,
    channels 1-3 (displacement x, y, z) as a vector field."""
    if x.dim() != 5 or x.shape[1] != 4:
        raise ValueError(f"x must have shape (B, 4, X, Y, Z), got {tuple(x.shape)}")
    out = transform_field(x, g)
    if g.swap:
        out = out[:, [0, 2, 1, 3]]
    for channel, on in ((1, g.mirror_x), (2, g.mirror_y)):
        if on:  # `_mirror` made a copy: negate in place, no host copy
            out[:, channel].neg_()
    return out


def random_symmetry(
    x: torch.Tensor, y: torch.Tensor, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Inputs ``(B, 4, X, Y, Z)`` and labels ``(B, ..., X, Y, Z)``, each item under an element
    drawn uniformly from the group (from `generator`, a CPU generator, else torch's global one).
    The items that drew the same element are transformed together (at most 8 calls)."""
    if y.shape[0] != x.shape[0]:
        raise ValueError(f"x and y must hold the same items, got {x.shape[0]} and {y.shape[0]}")
    codes = torch.randint(0, len(SYMMETRIES), (x.shape[0],), generator=generator)
    xs, ys = torch.empty_like(x), torch.empty_like(y)
    for c in codes.unique().tolist():
        idx = (codes == c).nonzero().flatten().to(x.device)
        g = SYMMETRIES[c]
        xs[idx] = transform_input(x[idx], g)
        ys[idx] = transform_field(y[idx], g)
    return xs, ys


def symmetric_probabilities(net, x: torch.Tensor) -> torch.Tensor:
    """Float32 probabilities of `net` (a logit network) on inputs ``(B, 4, X, Y, Z)``: the mean
    over the 8 symmetries, each prediction mapped back to the original frame."""
    prob = None
    for g in SYMMETRIES:
        p = torch.sigmoid(invert_field(net(transform_input(x, g)).float(), g))
        prob = p if prob is None else prob + p
    return prob / len(SYMMETRIES)
