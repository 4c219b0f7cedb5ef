"""What this CPU offers torch, detected once, and the one-line header every benchmark prints.

    from robot_app import cpu
    print(cpu.header())
    # CPU: AMD EPYC 7B13 · torch capability AVX2 · native bf16: no · threads 2
    if cpu.native_bf16(): ...  # only then is bfloat16 worth using on this CPU

Why this exists: the processor behind one machine kind changes from session to session. One day
it is an Intel Xeon with AVX-512 and AMX, where bf16 autocast ran a matmul about 7x faster than
float32 (about 2,300 vs 320 GFLOP/s on 2 threads); another day an AMD EPYC with AVX2 only, where
the same bf16 matmul is *emulated* (oneDNN converts to float32 and back element by element) and
runs at a few GFLOP/s, hundreds of times slower than float32: a bf16 benchmark stalled there for
minutes. So bf16 is a choice to make only where the CPU has it natively (AVX512_BF16 or AMX),
float32 stays the default, and every speed figure is printed beside the CPU it was measured on.

"Native bf16" here means: the hardware has AVX512_BF16 or AMX tiles (torch's own cpuinfo checks,
`torch.cpu._is_avx512_bf16_supported` / `_is_amx_tile_supported`, where this torch has them), and
oneDNN, which runs torch's CPU bf16 matmuls, is not capped below those instructions by
ONEDNN_MAX_CPU_ISA (or its old name DNNL_MAX_CPU_ISA). That cap is how an AVX-512 machine is made
to behave like an AVX2-only one (`ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2
MKL_ENABLE_INSTRUCTIONS=AVX2`): detection then says "no", matching what the matmuls do. On a CPU
that is not x86 (no such checks) bf16 counts as not native: refusing bf16 costs nothing, since
float32 is always correct.
"""

from __future__ import annotations

import functools
import os
import platform
from dataclasses import dataclass

import torch

# oneDNN ISA caps (ONEDNN_MAX_CPU_ISA values) at or above which bf16 matmuls are native; any
# other value (SSE41, AVX, AVX2, AVX2_VNNI, AVX512_CORE, AVX512_CORE_VNNI, ...) emulates them.
_ONEDNN_BF16_WORDS = ("BF16", "AMX", "FP16", "AVX10", "ALL", "DEFAULT")


@dataclass(frozen=True)
class CpuInfo:
    """The CPU as torch sees it.

    model: the "model name" of /proc/cpuinfo (platform.processor() elsewhere, "unknown CPU" when
    both are empty). capability: `torch.backends.cpu.get_cpu_capability()`, the widest vector
    instruction set torch dispatches its own kernels to ("AVX2", "AVX512", "DEFAULT", ...).
    avx512_bf16, amx: the hardware's bf16 instructions (False where torch cannot tell).
    onednn_isa: ONEDNN_MAX_CPU_ISA (or DNNL_MAX_CPU_ISA) when set, else None.
    """

    model: str
    capability: str
    avx512_bf16: bool
    amx: bool
    onednn_isa: str | None = None

    @property
    def native_bf16(self) -> bool:
        """True when bf16 matmuls run on bf16 hardware (AVX512_BF16 or AMX) rather than being
        emulated, which is far slower than float32."""
        if not (self.avx512_bf16 or self.amx):
            return False
        isa = (self.onednn_isa or "").strip().upper()
        return not isa or any(word in isa for word in _ONEDNN_BF16_WORDS)


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as info:
            for line in info:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and value.strip():
                    return value.strip()
    except OSError:
        pass
    return platform.processor().strip() or "unknown CPU"


def _torch_flag(name: str) -> bool:
    """torch.cpu.<name>() where this torch has it (private API: absent or failing -> False)."""
    check = getattr(torch.cpu, name, None)
    try:
        return bool(check()) if callable(check) else False
    except Exception:  # noqa: BLE001 - a private helper; any failure means "cannot tell"
        return False


@functools.lru_cache(maxsize=1)
def detect() -> CpuInfo:
    """The CPU this process runs on (read once; the environment caps are read at that time)."""
    try:
        capability = str(torch.backends.cpu.get_cpu_capability())
    except Exception:  # noqa: BLE001 - older torch or an odd platform
        capability = "unknown"
    return CpuInfo(model=_cpu_model(), capability=capability,
                   avx512_bf16=_torch_flag("_is_avx512_bf16_supported"),
                   amx=_torch_flag("_is_amx_tile_supported"),
                   onednn_isa=os.environ.get("ONEDNN_MAX_CPU_ISA")
                   or os.environ.get("DNNL_MAX_CPU_ISA"))


def native_bf16(info: CpuInfo | None = None) -> bool:
    """Whether bf16 is native on `info` (default: this CPU); see CpuInfo.native_bf16."""
    return (info or detect()).native_bf16


def bf16_refusal(info: CpuInfo | None = None) -> str | None:
    """None where bf16 is native on `info` (default: this CPU); otherwise why bf16 is refused,
    e.g. "this CPU has no native bf16 (torch capability AVX2): bf16 would be emulated and far
    slower than float32". Callers add what to do (which setting to leave at float32)."""
    info = info or detect()
    if info.native_bf16:
        return None
    capped = f", ONEDNN_MAX_CPU_ISA={info.onednn_isa}" if info.onednn_isa else ""
    return (f"this CPU ({info.model}) has no native bf16 (torch capability {info.capability}"
            f"{capped}): bf16 would be emulated and far slower than float32")


def header(threads: int | None = None, info: CpuInfo | None = None) -> str:
    """One line to print before any benchmark figure:
    "CPU: <model> · torch capability AVX2 · native bf16: no · threads N".

    threads: the torch intra-op threads the figures use (default: torch.get_num_threads() now,
    so call it after torch.set_num_threads). info: default this CPU.
    """
    info = info or detect()
    threads = torch.get_num_threads() if threads is None else threads
    capped = f" (ONEDNN_MAX_CPU_ISA={info.onednn_isa})" if info.onednn_isa else ""
    return (f"CPU: {info.model} · torch capability {info.capability} · native bf16: "
            f"{'yes' if info.native_bf16 else 'no'}{capped} · threads {threads}")
