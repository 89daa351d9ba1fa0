"""An HPIPM/BLASFEO built for the CPU, imported into the cache (edge_service.hpipm): what is taken from a source,
renamed so it never meets casadi's own in one process, refused where the CPU lacks what its BLASFEO needs, and the
compiled step linked with it solving as the one linked with casadi's. The imported pair here is casadi's own,
laid out as an install (the fast build this is for, BLASFEO's X64_INTEL_HASWELL target, is not on this test
machine's PyPI as a package one may install; `uavedge bench mpc` measures it where it was imported)."""

import json
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("casadi")

from edge_service import codegen, hpipm
from edge_service.mpc import COMPILED, CompiledNmpc, Nmpc
from experiments.bench import closed_loop
from uavedge.missions import by_name

CASADI = codegen.casadi_dir()
HASWELL_H = """#ifndef TARGET_X64_INTEL_HASWELL
#define TARGET_X64_INTEL_HASWELL
#endif
#ifndef TARGET_NEED_FEATURE_AVX2
#define TARGET_NEED_FEATURE_AVX2 1
#endif
#ifndef TARGET_NEED_FEATURE_FMA
#define TARGET_NEED_FEATURE_FMA 1
#endif
#ifndef TARGET_NEED_FEATURE_SSE3
/* #undef TARGET_NEED_FEATURE_SSE3 */
#endif
"""
needs_tools = pytest.mark.skipif(
    codegen.find_compiler() is None or shutil.which("patchelf") is None,
    reason="needs a C compiler and patchelf (pip install patchelf) on PATH",
)


def _install(root: Path, target_h: str | None = None) -> Path:
    """casadi's HPIPM and BLASFEO laid out as `make install` lays them out (lib/, include/{hpipm,blasfeo}/include)."""
    (root / "lib").mkdir(parents=True)
    for name in ("hpipm", "blasfeo"):
        shutil.copy2(CASADI / f"lib{name}.so", root / "lib" / f"lib{name}.so")
        inc = root / "include" / name / "include"
        inc.mkdir(parents=True)
        for h in CASADI.joinpath("include").glob(f"{name}_*.h"):
            shutil.copy2(h, inc / h.name)
        if name == "blasfeo":
            shutil.copy2(CASADI / "include" / "blasfeo.h", inc / "blasfeo.h")
    if target_h is not None:
        (root / "include" / "blasfeo" / "include" / "blasfeo_target.h").write_text(target_h)
    return root


def test_the_blasfeo_target_and_what_it_needs_of_the_cpu():
    assert hpipm.target_needs(HASWELL_H) == ("X64_INTEL_HASWELL", ("avx2", "fma"))
    generic = (CASADI / "include" / "blasfeo_target.h").read_text()
    assert hpipm.target_needs(generic) == ("GENERIC", ())
    assert hpipm.missing(("avx2", "fma"), frozenset({"sse2", "avx2"})) == ["fma"]


