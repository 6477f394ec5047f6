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
