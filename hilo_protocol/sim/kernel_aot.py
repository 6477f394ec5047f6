"""The closed loop compiled ahead of time, if the install built it (no numba at run time).

:mod:`hilo_protocol.sim.kernel_build` writes the extension module :data:`MODULE` and its
manifest :data:`MANIFEST` into this folder. :func:`load` returns the module's kernel only
if the manifest matches this ``loop.py`` byte for byte and the CPU the module was built
for; otherwise it says why, and :func:`hilo_protocol.sim.loop.compiled_kernel` compiles
the kernel just in time with numba, as without a prebuilt module.
"""

from __future__ import annotations

import hashlib
import importlib
import json
from collections.abc import Callable
from pathlib import Path

#: The extension module's name, in this package.
MODULE = "_kernel_aot"
#: Its manifest, beside it: the ``loop.py`` it was built from and the CPU it was built for.
MANIFEST = "_kernel_aot.json"


def folder() -> Path:
    """The folder the module and its manifest live in (this package's)."""
    return Path(__file__).resolve().parent


def source_digest() -> str:
    """SHA-256 of ``loop.py``, the kernel's whole source (it calls nothing outside it)."""
    return hashlib.sha256((folder() / "loop.py").read_bytes()).hexdigest()


#: The lines of ``/proc/cpuinfo`` that say which CPU this is and what it can do.
_CPUINFO_KEYS = ("vendor_id", "cpu family", "model", "model name", "stepping", "flags")


def cpu_fingerprint(cpuinfo: Path = Path("/proc/cpuinfo")) -> str | None:
    """SHA-256 of the first processor's identity and flags in ``cpuinfo`` (None where
    there is none, e.g. not Linux): the same digest is the same CPU to the compiler,
    told without loading LLVM (≈ 0.1 s) as :func:`host_cpu` does."""
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as fh:
            lines = []
            for line in fh:
                if not line.strip():
                    break  # the first processor's block only: every core is alike
                key, _, value = line.partition(":")
                if key.strip() in _CPUINFO_KEYS:
                    lines.append(f"{key.strip()}:{value.strip()}")
    except OSError:
        return None
    if not any(line.startswith("flags:") for line in lines):
        return None
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()


def host_cpu() -> tuple[str, str]:
    """This machine's CPU as LLVM names it: (name, features), as the manifest records it."""
    import llvmlite.binding as llvm  # ≈ 0.05 s, against numba's ≈ 0.9 s

    return llvm.get_host_cpu_name(), llvm.get_host_cpu_features().flatten()


def load() -> tuple[Callable[..., None] | None, str]:
    """The prebuilt kernel and ``""``, or None and the reason it cannot be used."""
    manifest_file = folder() / MANIFEST
    try:
        manifest = json.loads(manifest_file.read_text())
    except FileNotFoundError:
        return None, "not built"
    except (OSError, ValueError) as exc:
        return None, f"unreadable manifest {manifest_file}: {exc}"
    if not isinstance(manifest, dict) or manifest.get("source_sha256") != source_digest():
        return None, "built from another version of loop.py"
    fingerprint = manifest.get("cpu_fingerprint")
    if fingerprint is None or fingerprint != cpu_fingerprint():  # else: the very CPU
        try:
            cpu = host_cpu()
        except ImportError as exc:
            return None, f"cannot tell the CPU: {exc}"
        if (manifest.get("cpu"), manifest.get("cpu_features")) != cpu:
            return None, (f"built for another CPU ({manifest.get('cpu')}, this one is "
                          f"{cpu[0]})")
    try:
        module = importlib.import_module(f"{__package__}.{MODULE}")
    except ImportError as exc:
        return None, f"cannot import it: {exc}"
    kernel = getattr(module, "advance_legs", None)
    if not callable(kernel):
        return None, "the module has no advance_legs"
    return kernel, ""
