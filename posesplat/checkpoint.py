"""Checkpoints of a run: where they lie, written atomically, read back only into the same config.

A checkpoint of ``--out X`` is ``X.checkpoint.pt`` beside it (not inside: ``X`` appears only once
the run is done). It holds ``{"config": the run's config as a dict, "refiner": Refiner.resume_state()}``
in ``torch.save``'s format, read with ``weights_only=True`` (plain tensors and containers: a
checkpoint never unpickles arbitrary objects).

>>> from pathlib import Path
>>> checkpoint_path(Path("runs/fox"))
PosixPath('runs/fox.checkpoint.pt')
"""

from __future__ import annotations

import io
from pathlib import Path

from .atomic import NO_SPACE, free_bytes, write_atomic
from .errors import DiskFullError, InputError, not_a_regular_file

__all__ = ["checkpoint_path", "tmp_path", "save_checkpoint", "load_checkpoint"]

def checkpoint_path(out: Path) -> Path:
    """The checkpoint of a run writing to ``out``."""
    return out.with_name(out.name + ".checkpoint.pt")


def tmp_path(path: Path) -> Path:
    """Where a checkpoint is written before it is renamed over ``path`` (a fixed name, so that a
    crashed run's half-written one can be found and removed)."""
    return path.with_name(path.name + ".tmp")


def save_checkpoint(path: Path, refiner, cfg_dict: dict) -> None:
    """Write the checkpoint to ``path`` atomically: in full to :func:`tmp_path`, then renamed over
    the last one. Where it does not fit, the partial file goes, the last good checkpoint stays and
    `DiskFullError` says how big it is."""
    import torch

    buf = io.BytesIO()  # serialised first: its size is known, and a full disk shows as OSError
    torch.save({"config": cfg_dict, "refiner": refiner.resume_state()}, buf)
    data = buf.getbuffer()
    try:
        write_atomic(path, data, tmp=tmp_path(path))
    except OSError as e:
        if e.errno in NO_SPACE:
            raise DiskFullError(path, "the checkpoint", len(data), free_bytes(path.parent)) from None
        raise


def load_checkpoint(path: Path, cfg_dict: dict) -> dict:
    """The refiner state of the checkpoint at ``path``; `InputError` (one line) when there is none,
    it cannot be read, or it was written under another config than ``cfg_dict``."""
    import torch

    why = not_a_regular_file(path)
    if why is not None:
        raise InputError(path, "no checkpoint to resume from" if why == "does not exist" else why)
    try:
        ck = torch.load(path, weights_only=True)  # never unpickles arbitrary objects
    except Exception as e:
        raise InputError(path, f"cannot read the checkpoint ({type(e).__name__})") from None
    if not isinstance(ck, dict) or ck.get("config") != cfg_dict:
        raise InputError(path, "the checkpoint was written with another configuration; resume with the same "
                               "--config and --set options")
    return ck["refiner"]
