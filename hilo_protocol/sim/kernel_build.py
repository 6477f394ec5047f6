"""Build the simulator's closed loop ahead of time: a compiled module beside the package.

:func:`hilo_protocol.sim.loop.advance_legs_python` compiled by numba's ahead-of-time
compiler (``numba.pycc``) into an extension module, ``_kernel_aot``, with its manifest
``_kernel_aot.json`` (:mod:`hilo_protocol.sim.kernel_aot` reads both). With it, a process
runs the kernel without importing numba at all, which is most of a simulated day's
start-up (≈ 0.9 s of CPU: numba, its registries and scipy, which numba imports).

The wheel's build runs it (``hatch_build.py``, so ``pip install .`` builds it on the
machine it installs on, for that machine's CPU); if it cannot (no C compiler, no numba in
the build), the install goes on and the simulator compiles the kernel just in time, as
before. In a checkout (an editable install), build it into the source folder with::

    python -m hilo_protocol.sim.kernel_build

The module is the same IEEE-754 arithmetic as the pure-Python function, bit for bit
(``tests/test_sim_kernel.py``); the manifest ties it to the exact source of
``loop.py`` and to the CPU it was built for, and the simulator ignores a module whose
manifest does not match.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

from hilo_protocol.sim import kernel_aot

#: The kernel's argument types, as :func:`hilo_protocol.sim.loop.advance_legs` passes
#: them (C-contiguous float64 / int64 arrays, then the sample range).
SIGNATURE = ("void(f8[:, ::1], f8[:, ::1], i8[::1], f8[:, ::1], f8[:, :, ::1], i8[:, ::1], "
             "f8[:, ::1], f8[:, :, ::1], f8[:, :, ::1], i8, i8)")


def build(folder: Path) -> list[Path]:
    """Compile the kernel into ``folder``; the files written (module, then manifest)."""
    import llvmlite.binding as llvm
    import numba

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numba.pycc's pending deprecation
        from numba.pycc import CC

    from hilo_protocol.sim import loop

    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        cc = CC(kernel_aot.MODULE)
        cc.output_dir = tmp
        cc.target_cpu = "host"  # the manifest records which; another CPU compiles in time
        cc.verbose = False
        cc.export("advance_legs", SIGNATURE)(loop.advance_legs_python)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cc.compile()
        built = [p for p in Path(tmp).iterdir() if p.name.startswith(kernel_aot.MODULE + ".")]
        if len(built) != 1:
            raise RuntimeError(f"numba.pycc wrote {[p.name for p in built]}, expected one "
                               "extension module")
        module = folder / built[0].name
        shutil.copyfile(built[0], module)
    manifest = folder / kernel_aot.MANIFEST
    manifest.write_text(json.dumps({
        "source_sha256": kernel_aot.source_digest(),
        "cpu": llvm.get_host_cpu_name(),
        "cpu_features": llvm.get_host_cpu_features().flatten(),
        "cpu_fingerprint": kernel_aot.cpu_fingerprint(),
        "numba": numba.__version__,
    }, indent=1) + "\n")
    return [module, manifest]


def main(argv: list[str] | None = None) -> int:
    """``python -m hilo_protocol.sim.kernel_build [FOLDER]`` (default: the package's)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", nargs="?", type=Path, default=kernel_aot.folder(),
                        help="where to write the module (default: %(default)s)")
    args = parser.parse_args(argv)
    for path in build(args.folder):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