def test_cpu_flags_are_read_from_cpuinfo(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 fma\n\nprocessor\t: 1\nflags\t\t: fpu sse2 avx2 fma\n")
    assert hpipm.cpu_flags(info) == {"fpu", "sse2", "avx2", "fma"}
    assert hpipm.cpu_flags(tmp_path / "none") == frozenset()


@needs_tools
def test_a_blasfeo_for_features_the_cpu_lacks_is_refused_by_name(tmp_path):
    src = _install(tmp_path / "inst", HASWELL_H)
    with pytest.raises(hpipm.HpipmError, match=r"X64_INTEL_HASWELL.*needs avx2, fma, which this CPU lacks"):
        hpipm.import_hpipm(src, tmp_path / "cache", flags=frozenset({"sse2"}))
    assert not (tmp_path / "cache" / hpipm.SUBDIR).exists()


@needs_tools
def test_imported_libraries_for_another_cpu_are_not_linked(tmp_path, monkeypatch):
    """A cache moved to a CPU without the features (an image on an older host): casadi's, and why."""
    cache = tmp_path / "cache"
    hpipm.import_hpipm(_install(tmp_path / "inst", HASWELL_H), cache, flags=frozenset({"avx2", "fma"}))
    monkeypatch.setattr(hpipm, "cpu_flags", lambda cpuinfo=hpipm.CPUINFO: frozenset({"sse2"}))
    lib = hpipm.active(cache, CASADI)
    assert not lib.imported and lib.why is not None and "needs avx2, fma, this CPU lacks it" in lib.why
    monkeypatch.setattr(hpipm, "cpu_flags", lambda cpuinfo=hpipm.CPUINFO: frozenset({"avx2", "fma"}))
    assert hpipm.active(cache, CASADI).name == "X64_INTEL_HASWELL"
    monkeypatch.setenv(hpipm.ENV, "casadi")
    forced = hpipm.active(cache, CASADI)
    assert not forced.imported and forced.why == f"{hpipm.ENV}=casadi"


@pytest.mark.parametrize("what, missing", [("lib", "libhpipm.so"), ("include", "hpipm_d_ocp_qp.h")])
@needs_tools
def test_a_source_without_the_libraries_or_headers_is_refused_by_name(tmp_path, what, missing):
    src = _install(tmp_path / "inst")
    for p in src.rglob("*hpipm*"):
        if p.is_file() and what in p.parts:
            p.unlink()
    with pytest.raises(hpipm.HpipmError, match=missing):
        hpipm.import_hpipm(src, tmp_path / "cache")
    with pytest.raises(hpipm.HpipmError, match="no such file"):
        hpipm.import_hpipm(tmp_path / "nowhere", tmp_path / "cache")
    (tmp_path / "bad.whl").write_text("not a zip")
    with pytest.raises(hpipm.HpipmError, match="neither a folder nor a wheel"):
        hpipm.import_hpipm(tmp_path / "bad.whl", tmp_path / "cache")


@needs_tools
def test_the_libraries_come_from_the_install_with_the_target_header(tmp_path):
    """A wheel may hold more than one copy (comma's bundles casadi beside acados): the libraries and headers are
    taken from the install that holds blasfeo_target.h, not from a shorter path elsewhere."""
    src = _install(tmp_path / "w" / "pkg" / "data" / "install")
    decoy = tmp_path / "w" / "other"
    decoy.mkdir()
    for name in ("libhpipm.so", "libblasfeo.so"):
        (decoy / name).write_text("not an ELF file")  # picked, patchelf would fail on it
    manifest = hpipm.import_hpipm(tmp_path / "w", tmp_path / "cache")
    assert manifest["target"] == "GENERIC" and src.exists()


def _readelf(path: Path, what: str) -> list[str]:
    out = subprocess.run(["patchelf", what, str(path)], capture_output=True, text=True, check=True).stdout
    return out.split()


@needs_tools
@pytest.mark.parametrize("as_wheel", [False, True])
def test_an_imported_hpipm_is_renamed_and_the_step_solves_as_with_casadis(tmp_path, as_wheel):
    """From a folder or a wheel: the libraries renamed (soname, the BLASFEO they need, found beside them), the
    compiled step linked with them by a relative path, keyed apart from casadi's, and flying the same closed loop
    as the step linked with casadi's, in one process with casadi's own HPIPM (the rti-sx path) loaded too."""
    src = _install(tmp_path / "inst")
    if as_wheel:
        wheel = tmp_path / "fast-0.1-py3-none-any.whl"
        with zipfile.ZipFile(wheel, "w") as z:
            for p in src.rglob("*"):
                z.write(p, Path("fast.data/purelib") / p.relative_to(src))
        src = wheel
    cache = tmp_path / "cache"
    manifest = hpipm.import_hpipm(src, cache)
    folder = cache / hpipm.SUBDIR
    assert manifest["target"] == "GENERIC" and json.loads((folder / hpipm.MANIFEST).read_text()) == manifest
    assert _readelf(folder / "libuavedge_hpipm.so", "--print-soname") == ["libuavedge_hpipm.so"]
    assert "libuavedge_blasfeo.so" in _readelf(folder / "libuavedge_hpipm.so", "--print-needed")
    assert _readelf(folder / "libuavedge_blasfeo.so", "--print-soname") == ["libuavedge_blasfeo.so"]
    assert (folder / "include" / "hpipm_d_ocp_qp.h").exists() and (folder / "include" / "blasfeo_target.h").exists()

    fast = CompiledNmpc("rti", horizon=12, cache=cache)
    plain = CompiledNmpc("rti", horizon=12, cache=tmp_path / "plain")
    assert fast.backend == plain.backend == COMPILED
    assert fast.hpipm == "GENERIC" and plain.hpipm == "casadi"
    assert fast.built is not None and plain.built is not None and fast.built.key != plain.built.key
    needed = _readelf(fast.built.path, "--print-needed")
    assert "libuavedge_hpipm.so" in needed and "libhpipm.so" not in needed
    assert _readelf(fast.built.path, "--print-rpath") == ["$ORIGIN/hpipm"]
    m = by_name("circle")
    runs = [closed_loop(c.controller(), m, 4.0) for c in (fast, plain)]
    sx = closed_loop(Nmpc("rti-sx", horizon=12), m, 1.0)  # casadi's libhpipm.so loaded beside the imported one
    assert all(r["ok"].all() for r in (*runs, sx))
    np.testing.assert_allclose(runs[0]["x"], runs[1]["x"], rtol=0, atol=1e-9)
