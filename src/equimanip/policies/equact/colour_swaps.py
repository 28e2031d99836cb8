"""Colour swaps: permute an instruction's colour words and the cloud's points of those colours
together, a training augmentation for language grounding (EquActConfig.colour_swaps).

With ten demonstrations a task, every training scene comes with one instruction, and a network
can score the right block from the scene's geometry alone. Permuting the palette in the words
and in the points at once keeps the geometry and the keyframe but changes which colour is
named, so only the words tell the blocks apart. Colours are invariant under g, so the swap
leaves every equivariance property of the policy as it is.

Shapes: ``instruction_id`` (b,) int64 indexing a vocabulary closed under the swaps
(:func:`closed_vocabulary`), ``point_rgb`` (b, t, n, 3) in [0, 1].
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

__all__ = ["ColourSwaps", "closed_vocabulary", "swap_words"]

# a point takes a palette colour's place when every channel is this close to it (the sensor
# records each geom's rgba exactly, in float32)
COLOUR_ATOL = 1e-3


def _pattern(words: Sequence[str]) -> re.Pattern:
    return re.compile(r"\b(" + "|".join(re.escape(w) for w in words) + r")\b")


def swap_words(text: str, perm: Sequence[int], words: Sequence[str]) -> str:
    """``text`` with colour word ``words[j]`` replaced by ``words[perm[j]]`` (whole words)."""
    index = {w: j for j, w in enumerate(words)}
    return _pattern(words).sub(lambda m: words[perm[index[m.group(0)]]], text)


def closed_vocabulary(instructions: Sequence[str], words: Sequence[str]) -> tuple[str, ...]:
    """The sorted, distinct instructions together with every colour permutation of each."""
    perms = list(itertools.permutations(range(len(words))))
    return tuple(sorted({swap_words(s, p, words) for s in instructions for p in perms}))


class ColourSwaps:
    """One palette ``{word: rgb(a)}``; ``__call__`` applies a random permutation per sample.

    Args:
        palette: colour word -> (r, g, b[, a]) in [0, 1]; at least two colours.
    """

    def __init__(self, palette: Mapping[str, Sequence[float]]) -> None:
        if len(palette) < 2:
            raise ValueError(f"ColourSwaps: the palette needs >= 2 colours, got {list(palette)}")
        self.words = tuple(palette)
        self.rgb = torch.tensor([tuple(v)[:3] for v in palette.values()], dtype=torch.float64)
        self.perms = torch.tensor(list(itertools.permutations(range(len(self.words)))))
        self._tables: dict[tuple[str, ...], Tensor] = {}

    def table(self, vocabulary: Sequence[str]) -> Tensor:
        """(V, P!) int64: the id of instruction v under permutation k (k = 0: the identity).
        Raises ValueError when the vocabulary is not closed under the swaps."""
        vocab = tuple(vocabulary)
        if vocab not in self._tables:
            index = {s: i for i, s in enumerate(vocab)}
            rows = []
            for s in vocab:
                row = []
                for p in self.perms.tolist():
                    t = swap_words(s, p, self.words)
                    if t not in index:
                        raise ValueError(
                            f"colour swaps: {s!r} becomes {t!r}, which the language table does "
                            "not hold; build the dataset with policy.make_dataset (its "
                            "vocabulary is closed under the swaps) before fitting"
                        )
                    row.append(index[t])
                rows.append(row)
            self._tables[vocab] = torch.tensor(rows, dtype=torch.int64)
        return self._tables[vocab]

    def __call__(
        self,
        instruction_id: Tensor,
        point_rgb: Tensor,
        vocabulary: Sequence[str],
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor]:
        """ids (b,) and colours (b, ..., 3) -> both under one random permutation per sample;
        points of no palette colour keep theirs."""
        b = instruction_id.shape[0]
        k = torch.randint(len(self.perms), (b,), generator=generator)
        dev = instruction_id.device
        ids = self.table(vocabulary).to(dev)[instruction_id, k.to(dev)]
        rgb = self.rgb.to(point_rgb)  # (P, 3)
        target = rgb[self.perms[k].to(point_rgb.device)]  # (b, P, 3): colour j -> target[:, j]
        shape = (b,) + (1,) * (point_rgb.ndim - 2) + (3,)
        out = point_rgb
        for j in range(len(self.words)):
            near = (point_rgb - rgb[j]).abs().amax(dim=-1, keepdim=True) < COLOUR_ATOL
            out = torch.where(near, target[:, j].reshape(shape), out)
        return ids, out
