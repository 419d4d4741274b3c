"""Opt-in ``torch.compile`` of the feasibility measure's hot functions.

``PhysiologicalLoss(compile=True)`` (and ``Feasibility(compiled=True)``) run the QP's
interior-point step, the polynomial muscle paths, the rigid-tendon force bounds, the forward
kinematics and both passes of inverse dynamics through inductor, which fuses their many small
elementwise operations (forwards and backwards). The first call compiles (about a minute on two
CPU cores, seconds once inductor's cache holds the kernels); shapes that change afterwards
recompile once with dynamic shapes. Inductor needs a C++ compiler on CPU (Triton on GPU).
"""
from __future__ import annotations

import torch

from .errors import ConfigError

__all__ = ["compiled", "compiled_method"]


def _compiler_errors() -> tuple[type, ...]:
    import torch._dynamo.exc as dynamo_exc
    import torch._inductor.exc as inductor_exc
    names = [(dynamo_exc, "BackendCompilerFailed"), (inductor_exc, "InductorError"),
             (inductor_exc, "InvalidCxxCompiler"), (inductor_exc, "CppCompileError")]
    return tuple(getattr(m, n) for m, n in names if hasattr(m, n))


def compiled(fn, *, dynamic: bool | None = None):
    """``torch.compile(fn)``; a failure to build it (no C++ compiler, an unsupported device)
    raises :class:`~torchmsk.errors.ConfigError` saying what to do. Errors the function itself
    raises (bad input) pass through unchanged."""
    fast = torch.compile(fn, dynamic=dynamic)
    errors = _compiler_errors()
    name = getattr(fn, "__qualname__", repr(fn))

    def call(*args, **kwargs):
        try:
            return fast(*args, **kwargs)
        except errors as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            raise ConfigError(f"torch.compile of {name} failed ({type(e).__name__}: {first}); "
                              "pass compile=False, or install what inductor needs (a C++ compiler "
                              "on CPU, Triton on GPU)") from e
    return call


def compiled_method(obj, name: str):
    """``obj.<name>`` through :func:`compiled`, built once per object and kept outside its state
    (not a parameter, buffer or submodule of an ``nn.Module``)."""
    key = f"_compiled_{name}"
    if key not in obj.__dict__:
        obj.__dict__[key] = compiled(getattr(obj, name))
    return obj.__dict__[key]
