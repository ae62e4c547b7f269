"""What this machine's processor executes natively, and the learner's precision chosen from it.

bf16 arithmetic is fast only where the hardware has it: AVX512-BF16 or AMX on x86 CPUs (a bf16
matmul then runs at ~3x float32), or a CUDA GPU. Elsewhere torch emulates it, ~30x slower than
float32 on an AVX2-only CPU. So `precision: auto` (the default) picks bf16 only where it is native
and float32 everywhere else; an explicit `fp32` or `bf16` is obeyed (a forced bf16 where it is
emulated warns once that it will be slow, and why).

The CPU's features come from /proc/cpuinfo (Linux; elsewhere none are assumed), capped by the two
variables with which torch is told to behave as on a smaller CPU: ONEDNN_MAX_CPU_ISA (oneDNN's
kernels) and ATEN_CPU_CAPABILITY (ATen's vectorised kernels). The same caps select what tfn's
native C kernels are compiled for (tfn.native), so one setting emulates a weaker CPU for all.
"""
from __future__ import annotations

import functools
import os
import platform
import warnings
from dataclasses import dataclass

PRECISIONS = ("auto", "fp32", "bf16")

# oneDNN's ISA names (ONEDNN_MAX_CPU_ISA), weakest first; a cap below AVX512_CORE_BF16 means no
# native bf16, below AVX512_CORE no AVX-512 at all
_ONEDNN_ISAS = ("SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI",
                "AVX512_CORE_BF16", "AVX10_1_512", "AVX512_CORE_FP16", "AVX10_1_512_AMX",
                "AVX512_CORE_AMX", "AVX10_1_512_AMX_FP16", "AVX512_CORE_AMX_FP16", "DEFAULT", "ALL")
# ATen's capability levels (ATEN_CPU_CAPABILITY) that exclude AVX-512
_ATEN_BELOW_AVX512 = ("default", "avx2")


@functools.lru_cache(maxsize=1)
def cpu_flags() -> frozenset:
    """The processor's feature flags (lower case, e.g. 'avx2', 'avx512_bf16', 'amx_bf16'), from
    /proc/cpuinfo's first 'flags' (x86) or 'Features' (ARM) line; empty where it cannot be read."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip().lower() in ("flags", "features"):
                    return frozenset(value.split())
    except OSError:
        pass
    return frozenset()


@functools.lru_cache(maxsize=1)
def cpu_model() -> str:
    """The processor's model name (/proc/cpuinfo's 'model name', else platform.processor())."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip().lower() == "model name":
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _onednn_rank(name: str) -> int | None:
    name = name.strip().upper()
    return _ONEDNN_ISAS.index(name) if name in _ONEDNN_ISAS else None


def isa_cap() -> tuple[bool, bool, str]:
    """-> (AVX-512 allowed, bf16 instructions allowed, why not) under ONEDNN_MAX_CPU_ISA and
    ATEN_CPU_CAPABILITY (both allowed when neither is set)."""
    aten = os.environ.get("ATEN_CPU_CAPABILITY", "").strip().lower()
    if aten in _ATEN_BELOW_AVX512:
        return False, False, f"ATEN_CPU_CAPABILITY={aten} caps the CPU below AVX-512"
    onednn = os.environ.get("ONEDNN_MAX_CPU_ISA", "")
    rank = _onednn_rank(onednn) if onednn else None
    if rank is not None and rank < _ONEDNN_ISAS.index("AVX512_CORE"):
        return False, False, f"ONEDNN_MAX_CPU_ISA={onednn} caps the CPU below AVX-512"
    if rank is not None and rank < _ONEDNN_ISAS.index("AVX512_CORE_BF16"):
        return True, False, f"ONEDNN_MAX_CPU_ISA={onednn} caps the CPU below AVX512_CORE_BF16"
    return True, True, ""


def cpu_bf16_native() -> tuple[bool, str]:
    """-> (whether this CPU executes bf16 matmuls natively, a one-line reason)."""
    flags = cpu_flags()
    have = sorted(f for f in ("avx512_bf16", "amx_bf16") if f in flags)
    if not have:
        return False, f"{cpu_model()} has neither AVX512-BF16 nor AMX-BF16"
    _, bf16_allowed, why = isa_cap()
    if not bf16_allowed:
        return False, f"{cpu_model()} has {' and '.join(have)}, but {why}"
    return True, f"{cpu_model()} has {' and '.join(have)}"


@dataclass(frozen=True)
class Precision:
    """The arithmetic of the networks' MLPs: `name` 'fp32' or 'bf16' (parameters, BatchNorm
    statistics, optimiser state, distances and the SVD stay float32 either way), how it was chosen
    (`requested`: 'auto', 'fp32' or 'bf16') and why (`reason`, one line)."""
    name: str
    requested: str
    reason: str

    @property
    def dtype(self):
        import torch

        return torch.bfloat16 if self.name == "bf16" else torch.float32

    def as_dict(self) -> dict:
        return {"precision": self.name, "precision_requested": self.requested, "precision_reason": self.reason}


_slow_bf16_warned: set = set()


def resolve_precision(requested: str = "auto", device: str = "cpu") -> Precision:
    """The precision for `requested` ('auto', 'fp32' or 'bf16') on `device` ('cpu', 'cuda', ...)."""
    if requested not in PRECISIONS:
        raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {requested!r}")
    kind = str(device).split(":")[0]
    if kind == "cuda":
        import torch

        native = bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
        why = "this CUDA device supports bf16" if native else "this CUDA device has no bf16 support"
    elif kind == "cpu":
        native, why = cpu_bf16_native()
    else:
        native, why = False, f"bf16 is not known to be native on device {kind!r}"
    if requested == "fp32":
        return Precision("fp32", requested, "fp32 requested by the config")
    if requested == "bf16":
        if not native and (kind, why) not in _slow_bf16_warned:
            _slow_bf16_warned.add((kind, why))
            warnings.warn(f"tfn: precision bf16 was requested, but {why}: bf16 is emulated there and the "
                          "networks will run many times slower than in fp32 (precision: auto picks fp32 here)",
                          RuntimeWarning, stacklevel=2)
        return Precision("bf16", requested, "bf16 requested by the config" + ("" if native else f" ({why})"))
    return Precision("bf16" if native else "fp32", requested, why)
