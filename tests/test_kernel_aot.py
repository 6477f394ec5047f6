"""The prebuilt kernel is used only when its manifest matches this source and this CPU.

(That the prebuilt module gives the pure-Python samples bit for bit:
``tests/test_sim_kernel.py``.)
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from hilo_protocol.sim import kernel_aot


@pytest.fixture
def folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A package folder holding this ``loop.py`` and nothing built."""
    shutil.copyfile(kernel_aot.folder() / "loop.py", tmp_path / "loop.py")
    monkeypatch.setattr(kernel_aot, "folder", lambda: tmp_path)
    return tmp_path


def write_manifest(folder: Path, **changes: object) -> None:
    cpu, features = kernel_aot.host_cpu()
    manifest = {"source_sha256": kernel_aot.source_digest(), "cpu": cpu,
                "cpu_features": features, "numba": "0"}
    manifest.update(changes)
    (folder / kernel_aot.MANIFEST).write_text(json.dumps(manifest))


def test_nothing_built_is_said(folder: Path) -> None:
    assert kernel_aot.load() == (None, "not built")


def test_a_module_built_from_another_loop_py_is_not_used(folder: Path) -> None:
    write_manifest(folder)
    (folder / "loop.py").write_text((folder / "loop.py").read_text() + "\n# edited\n")
    assert kernel_aot.load() == (None, "built from another version of loop.py")


def test_a_module_built_for_another_cpu_is_not_used(folder: Path) -> None:
    write_manifest(folder, cpu="pentium4")
    kernel, why = kernel_aot.load()
    assert kernel is None and why.startswith("built for another CPU (pentium4")
    write_manifest(folder, cpu_features="+sse2")
    assert kernel_aot.load()[0] is None
    # another CPU's /proc/cpuinfo: LLVM is asked, and says it is another CPU
    write_manifest(folder, cpu="pentium4", cpu_fingerprint="0" * 64)
    assert kernel_aot.load()[1].startswith("built for another CPU (pentium4")


def test_the_cpuinfo_fingerprint_tells_the_cpu_without_llvm(folder: Path, tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    def no_llvm() -> tuple[str, str]:
        raise AssertionError("LLVM asked although /proc/cpuinfo said it is this CPU")

    monkeypatch.setattr(kernel_aot, "MODULE", "_no_such_kernel")
    here = kernel_aot.cpu_fingerprint()
    if here is None:
        pytest.skip("no /proc/cpuinfo here")
    write_manifest(folder, cpu="pentium4", cpu_fingerprint=here)
    monkeypatch.setattr(kernel_aot, "host_cpu", no_llvm)
    assert kernel_aot.load()[1].startswith("cannot import it")  # past the CPU check


def test_the_fingerprint_is_of_the_first_processor_and_its_flags(tmp_path: Path) -> None:
    block = ("processor\t: {n}\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC\n"
             "cpu MHz\t\t: {mhz}\nflags\t\t: fpu sse2 avx2{extra}\n\n")
    one, two, other = (tmp_path / n for n in ("one", "two", "other"))
    one.write_text(block.format(n=0, mhz=2000, extra="") + block.format(n=1, mhz=1, extra=""))
    two.write_text(block.format(n=0, mhz=3100, extra="") + block.format(n=1, mhz=9, extra=" x"))
    other.write_text(block.format(n=0, mhz=2000, extra=" avx512f"))
    assert kernel_aot.cpu_fingerprint(one) == kernel_aot.cpu_fingerprint(two)
    assert kernel_aot.cpu_fingerprint(one) != kernel_aot.cpu_fingerprint(other)
    (tmp_path / "none").write_text("processor\t: 0\n")
    assert kernel_aot.cpu_fingerprint(tmp_path / "none") is None
    assert kernel_aot.cpu_fingerprint(tmp_path / "missing") is None


def test_a_damaged_manifest_is_not_used(folder: Path) -> None:
    (folder / kernel_aot.MANIFEST).write_text("{not json")
    kernel, why = kernel_aot.load()
    assert kernel is None and why.startswith("unreadable manifest")
    (folder / kernel_aot.MANIFEST).write_text("[]")
    assert kernel_aot.load() == (None, "built from another version of loop.py")


def test_a_matching_manifest_without_its_module_is_not_used(folder: Path,
                                                            monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    write_manifest(folder)
    monkeypatch.setattr(kernel_aot, "MODULE", "_no_such_kernel")
    kernel, why = kernel_aot.load()
    assert kernel is None and why.startswith("cannot import it")
