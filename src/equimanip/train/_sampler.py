"""A resumable, distributed, endless index sampler."""

from __future__ import annotations

from collections.abc import Iterator

from torch.utils.data import DistributedSampler, Sampler

__all__ = ["ResumableSampler"]


class ResumableSampler(Sampler[int]):
    """Endless stream of dataset indices for one rank, resumable at any batch.

    Epoch ``e`` is ``DistributedSampler(shuffle=True, seed=seed)`` after ``set_epoch(e)``: a
    permutation of ``range(n)`` shared by all ranks, split between them, truncated to whole
    batches of ``batch_size``. The stream starts at global batch ``start_batch`` (counted over
    epochs), so the position after ``k`` consumed batches is just ``k``: the trainer stores it in
    the checkpoint and a resumed run draws exactly the batches the uninterrupted one would have.
    """

    def __init__(
        self,
        n: int,
        *,
        batch_size: int,
        seed: int,
        rank: int = 0,
        world_size: int = 1,
        start_batch: int = 0,
    ) -> None:
        if n < 1:
            raise ValueError(f"ResumableSampler: dataset length {n=} must be >= 1")
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.rank, self.world_size, self.start_batch = rank, world_size, start_batch
        per_rank = -(-n // world_size)  # DistributedSampler pads to a multiple of world_size
        self.batches_per_epoch = per_rank // batch_size
        if self.batches_per_epoch < 1:
            raise ValueError(
                f"batch_size={batch_size * world_size} (global) is larger than the dataset "
                f"({n} samples over {world_size} process(es)); lower batch_size"
            )

    def _epoch(self, epoch: int) -> list[int]:
        sampler = DistributedSampler(
            range(self.n),
            num_replicas=self.world_size,
            rank=self.rank,
            shuffle=True,
            seed=self.seed,
            drop_last=False,
        )
        sampler.set_epoch(epoch)
        return list(sampler)[: self.batches_per_epoch * self.batch_size]

    def __iter__(self) -> Iterator[int]:
        epoch, offset = divmod(self.start_batch, self.batches_per_epoch)
        while True:
            indices = self._epoch(epoch)
            yield from indices[offset * self.batch_size :]
            epoch, offset = epoch + 1, 0

    def __len__(self) -> int:  # endless; DataLoader only needs it for len(loader)
        return 2**62
