"""The conformance suites ship in the wheel and run from it, without this repository.

A wheel is built from the work tree (hatchling, as ``pip wheel`` does), unpacked into a
folder of its own, and a lab's test file — the driver suite on the simulator and on the
CAN driver (the shipped profile and DBC from the wheel's data, the virtual bus), both
through a device profile; the optimiser contract on the recommended optimiser — is run
by pytest in another folder with only the unpacked wheel (and the installed
dependencies) on the path.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SUITES = ("hilo_protocol/testing/__init__.py", "hilo_protocol/testing/driver.py",
          "hilo_protocol/testing/optimizer.py")

#: A lab's test file, as docs/can.md §8 and docs/optimizers.md show them.
LAB_TESTS = '''
import sys
from pathlib import Path

import hilo_protocol
from hilo_protocol.drivers import create_driver
from hilo_protocol.optimizer import OptimizerSettings
from hilo_protocol.testing.can_wire import CanWire
from hilo_protocol.testing.driver import DriverConformance, profile_context
from hilo_protocol.testing.optimizer import OptimizerContract


class TestOurSimulator(DriverConformance):
    def make_driver(self):
        return create_driver("sim", profile_context("sim", block_s=0.25))


class TestOurExoOnTheVirtualBus(DriverConformance):
    """docs/can.md §8's example, lock-step with the profile's simulated firmware."""

    streaming = True

    def make_driver(self):
        return create_driver("can", profile_context(
            "exo_h3", limits={"max_torque_nm": 5.0}, block_s=0.25))

    def command_monitor(self, driver):
        return CanWire(driver.context.options)


class TestOurOptimiser(OptimizerContract):
    settings = OptimizerSettings(name="surrogate")


def test_zz_the_suites_came_from_the_wheel_and_the_repositorys_tests_were_not_needed():
    assert Path(hilo_protocol.__file__).is_relative_to(Path("{site}"))
    assert not [m for m in sys.modules if m == "tests" or m.startswith("tests.")]
'''


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A wheel of the work tree."""
    out = tmp_path_factory.mktemp("wheel")
    # the build backend from this environment when it has it (no download), else pip's own
    isolation = ["--no-build-isolation"] if importlib.util.find_spec("hatchling") else []
    cmd = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", *isolation, str(REPO),
           "-w", str(out)]
    # without the kernel compiled ahead of time (hatch_build.py; CI's own install builds
    # it, tests/test_sim_kernel.py checks that one): ten seconds of CPU these tests need not
    env = {**os.environ, "HILO_NO_AOT": "1"}
    built = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert built.returncode == 0, built.stderr[-3000:]
    (path,) = out.glob("hilo_protocol-*.whl")
    return path


def test_the_wheel_ships_the_suites_and_not_the_repositorys_tests(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    assert set(SUITES) <= set(names)
    assert not [n for n in names if n.startswith("tests/")]
    assert "hatch_build.py" not in names
    assert wheel.name.endswith("-py3-none-any.whl")  # HILO_NO_AOT: no compiled module
    assert not [n for n in names if "_kernel_aot" in n]


def test_importing_the_suites_package_does_not_import_pytest() -> None:
    code = "import sys, hilo_protocol.testing; print('pytest' in sys.modules)"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                            text=True, check=True, timeout=60, cwd=REPO)
    assert result.stdout.strip() == "False"


@pytest.mark.slow
def test_a_lab_runs_both_suites_from_the_unpacked_wheel(wheel: Path, tmp_path: Path) -> None:
    site, lab = tmp_path / "site", tmp_path / "lab"
    zipfile.ZipFile(wheel).extractall(site)
    lab.mkdir()
    (lab / "test_our_lab.py").write_text(textwrap.dedent(LAB_TESTS).replace("{site}", str(site)))
    env = {**os.environ, "PYTHONPATH": str(site)}
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          "test_our_lab.py"],
                         cwd=lab, env=env, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    summary = run.stdout.strip().splitlines()[-1]
    assert " passed" in summary and "failed" not in summary and "error" not in summary, summary
    # only the simulator's streaming and wire checks are skipped (it neither streams nor
    # has a wire); the CAN driver's wire is watched by the packaged monitor
    assert "4 skipped" in summary, summary
