"""Count, on the CPU, the operations that would make the host wait for a CUDA device.

On CUDA these ops copy a value (or a size that depends on the data) back to the host before Python can
go on: ``item()`` / ``int()`` / ``bool()`` of a tensor, ``tolist()``, ``nonzero`` and boolean-mask
indexing, ``masked_select``, ``unique``, ``repeat_interleave`` without ``output_size``. A CPU run goes
through the same ATen ops, so counting them in a dispatch mode tells how often a GPU step would stall.
"""

from __future__ import annotations

import collections
import traceback

import torch
from torch.utils._python_dispatch import TorchDispatchMode

aten = torch.ops.aten

SYNCING_OPS = {
    aten._local_scalar_dense.default: "item/int/bool",
    aten.nonzero.default: "nonzero",
    aten.masked_select.default: "masked_select",
    aten._unique2.default: "unique",
    aten.unique_consecutive.default: "unique",
    aten.unique_dim.default: "unique",
}


def _boolean_index(args) -> bool:
    indices = args[1] if len(args) > 1 else ()
    return any(index is not None and index.dtype == torch.bool for index in indices)


class HostSyncCounter(TorchDispatchMode):
    """``with HostSyncCounter() as counter: ...``; ``counter.total``, ``counter.by_kind`` and
    ``counter.sites`` (the innermost sparsecraft frame of each sync, for a failing test's message)."""

    def __init__(self) -> None:
        super().__init__()
        self.by_kind: collections.Counter[str] = collections.Counter()
        self.sites: collections.Counter[str] = collections.Counter()

    @property
    def total(self) -> int:
        return sum(self.by_kind.values())

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        kind = SYNCING_OPS.get(func)
        if kind is None and func is aten.index.Tensor and _boolean_index(args):
            kind = "boolean index"
        if kind is None and func is aten.repeat_interleave.Tensor and kwargs.get("output_size") is None:
            kind = "repeat_interleave"
        if kind is not None:
            self.count(kind)
        return func(*args, **kwargs)

    def count(self, kind: str) -> None:
        self.by_kind[kind] += 1
        frames = [f for f in traceback.extract_stack()[:-2] if "/site-packages/torch/" not in f.filename]
        ours = [f for f in frames if "sparsecraft" in f.filename] or frames
        site = f"{ours[-1].filename.rsplit('/', 2)[-1]}:{ours[-1].lineno}" if ours else "?"
        self.sites[f"{kind} at {site}"] += 1

    def __enter__(self) -> HostSyncCounter:
        # tolist() of a CPU tensor dispatches no op (on CUDA it is a device-to-host copy): wrap it.
        self._tolist = torch.Tensor.tolist
        counter, original = self, self._tolist

        def tolist(tensor: torch.Tensor):
            if tensor.numel():
                counter.count("tolist")
            return original(tensor)

        torch.Tensor.tolist = tolist
        return super().__enter__()

    def __exit__(self, *exc) -> None:
        torch.Tensor.tolist = self._tolist
        super().__exit__(*exc)
