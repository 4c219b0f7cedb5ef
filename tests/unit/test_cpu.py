"""robot_app.cpu: what the CPU offers torch, the benchmarks' header line, and the learner's
refusal of bf16 where it would be emulated. The machine-dependent detection is replaced by a
fixed CpuInfo, so every case runs the same on any CPU."""

from __future__ import annotations

import pytest
import torch
from pydantic import ValidationError

from robot_app import cpu
from robot_app.config import validate_model
from robot_app.errors import ConfigError
from robot_app.learning.dynamics import DynamicsConfig

EPYC = cpu.CpuInfo(model="AMD EPYC 7B13", capability="AVX2", avx512_bf16=False, amx=False)
XEON = cpu.CpuInfo(model="Intel(R) Xeon(R) Platinum 8481C", capability="AVX512",
                   avx512_bf16=True, amx=True)


@pytest.fixture
def on_cpu(monkeypatch):
    """on_cpu(info): make robot_app.cpu report `info` as this machine's CPU."""
    def use(info: cpu.CpuInfo) -> None:
        monkeypatch.setattr(cpu, "detect", lambda: info)
    return use


# --- the header --------------------------------------------------------------------------------

def test_the_header_names_model_capability_native_bf16_and_threads():
    assert cpu.header(threads=2, info=EPYC) == (
        "CPU: AMD EPYC 7B13 · torch capability AVX2 · native bf16: no · threads 2")
    assert cpu.header(threads=1, info=XEON) == (
        "CPU: Intel(R) Xeon(R) Platinum 8481C · torch capability AVX512 · native bf16: yes · "
        "threads 1")


def test_the_header_shows_a_onednn_cap_and_defaults_to_torchs_threads_now():
    capped = cpu.CpuInfo("Intel Xeon", "AVX2", avx512_bf16=True, amx=True, onednn_isa="AVX2")
    assert cpu.header(threads=2, info=capped) == (
        "CPU: Intel Xeon · torch capability AVX2 · native bf16: no (ONEDNN_MAX_CPU_ISA=AVX2) · "
        "threads 2")
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert cpu.header(info=EPYC).endswith("· threads 1")
    finally:
        torch.set_num_threads(previous)


def test_this_machines_header_carries_torchs_own_capability_string():
    line = cpu.header()
    fields = line.split(" · ")
    assert len(fields) == 4 and fields[0].startswith("CPU: ") and len(fields[0]) > len("CPU: ")
    assert fields[1] == f"torch capability {torch.backends.cpu.get_cpu_capability()}"
    assert fields[2].startswith(("native bf16: yes", "native bf16: no"))
    assert fields[3] == f"threads {torch.get_num_threads()}"
    assert cpu.detect() is cpu.detect()  # read once


# --- detection ---------------------------------------------------------------------------------

@pytest.mark.parametrize("avx512_bf16, amx, onednn_isa, native", [
    (False, False, None, False),  # AVX2-only EPYC: emulated
    (True, False, None, True),  # Cooper Lake / Zen 4: AVX512_BF16
    (False, True, None, True),  # AMX tiles
    (True, True, "AVX2", False),  # an AMX machine with oneDNN capped: emulated again
    (True, True, "AVX512_CORE", False),  # AVX-512 without its bf16 part
    (True, True, "avx512_core_amx", True),
    (True, False, "AVX512_CORE_BF16", True),
    (False, False, "ALL", False),  # no cap cannot add instructions the CPU lacks
])
def test_bf16_is_native_only_with_bf16_hardware_that_onednn_may_use(avx512_bf16, amx,
                                                                     onednn_isa, native):
    info = cpu.CpuInfo("some CPU", "AVX512", avx512_bf16, amx, onednn_isa)
    assert info.native_bf16 is native and cpu.native_bf16(info) is native
    assert (cpu.bf16_refusal(info) is None) is native


def test_the_model_name_falls_back_to_platform_processor_without_proc_cpuinfo(monkeypatch):
    def no_file(*args, **kwargs):
        raise FileNotFoundError("/proc/cpuinfo")

    monkeypatch.setattr(cpu, "open", no_file, raising=False)
    monkeypatch.setattr(cpu.platform, "processor", lambda: "arm")
    assert cpu._cpu_model() == "arm"
    monkeypatch.setattr(cpu.platform, "processor", lambda: "")
    assert cpu._cpu_model() == "unknown CPU"


def test_a_missing_or_failing_private_torch_check_counts_as_no(monkeypatch):
    monkeypatch.delattr(torch.cpu, "_is_amx_tile_supported", raising=False)
    assert cpu._torch_flag("_is_amx_tile_supported") is False

    def broken():
        raise RuntimeError("cpuinfo failed")

    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", broken, raising=False)
    assert cpu._torch_flag("_is_avx512_bf16_supported") is False


# --- the learner refuses emulated bf16 ---------------------------------------------------------

def test_dynamics_config_refuses_bf16_on_a_cpu_without_native_bf16_and_says_why(on_cpu):
    on_cpu(EPYC)
    with pytest.raises(ValidationError) as caught:
        DynamicsConfig(bf16=True)
    message = str(caught.value)
    assert "bf16 = true: this CPU (AMD EPYC 7B13) has no native bf16 (torch capability AVX2)" \
        in message
    assert "bf16 would be emulated and far slower than float32" in message
    assert "leave bf16 = false (float32)" in message
    assert DynamicsConfig().bf16 is False  # the default, float32, is always accepted
    assert DynamicsConfig(bf16=False, compile=True).compile is True


def test_a_run_config_asking_for_emulated_bf16_is_a_config_error_naming_the_field(on_cpu):
    on_cpu(EPYC)
    from robot_app.learning.workers import AsyncConfig

    with pytest.raises(ConfigError, match=r"run\.toml: invalid configuration") as caught:
        validate_model(AsyncConfig, {"task": "reach", "dynamics": {"bf16": True}}, "run.toml")
    assert "  - dynamics: bf16 = true: this CPU" in str(caught.value)
    assert "no native bf16 (torch capability AVX2)" in str(caught.value)


def test_bf16_is_accepted_where_native_or_on_a_gpu(on_cpu, monkeypatch):
    on_cpu(XEON)
    assert DynamicsConfig(bf16=True, compile=True).bf16 is True
    on_cpu(EPYC)
    # bf16 on CUDA is the GPU's business (the trainer refuses 'cuda' without a GPU)
    assert DynamicsConfig(bf16=True, device="cuda").bf16 is True
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert DynamicsConfig(bf16=True, device="auto").bf16 is True
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValidationError, match="no native bf16"):
        DynamicsConfig(bf16=True, device="auto")  # "auto" without a GPU is the CPU
