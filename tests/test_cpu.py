"""The CPU a run records: its model and widest vector extensions, which decide whether bits reproduce."""

from sdmb.core.cpu import kind, this_cpu


def _cpuinfo(tmp_path, flags: str, model: str = "AMD EPYC"):
    path = tmp_path / "cpuinfo"
    path.write_text(f"processor\t: 0\nmodel name\t: {model}\nflags\t\t: fpu sse2 {flags}\n\n"
                    f"processor\t: 1\nmodel name\t: {model}\nflags\t\t: fpu sse2 {flags}\n")
    return path


def test_the_widest_extensions_are_named(tmp_path):
    avx2 = this_cpu(_cpuinfo(tmp_path, "avx avx2 fma"))
    assert avx2.startswith("AMD EPYC (AVX2;") and kind(avx2) == "AVX2"
    zen5 = this_cpu(_cpuinfo(tmp_path, "avx2 avx512f avx512_bf16"))
    assert kind(zen5) == "AVX512-BF16, AVX-512, AVX2"
    xeon = this_cpu(_cpuinfo(tmp_path, "avx2 avx512f avx512_bf16 amx_tile", "Intel Xeon"))
    assert kind(xeon).startswith("AMX") and kind(xeon) != kind(zen5) != kind(avx2)


def test_a_missing_cpuinfo_still_names_something(tmp_path):
    assert this_cpu(tmp_path / "absent")
