"""The CNN's compute dtype: ``"auto"`` picks bfloat16 only where the hardware runs it natively.

Measured on two CPUs in plain torch (``benchmarks/roofline.py``'s setting, 2048
frames, 2 threads): on a Xeon with AVX512-BF16 a learner epoch took 1.40 s in
bfloat16 against 3.34 s in float32 (2.4x faster); on a Xeon without it
(AVX512F only) bfloat16 is slower, 14.8 s against 9.6 s per epoch and 5.8 s
against 2.8 s of rollout inference (oneDNN then converts instead of computing
in bfloat16). GPUs of compute capability 8.0 (Ampere) or later have bfloat16
tensor cores. So ``"auto"`` (the default of ``model_config["cnn_compute_dtype"]``)
resolves to ``"bfloat16"`` on CPUs with AVX512-BF16 or AMX-BF16 and on Ampere
or later GPUs, and to ``"float32"`` elsewhere. The decision is made once per
process and device type and logged once; ``"float32"`` or ``"bfloat16"``
override it.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import torch

logger = logging.getLogger(__name__)

COMPUTE_DTYPES = ("auto", "float32", "bfloat16")


def cpu_bfloat16_flags(cpuinfo: str | None = None) -> list[str]:
    """The native-bfloat16 CPU features present: a subset of ["avx512_bf16", "amx_bf16"].

    Reads the kernel's flags (``/proc/cpuinfo``) where there are any, else
    asks torch (other platforms).
    """
    if cpuinfo is None:
        path = Path("/proc/cpuinfo")
        cpuinfo = path.read_text() if path.exists() else ""
    flag_line = next((line for line in cpuinfo.splitlines() if line.startswith("flags")), None)
    if flag_line is not None:
        flags = set(flag_line.split(":", 1)[-1].split())
        return [name for name in ("avx512_bf16", "amx_bf16") if name in flags]
    found = []
    if getattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)():
        found.append("avx512_bf16")
    if getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)():
        found.append("amx_bf16")
    return found


def native_bfloat16(device_type: str) -> tuple[bool, str]:
    """Whether ``device_type`` ("cpu", "cuda") runs bfloat16 natively, and why (for the log)."""
    if device_type == "cuda":
        if not torch.cuda.is_available():
            return False, "no CUDA device"
        major, minor = torch.cuda.get_device_capability()
        name = torch.cuda.get_device_name()
        return major >= 8, f"{name}, compute capability {major}.{minor} (bfloat16 needs >= 8.0)"
    if device_type == "cpu":
        flags = cpu_bfloat16_flags()
        if flags:
            return True, f"CPU has {', '.join(flags)}"
        return False, "CPU has neither avx512_bf16 nor amx_bf16"
    return False, f"device type {device_type!r}: bfloat16 not assumed"


@functools.cache
def resolve_compute_dtype(requested: str, device_type: str) -> str:
    """``requested`` if it names a dtype; for ``"auto"`` the decision for this device, logged once."""
    if requested not in COMPUTE_DTYPES:
        raise ValueError(f"cnn_compute_dtype {requested!r}; allowed: {list(COMPUTE_DTYPES)}")
    if requested != "auto":
        return requested
    native, reason = native_bfloat16(device_type)
    dtype = "bfloat16" if native else "float32"
    logger.info("cnn_compute_dtype 'auto' on %s: %s (%s)", device_type, dtype, reason)
    return dtype


def autocast_dtype(requested: str, device_type: str) -> torch.dtype | None:
    """The autocast dtype for a CNN forward on ``device_type``, or None for plain float32."""
    return torch.bfloat16 if resolve_compute_dtype(requested, device_type) == "bfloat16" else None
