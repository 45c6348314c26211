"""Data-parallel refinement on torch.distributed (gloo, CPUs): the process group and its few
collectives.

Every rank holds the whole state (splats, every camera, the optimisers) and renders its own
image each step; the gradients of everything are averaged in one fixed order, so every rank
takes the same optimiser step and the state stays identical on all of them, bit for bit. The
densification statistics are summed before each densification, so every rank makes the same
edit. A stop (a signal on any rank) is agreed on at every step. Launch with ``torchrun`` (it
sets RANK, WORLD_SIZE, MASTER_ADDR, MASTER_PORT) or ``refine-cameras --workers N``.
"""

from __future__ import annotations

import datetime
import os
import time
from typing import Any, Iterable

import torch

from .errors import InputError

__all__ = ["World", "WorkerLost", "SINGLE"]


class WorkerLost(InputError):
    """Another rank stopped (died, was killed, or failed): the run cannot go on."""


class World:
    """This process's place among the ranks of one run: ``rank`` of ``size`` (1: no group)."""

    def __init__(self, rank: int = 0, size: int = 1):
        self.rank, self.size = int(rank), int(size)
        self.comm_s = 0.0  # seconds spent in collectives (waiting for the slowest rank included)

    @property
    def main(self) -> bool:
        """Whether this rank writes the outputs and checkpoints (rank 0)."""
        return self.rank == 0

    @classmethod
    def from_env(cls, timeout_s: float = 60.0) -> "World":
        """The group torchrun describes in the environment (WORLD_SIZE > 1), joined over gloo with
        ``timeout_s`` for every collective; a single process otherwise."""
        size = int(os.environ.get("WORLD_SIZE", "1") or 1)
        if size <= 1:
            return SINGLE
        import torch.distributed as dist

        if not dist.is_initialized():
            try:
                dist.init_process_group("gloo", timeout=datetime.timedelta(seconds=timeout_s))
            except (RuntimeError, ValueError) as e:
                raise WorkerLost(f"could not join the {size} workers ({_first_line(e)})") from None
        return cls(dist.get_rank(), dist.get_world_size())

    def close(self) -> None:
        if self.size > 1:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()

    # --- collectives (no-ops for one process) ----------------------------------------------
    def _call(self, fn, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        except RuntimeError as e:  # gloo: a peer closed its connection, or the timeout passed
            raise WorkerLost(f"worker {self.rank} of {self.size}: another worker stopped "
                             f"({_first_line(e)})") from None
        finally:
            self.comm_s += time.perf_counter() - t0

    def mean_grads(self, params: Iterable[torch.Tensor]) -> None:
        """Average the ``.grad`` of ``params`` over the ranks, in place, in the order given (one
        buffer per dtype). A parameter without a gradient on any rank keeps None; one with a
        gradient on some rank only takes zeros elsewhere."""
        if self.size <= 1:
            return
        import torch.distributed as dist

        params = [p for p in params if p.requires_grad]
        has = torch.tensor([p.grad is not None for p in params], dtype=torch.int32)
        self._call(dist.all_reduce, has)
        live = [p for p, h in zip(params, has.tolist()) if h]
        for dtype in sorted({p.dtype for p in live}, key=str):
            group = [p for p in live if p.dtype == dtype]
            flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in group])
            self._call(dist.all_reduce, flat)
            flat /= self.size
            offset = 0
            for p in group:
                k = p.numel()
                p.grad = flat[offset:offset + k].view_as(p)  # views of the one buffer: no copy
                offset += k

    def sum_(self, t: torch.Tensor) -> torch.Tensor:
        if self.size > 1:
            import torch.distributed as dist

            self._call(dist.all_reduce, t)
        return t

    def max_(self, t: torch.Tensor) -> torch.Tensor:
        if self.size > 1:
            import torch.distributed as dist

            self._call(dist.all_reduce, t, op=dist.ReduceOp.MAX)
        return t

    def any(self, flag: bool) -> bool:
        """Whether ``flag`` is true on any rank (every rank gets the same answer)."""
        if self.size <= 1:
            return bool(flag)
        return bool(self.max_(torch.tensor([int(bool(flag))], dtype=torch.int32))[0])

    def broadcast(self, obj: Any) -> Any:
        """Rank 0's ``obj`` on every rank (pickled)."""
        if self.size <= 1:
            return obj
        import torch.distributed as dist

        box = [obj if self.main else None]
        self._call(dist.broadcast_object_list, box, src=0)
        return box[0]

    def gather(self, obj: Any) -> list:
        """Every rank's ``obj``, by rank, on every rank (pickled)."""
        if self.size <= 1:
            return [obj]
        import torch.distributed as dist

        out: list = [None] * self.size
        self._call(dist.all_gather_object, out, obj)
        return out

    def same_everywhere(self, t: torch.Tensor) -> bool:
        """Whether ``t`` (any numeric tensor) holds the same bytes on every rank."""
        if self.size <= 1:
            return True
        import hashlib

        digest = hashlib.sha256(t.detach().contiguous().numpy().tobytes()).digest()[:8]
        mine = torch.tensor(list(digest), dtype=torch.int64)
        hi, lo = self.max_(mine.clone()), -self.max_(-mine.clone())
        return bool(torch.equal(hi, lo))


SINGLE = World(0, 1)


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0][:200] if text else type(e).__name__

