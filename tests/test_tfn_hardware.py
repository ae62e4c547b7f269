"""The learner on any CPU: precision chosen by the hardware, native kernels built per processor
(a foreign or stale cache entry is rebuilt, never loaded), PyTorch with one warning where nothing
can be built."""
import os
import shutil
import subprocess
import sys
import warnings

import pytest

from tfn import hardware, native, native_build
from tfn.config import load_config


@pytest.fixture
def fake_cpu(monkeypatch):
    """Pretend to run on a CPU with the given feature flags (ISA caps cleared)."""
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    monkeypatch.delenv("ATEN_CPU_CAPABILITY", raising=False)

    def use(*flags):
        monkeypatch.setattr(hardware, "cpu_flags", lambda: frozenset(flags))
        monkeypatch.setattr(hardware, "cpu_model", lambda: "Test CPU")
    return use


def test_auto_picks_bf16_only_where_it_is_native(fake_cpu, monkeypatch):
    fake_cpu("avx2", "fma")
    p = hardware.resolve_precision("auto", "cpu")
    assert (p.name, p.requested) == ("fp32", "auto")
    assert "neither AVX512-BF16 nor AMX-BF16" in p.reason
    fake_cpu("avx2", "avx512f", "avx512_bf16", "amx_bf16")
    p = hardware.resolve_precision("auto", "cpu")
    assert p.name == "bf16" and "amx_bf16" in p.reason and "avx512_bf16" in p.reason
    # torch told to behave as on an AVX2 CPU: no native bf16 either
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    p = hardware.resolve_precision("auto", "cpu")
    assert p.name == "fp32" and "ONEDNN_MAX_CPU_ISA=AVX2" in p.reason
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA")
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "avx2")
    assert hardware.resolve_precision("auto", "cpu").name == "fp32"
    assert hardware.isa_cap()[:2] == (False, False)


def test_explicit_precision_wins_and_forced_bf16_warns_once(fake_cpu, monkeypatch):
    fake_cpu("avx2")
    monkeypatch.setattr(hardware, "_slow_bf16_warned", set())
    assert hardware.resolve_precision("fp32", "cpu").name == "fp32"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        first = hardware.resolve_precision("bf16", "cpu")
        second = hardware.resolve_precision("bf16", "cpu")
    assert first.name == second.name == "bf16"
    slow = [str(w.message) for w in caught if "emulated" in str(w.message)]
    assert len(slow) == 1 and "many times slower" in slow[0] and "Test CPU" in slow[0]
    fake_cpu("avx512f", "avx512_bf16")
    with warnings.catch_warnings():
        warnings.simplefilter("error")                   # native: no warning
        assert hardware.resolve_precision("bf16", "cpu").name == "bf16"
    with pytest.raises(ValueError, match="precision must be one of"):
        hardware.resolve_precision("fp16", "cpu")


def test_config_precision_is_checked_and_the_old_key_named(tmp_path):
    assert load_config(None).policy.precision == "auto"
    with pytest.raises(ValueError, match="'policy.precision' must be one of"):
        load_config(None, ["policy.precision=fp16"])
    with pytest.raises(ValueError, match="'policy.bf16' was replaced by 'policy.precision'"):
        load_config(None, ["policy.bf16=true"])


def test_policy_records_its_precision(fake_cpu):
    import torch

    from tfn.policies import PolicyConfig, TaskSpec, build_policy

    fake_cpu("avx2")
    policy = build_policy(PolicyConfig(neighbors1=8, neighbors2=8), TaskSpec("PourWater-3D", ["a", "b"], [0, 1, 5]))
    assert policy.precision.name == "fp32"
    assert all(m.compute_dtype == torch.float32 for m in policy.net.modules() if hasattr(m, "compute_dtype"))
    assert policy.precision.as_dict()["precision_requested"] == "auto"


def test_build_key_follows_the_cpu_and_the_flags(fake_cpu):
    fake_cpu("avx2")
    source = "int f(void) { return 1; }"
    base = native_build.build_key(source, ["-O2"])
    assert base is not None and base == native_build.build_key(source, ["-O2"])
    assert native_build.build_key(source, ["-O3"]) != base
    assert native_build.build_key(source + " ", ["-O2"]) != base
    fake_cpu("avx2", "avx512f")
    assert native_build.build_key(source, ["-O2"]) != base
    assert native_build.build_key(source, ["-O2", "--no-such-flag"]) is None


def test_avx512_cap_builds_without_avx512(monkeypatch):
    import platform

    if platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip("an x86 build flag")
    if shutil.which(os.environ.get("CC", "cc")) is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    monkeypatch.delenv("ATEN_CPU_CAPABILITY", raising=False)
    first = native.compile_flags()[0]
    assert "-march=native" in first and "-mno-avx512f" in first
    macros = subprocess.run([os.environ.get("CC", "cc"), *first, "-dM", "-E", "-x", "c", os.devnull], capture_output=True, text=True)
    assert macros.returncode == 0 and "__AVX512F__" not in macros.stdout


def test_foreign_or_truncated_cache_entry_is_rebuilt(tmp_path):
    """A file at the cache path without this build's key (another CPU's library copied in, a
    truncated write) is rebuilt, never loaded; a valid entry is reused as it is."""
    source = ('const char tfn_build_key[] = "tfn-build-key:" TFN_BUILD_KEY;\n'
              "int answer(void) { return 42; }\n")
    flags = [["-O2"]]
    key = native_build.build_key(source, flags[0])
    if key is None:
        pytest.skip("no C compiler")
    path = tmp_path / f"probe_{key}.so"
    path.write_bytes(b"\x7fELF not really a library")
    built = native_build.build_shared_library("probe", source, str(tmp_path), flags)
    assert built == str(path) and native_build.carries_key(built, key)
    import ctypes
    assert ctypes.CDLL(built).answer() == 42
    mtime = os.stat(built).st_mtime_ns
    assert native_build.build_shared_library("probe", source, str(tmp_path), flags) == built
    assert os.stat(built).st_mtime_ns == mtime                     # reused, not rebuilt
    truncated = tmp_path / "truncated"                             # (a new file: the old one is mapped)
    truncated.write_bytes(path.read_bytes()[:200])
    os.replace(truncated, path)
    assert native_build.build_shared_library("probe", source, str(tmp_path), flags) == built
    assert ctypes.CDLL(built).answer() == 42


def test_no_compiler_means_pytorch_with_one_warning(tmp_path):
    code = ("import warnings, torch\n"
            "warnings.simplefilter('always')\n"
            "from tfn import native, pointops\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    idx, _ = pointops.farthest_point_sample(torch.rand(1, 50, 3), torch.tensor([50]), 0.5)\n"
            "    pointops.farthest_point_sample(torch.rand(1, 50, 3), torch.tensor([50]), 0.5)\n"
            "print('LIB', native.library(), idx.shape[1])\n"
            "print('WARN', sum('C kernels are not available' in str(x.message) for x in w))\n")
    env = dict(os.environ, CC=str(tmp_path / "no-such-cc"), TFN_CACHE=str(tmp_path / "cache"))
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "LIB None 25" in done.stdout and "WARN 1" in done.stdout
