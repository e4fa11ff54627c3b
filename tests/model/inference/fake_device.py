"""A stand-in accelerator for machines without one: tensors that say they live on ``meta`` and hold
real CPU data, so code written for a GPU runs here with real numbers and fails where a GPU would.

Under :class:`FakeDevice`, every op that mixes a device tensor with a CPU tensor of one or more
dimensions raises, as CUDA does (0-dim CPU tensors count as scalars, as CUDA allows), and
``.numpy()`` on a device tensor raises; ``.to()``, ``.cpu()``, ``copy_`` and ``.item()`` cross
over. It is stricter than CUDA in one case: indexing a device tensor by CPU index tensors, which
CUDA accepts, raises here. ``meta`` stands in for ``cuda`` because a CPU build of torch has no device guard for
``cuda``: moving a tensor there fails before any mode can intercept it.

>>> with FakeDevice():
...     x = torch.ones(2, 3).to(DEVICE)
...     (x @ torch.ones(3, 1, device=DEVICE)).cpu().flatten().tolist()
[3.0, 3.0]
"""
from __future__ import annotations

import contextlib

import torch
from torch.utils._python_dispatch import TorchDispatchMode, return_and_correct_aliasing
from torch.utils._pytree import tree_map

DEVICE = torch.device("meta")
_CROSSING = {torch.ops.aten._to_copy.default, torch.ops.aten.copy_.default}
_as_tensor, _tensor = torch.as_tensor, torch.tensor


class OnDevice(torch.Tensor):
    """A CPU tensor ``elem`` that reports :data:`DEVICE`."""

    elem: torch.Tensor

    @staticmethod
    def __new__(cls, elem: torch.Tensor):
        # An inference tensor exactly where its data is one: a view of a parameter is not, and
        # autograd refuses an inference tensor as the view of a normal one.
        with torch.inference_mode(elem.is_inference()):
            return torch.Tensor._make_wrapper_subclass(cls, elem.size(), strides=elem.stride(),
                                                       storage_offset=elem.storage_offset(), dtype=elem.dtype,
                                                       device=DEVICE, requires_grad=elem.requires_grad)

    def __init__(self, elem: torch.Tensor):
        self.elem = elem

    def tolist(self):
        return self.elem.tolist()  # through the host, as on CUDA

    def numpy(self, *args, **kwargs):
        raise TypeError(f"can't convert {DEVICE} device type tensor to numpy: use .cpu() first (as CUDA says)")

    def __repr__(self):
        return f"OnDevice({self.elem!r})"

    @classmethod
    def __torch_dispatch__(cls, func, types, args=(), kwargs=None):
        with FakeDevice():
            return func(*args, **(kwargs or {}))


class FakeDevice(TorchDispatchMode):
    """Runs every op on the CPU data of its :class:`OnDevice` tensors and wraps what it returns.
    Entering it also routes ``torch.tensor(data, device=...)`` and ``torch.as_tensor`` through
    ``.to()``: they build a tensor in C++ without passing through the mode."""

    def __enter__(self):
        self._patches = contextlib.ExitStack()
        for name, make in (("as_tensor", _as_tensor), ("tensor", _tensor)):
            self._patches.enter_context(_replaced(torch, name, _built_then_moved(make)))
        return super().__enter__()

    def __exit__(self, *exc):
        try:
            return super().__exit__(*exc)
        finally:
            self._patches.close()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        original, original_kwargs = args, dict(kwargs or {})
        on = set()  # the devices of the op's tensors

        def unwrap(x):
            if isinstance(x, OnDevice):
                on.add("device")
                return x.elem
            if isinstance(x, torch.Tensor) and x.dim() > 0:
                on.add("cpu")
            return x

        args, kwargs = tree_map(unwrap, (list(args), original_kwargs))
        target = _take_device(func, args, kwargs)
        if "device" not in on and target != "device":
            return func(*args, **kwargs)  # a CPU op: nothing to wrap
        if len(on) > 1 and func not in _CROSSING:
            tensors = [(type(a).__name__, tuple(a.shape)) for a in original if isinstance(a, torch.Tensor)]
            raise RuntimeError(f"{func}: expected all tensors on one device, found the device and the CPU: {tensors}")
        out = func(*args, **kwargs)
        to_device = target == "device" or (target is None and "device" in on)
        if func.overloadpacket is torch.ops.aten.to:
            if out is args[0]:
                if target is None or to_device == ("device" in on):
                    return original[0]  # a no-op .to() is the tensor itself
                out = out.clone()  # a move is a copy
            return OnDevice(out) if to_device else out
        wrapped = tree_map(lambda x: OnDevice(x) if to_device and isinstance(x, torch.Tensor) else x, out)
        return return_and_correct_aliasing(func, original, original_kwargs, wrapped)


def _take_device(func, args: list, kwargs: dict) -> str | None:
    """The op's ``device`` argument as 'device', 'cpu' or None; a :data:`DEVICE` one is replaced
    by the CPU, where the data is made."""
    names = [a.name for a in func._schema.arguments]
    at = names.index("device") if "device" in names else None
    positional = at is not None and at < len(args)
    value = args[at] if positional else kwargs.get("device")
    if value is None:
        return None
    if torch.device(value) != DEVICE:
        return "cpu"
    if positional:
        args[at] = torch.device("cpu")
    else:
        kwargs["device"] = torch.device("cpu")
    return "device"


def _built_then_moved(make):
    def build(data, dtype=None, device=None, **kwargs):
        t = make(data, dtype=dtype, **kwargs)
        return t if device is None else t.to(device)

    return build


@contextlib.contextmanager
def _replaced(owner, name: str, value):
    before = getattr(owner, name)
    setattr(owner, name, value)
    try:
        yield
    finally:
        setattr(owner, name, before)
