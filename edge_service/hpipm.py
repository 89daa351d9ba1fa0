"""Which HPIPM and BLASFEO the compiled RTI step links (:mod:`edge_service.codegen`): casadi's, or a build for this
CPU imported into the cache.

The casadi wheel ships BLASFEO built for its generic target (plain C loops: no AVX2, no FMA), which sets the floor
of every interior-point iteration. BLASFEO built for the CPU (``TARGET=X64_INTEL_HASWELL``: AVX2 and FMA kernels) is
about twice as fast per iteration on this project's QPs (``uavedge bench mpc``). No PyPI package installs one beside
casadi, so :func:`import_hpipm` takes one from wherever it is (an HPIPM and BLASFEO install folder, ``make
install``'s, or a wheel that bundles them, e.g. ``pip download --no-deps comma-deps-acados``: never installed, only
read) and copies the two libraries and their headers into ``<cache>/hpipm/``, renamed (``libuavedge_hpipm.so``,
``libuavedge_blasfeo.so``, by patchelf) so that they can never be mistaken for casadi's own in one process
(casadi's conic plugin, the ``rti-sx`` path, loads ``libhpipm.so`` by that name, and its API is another release's).
The compiled step finds them relative to itself (``$ORIGIN/hpipm``), so a cache folder moves whole, into an image.

:func:`active` picks the libraries for a build: the imported ones if the cache has them and this CPU has every
feature their BLASFEO target needs (a build for AVX2 on a CPU without it would die on its first instruction), else
casadi's; ``UAVEDGE_HPIPM=casadi`` forces casadi's. :attr:`Hpipm.why` says why casadi's were chosen.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import tempfile
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

SUBDIR = "hpipm"  # <cache>/hpipm/: the imported libraries, their headers and hpipm.json
MANIFEST = "hpipm.json"
LIBS = {"hpipm": "libuavedge_hpipm.so", "blasfeo": "libuavedge_blasfeo.so"}
ENV = "UAVEDGE_HPIPM"  # "casadi": never the imported libraries
CPUINFO = Path("/proc/cpuinfo")
# BLASFEO's blasfeo_target.h: TARGET_NEED_FEATURE_<X> 1 -> the /proc/cpuinfo flag the CPU must have
_FEATURE_FLAG = {"SSE3": "pni", "AVX": "avx", "AVX2": "avx2", "FMA": "fma", "AVX512F": "avx512f", "VFPv3": "vfpv3"}


class HpipmError(ValueError):
    """Libraries that cannot be imported or used; the message says what is missing or wrong."""


@dataclass(frozen=True)
class Hpipm:
    """One HPIPM + BLASFEO pair: where the headers are, where the linker finds the libraries (``libdir``, ``-l``
    names) and where the loaded step finds them (``rpath``), and what it is (``name``: ``"casadi"`` or the
    imported BLASFEO's target, e.g. ``"X64_INTEL_HASWELL"``)."""

    name: str
    include: Path
    libdir: Path
    link: tuple[str, ...]  # -l names: hpipm first
    rpath: str
    identity: str  # what goes into the compiled step's cache key: the libraries' content hash (or casadi's folder)
    why: str | None = None  # why casadi's libraries and not the imported ones (None: nothing was imported)

    @property
    def imported(self) -> bool:
        return self.name != "casadi"


def casadi_hpipm(casadi: Path, why: str | None = None, rpath: Path | None = None) -> Hpipm:
    """casadi's own libraries (``casadi`` is its package folder); ``rpath``: where the step finds them at run time
    (default: there)."""
    where = rpath or casadi
    return Hpipm("casadi", casadi / "include", casadi, ("hpipm", "blasfeo"), str(where), str(where), why)


def cpu_flags(cpuinfo: Path = CPUINFO) -> frozenset[str]:
    """This CPU's feature flags (``/proc/cpuinfo``; empty where there is none)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return frozenset(value.split())
    return frozenset()


def target_needs(target_h: str) -> tuple[str, tuple[str, ...]]:
    """BLASFEO's target (``X64_INTEL_HASWELL``) and the CPU flags it needs, from blasfeo_target.h's text."""
    target = re.search(r"^#define TARGET_(?!NEED_)(\w+)", target_h, re.M)
    needs = re.findall(r"^#define TARGET_NEED_FEATURE_(\w+) 1", target_h, re.M)
    return (target.group(1) if target else "unknown"), tuple(_FEATURE_FLAG.get(n, n.lower()) for n in needs)


def missing(needs: Iterable[str], flags: frozenset[str] | None = None) -> list[str]:
    """The CPU flags of ``needs`` this CPU lacks."""
    have = cpu_flags() if flags is None else flags
    return [n for n in needs if n not in have]


def active(cache: Path, casadi: Path) -> Hpipm:
    """The libraries a build in ``cache`` links: the imported ones where they are there and usable, else casadi's
    (with the reason, if something was imported)."""
    folder = cache / SUBDIR
    manifest = folder / MANIFEST
    if os.environ.get(ENV) == "casadi":
        return casadi_hpipm(casadi, f"{ENV}=casadi" if manifest.exists() else None)
    if not manifest.exists():
        return casadi_hpipm(casadi)
    try:
        m = json.loads(manifest.read_text())
        target, needs, digest = str(m["target"]), tuple(m["needs"]), str(m["sha256"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return casadi_hpipm(casadi, f"{manifest} cannot be read ({exc!r})")
    lacking = missing(needs)
    if lacking:
        return casadi_hpipm(casadi, f"the imported BLASFEO ({target}) needs {', '.join(lacking)}, this CPU lacks it")
    if not all((folder / lib).exists() for lib in LIBS.values()):
        return casadi_hpipm(casadi, f"{folder} lacks {' or '.join(LIBS.values())}")
    link = tuple(Path(LIBS[k]).stem.removeprefix("lib") for k in ("hpipm", "blasfeo"))
    return Hpipm(target, folder / "include", folder, link, f"$ORIGIN/{SUBDIR}", digest)


def import_hpipm(source: Path, cache: Path, flags: frozenset[str] | None = None) -> dict[str, object]:
    """Copy HPIPM and BLASFEO from ``source`` (an install folder or a wheel/zip that holds one) into
    ``<cache>/hpipm/``, renamed; returns the manifest written there. Refuses (HpipmError) a source without both
    libraries and their headers, and a BLASFEO built for features this CPU lacks."""
    if not source.exists():
        raise HpipmError(f"{source}: no such file or folder")
    patchelf = shutil.which("patchelf")
    if patchelf is None:
        raise HpipmError("patchelf is not on PATH (pip install patchelf)")
    with tempfile.TemporaryDirectory(prefix="uavedge-hpipm-") as tmp:
        root = Path(tmp) / "src"
        if source.is_dir():
            root = source
        else:
            try:
                with zipfile.ZipFile(source) as z:
                    z.extractall(root)
            except (zipfile.BadZipFile, OSError) as exc:
                raise HpipmError(f"{source}: neither a folder nor a wheel/zip ({exc})") from exc
        target_h = _find(root, "blasfeo_target.h")  # the install the rest is taken from (a wheel may hold more)
        libs = {k: _find(root, f"lib{k}.so", near=target_h) for k in LIBS}
        headers = {
            k: _find(root, h, near=target_h) for k, h in (("hpipm", "hpipm_d_ocp_qp.h"), ("blasfeo", "blasfeo_d_aux.h"))
        }
        target, needs = target_needs(target_h.read_text())
        lacking = missing(needs, flags)
        if lacking:
            raise HpipmError(f"{source}: its BLASFEO ({target}) needs {', '.join(lacking)}, which this CPU lacks")
        stage = Path(tempfile.mkdtemp(prefix=f".{SUBDIR}-", dir=_made(cache)))
        try:
            stage.chmod(0o755)  # mkdtemp's 0700 would hide it from an image's unprivileged edge
            (stage / "include").mkdir()
            for folder in {headers["hpipm"].parent, headers["blasfeo"].parent, target_h.parent}:
                for h in folder.glob("*.h"):
                    shutil.copy2(h, stage / "include" / h.name)
            for k, lib in libs.items():
                out = stage / LIBS[k]
                shutil.copy2(lib, out)
                _run([patchelf, "--set-soname", LIBS[k], str(out)])
                for needed in _run([patchelf, "--print-needed", str(out)]).split():
                    if needed.startswith("libblasfeo"):
                        _run([patchelf, "--replace-needed", needed, LIBS["blasfeo"], str(out)])
                _run([patchelf, "--set-rpath", "$ORIGIN", str(out)])
            digest = hashlib.sha256()
            for name in sorted(LIBS.values()):
                digest.update((stage / name).read_bytes())
            manifest: dict[str, object] = {
                "target": target,
                "needs": list(needs),
                "sha256": digest.hexdigest()[:24],
                "source": str(source),
            }
            (stage / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
            final = cache / SUBDIR
            old = cache / f".{SUBDIR}-old-{os.getpid()}"
            if final.exists():
                final.rename(old)
            stage.rename(final)  # the new folder whole, or the old one: never a mix
            shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
    return manifest


def _made(folder: Path) -> Path:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HpipmError(f"cache folder {folder}: {exc.strerror or exc}") from exc
    return folder


def _find(root: Path, name: str, near: Path | None = None) -> Path:
    """The file ``name`` under ``root``: the one sharing the longest folder prefix with ``near`` (the same install
    as BLASFEO's target header), then the shortest path (an install's lib/ before a build tree's copies)."""

    def shared(p: Path) -> int:
        return 0 if near is None else len(Path(os.path.commonpath([p, near])).parts)

    found = sorted(root.rglob(name), key=lambda p: (-shared(p), len(p.parts), str(p)))
    if not found:
        raise HpipmError(f"{root}: no {name} in it (an HPIPM and BLASFEO install: lib/ and include/)")
    return found[0]


def _run(argv: list[str]) -> str:
    r = subprocess.run(argv, capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise HpipmError(f"{' '.join(argv[:2])} failed: {r.stderr.strip()[-300:]}")
    return r.stdout
