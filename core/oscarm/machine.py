"""What this machine's CPU reports (Linux /proc/cpuinfo), for build flags, provenance and the
check that a compiled library can run here (a neutral module).

Generated C is compiled with ``-march=native``: the library may use every instruction-set
extension of the machine that built it. A folder carried to another machine (a cluster worker)
must only run where the CPU offers the same extensions; :data:`ISA_MACROS` maps the compiler's
predefined macros (what ``cc -march=native -dM -E`` resolved the target to) to the flag names
Linux reports, so the features a build needs can be recorded at build time and checked at load
time without a compiler.
"""

from __future__ import annotations

import functools
import platform
from pathlib import Path

#: GCC/Clang predefined macro -> /proc/cpuinfo flag of the x86 extensions a compiler may
#: use in generated arithmetic code. Macros not listed here (a target's tuning, MMX-with-SSE
#: math modes) do not name an instruction set the CPU must offer.
ISA_MACROS = {
    "__SSE__": "sse", "__SSE2__": "sse2", "__SSE3__": "pni", "__SSSE3__": "ssse3", "__SSE4_1__": "sse4_1",
    "__SSE4_2__": "sse4_2", "__POPCNT__": "popcnt", "__AVX__": "avx", "__AVX2__": "avx2", "__FMA__": "fma",
    "__F16C__": "f16c", "__BMI__": "bmi1", "__BMI2__": "bmi2", "__LZCNT__": "abm", "__MOVBE__": "movbe",
    "__AVX512F__": "avx512f", "__AVX512DQ__": "avx512dq", "__AVX512CD__": "avx512cd", "__AVX512BW__": "avx512bw",
    "__AVX512VL__": "avx512vl", "__AVX512IFMA__": "avx512ifma", "__AVX512VBMI__": "avx512vbmi",
    "__AVX512VBMI2__": "avx512_vbmi2", "__AVX512VNNI__": "avx512_vnni", "__AVX512BITALG__": "avx512_bitalg",
    "__AVX512VPOPCNTDQ__": "avx512_vpopcntdq", "__AVX512BF16__": "avx512_bf16", "__AVX512FP16__": "avx512_fp16",
    "__AVXVNNI__": "avx_vnni", "__AES__": "aes", "__PCLMUL__": "pclmulqdq", "__SHA__": "sha_ni", "__ADX__": "adx",
    "__GFNI__": "gfni", "__VAES__": "vaes", "__VPCLMULQDQ__": "vpclmulqdq",
}


@functools.lru_cache(maxsize=1)
def _cpuinfo() -> dict[str, str]:
    """The first processor's fields (name -> value); empty where /proc/cpuinfo is absent."""
    fields: dict[str, str] = {}
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return fields
    for line in text.splitlines():
        if not line.strip():
            break
        if ":" in line:
            name, value = line.split(":", 1)
            fields.setdefault(name.strip(), value.strip())
    return fields


def cpu_name() -> str:
    """The CPU's model name, e.g. ``"Intel(R) Xeon(R) Processor"``."""
    return _cpuinfo().get("model name") or platform.processor() or "unknown"


def cpu_flags() -> set[str]:
    """The CPU's feature flags (``avx512f``, ...); empty if unknown."""
    info = _cpuinfo()
    return set((info.get("flags") or info.get("Features") or "").split())


def cpu_ghz() -> float:
    """The clock the kernel reports for the first core, GHz (NaN if unknown)."""
    try:
        return float(_cpuinfo()["cpu MHz"]) / 1000
    except (KeyError, ValueError):
        return float("nan")


def features_from_macros(macros: str) -> list[str]:
    """The CPU flags a build needs, from the compiler's ``-dM -E`` output (sorted)."""
    defined = {line.split()[1] for line in macros.splitlines() if line.startswith("#define ") and len(line.split()) > 1}
    return sorted({flag for macro, flag in ISA_MACROS.items() if macro in defined})


def missing_features(required) -> list[str]:
    """The features of ``required`` this CPU does not report (empty: it can run the build).

    Where the CPU reports no flags at all (no /proc/cpuinfo), nothing can be checked and
    nothing is reported missing.
    """
    have = cpu_flags()
    if not have:
        return []
    return sorted(set(required) - have)
