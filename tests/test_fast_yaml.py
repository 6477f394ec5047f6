"""OmegaConf's YAML through libyaml gives what its own loader gives; Hydra composes once."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from hilo_protocol.config import fast_yaml
from hilo_protocol.config.load import register_shipped_groups
from hilo_protocol.resources import conf_dir, devices_dir, protocols_dir

pytestmark = pytest.mark.skipif(not yaml.__with_libyaml__, reason="PyYAML without libyaml")


@pytest.fixture(scope="module")
def loaders() -> tuple[type, type]:
    assert fast_yaml.use_libyaml()
    from omegaconf import _utils

    fast = _utils.get_yaml_loader()
    python = fast_yaml.python_loader()
    assert issubclass(fast, yaml.CSafeLoader) and not issubclass(python, yaml.CSafeLoader)
    return fast, python


def both(text: str, loaders: tuple[type, type]) -> tuple[object, object]:
    return tuple(yaml.load(text, Loader=loader) for loader in loaders)  # type: ignore[return-value]


def shipped_files() -> list[Path]:
    return sorted([*conf_dir().rglob("*.yaml"), *protocols_dir().glob("*.yaml"),
                   *devices_dir().glob("*.yaml")])


def test_every_shipped_file_reads_the_same(loaders: tuple[type, type]) -> None:
    files = shipped_files()
    assert len(files) > 20
    for file in files:
        fast, python = both(file.read_text(), loaders)
        assert fast == python, file


SCALARS = ["1", "-3", "1_000", "0x1f", "0o17", "017", "1.5", "1e3", "1.0e-3", "-.5", ".inf",
           "-.Inf", ".nan", "1:30", "true", "True", "yes", "no", "on", "off", "y", "n",
           "null", "~", "", "2026-12-25", "2026-12-25 07:00:00", "'quoted'", '"a\\tb"',
           "${oc.env:HILO_DATA_DIR,data}", "${..k0}", "[1, 2.5, x]", "{a: 1}", "S3",
           "+participant=S3", "1°", "über"]


@given(st.sampled_from(SCALARS), st.sampled_from(SCALARS))
def test_every_kind_of_scalar_reads_the_same(a: str, b: str) -> None:
    text = f"key: {a}\nlist:\n  - {b}\n  - {a}\nnested:\n  inner: {b}\n"
    fast_yaml.use_libyaml()
    from omegaconf import _utils

    loaders = (_utils.get_yaml_loader(), fast_yaml.python_loader())
    results = []
    for loader in loaders:
        try:
            results.append(("ok", yaml.load(text, Loader=loader)))
        except yaml.YAMLError as exc:
            results.append(("error", type(exc).__name__))
    assert results[0] == results[1]


@given(st.floats(allow_nan=False), st.integers())
def test_numbers_read_the_same(x: float, n: int) -> None:
    fast_yaml.use_libyaml()
    from omegaconf import _utils

    text = f"x: {x!r}\nn: {n}\ns: {x:e}\n"
    assert yaml.load(text, Loader=_utils.get_yaml_loader()) == yaml.load(
        text, Loader=fast_yaml.python_loader())


def test_a_duplicate_key_is_refused_as_omegaconf_refuses_it(loaders: tuple[type, type]
                                                            ) -> None:
    text = "a: 1\nb:\n  c: 2\n  c: 3\n"
    messages = []
    for loader in loaders:
        with pytest.raises(yaml.constructor.ConstructorError) as caught:
            yaml.load(text, Loader=loader)
        messages.append(caught.value.problem)
    assert messages == ["found duplicate key c"] * 2


def test_a_duplicate_key_in_a_labs_file_is_one_line_from_the_cli(tmp_path: Path) -> None:
    lab = tmp_path / "lab" / "protocol"
    lab.mkdir(parents=True)
    (lab / "twice.yaml").write_text("name: twice\nname: again\n")
    proc = subprocess.run([sys.executable, "-m", "hilo_protocol.cli", "--config-dir",
                           str(tmp_path / "lab"), "+participant=S1", "protocol=twice"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "twice.yaml" in lines[0] and "duplicate key name" in lines[0]
    assert "Traceback" not in proc.stderr and not (tmp_path / "data").exists()


@pytest.mark.parametrize(("argv", "may"), [
    (["+participant=S1", "day=2"], False),
    (["+participant=S1", "--multirun", "day=1,2"], False),
    (["+participant=S1", "hydra.mode=MULTIRUN"], True),
    (["+participant=S1", "hydra/launcher=joblib", "--multirun"], True),
    (["+participant=S1", "++hydra.run.dir=x"], True),
    (["--config-dir", "lab", "+participant=S1"], True),
    (["--config-dir=lab", "+participant=S1"], True),
    (["-cn", "other", "+participant=S1"], True),
])
def test_hydra_reads_the_mode_wherever_the_command_line_may_set_it(argv: list[str],
                                                                   may: bool) -> None:
    assert fast_yaml.may_set_hydra_mode(argv) is may


def test_the_shipped_config_sets_no_hydra_mode() -> None:
    """What skip_mode_probe answers without composing: the composition's own answer."""
    from hydra import compose, initialize_config_dir

    register_shipped_groups()
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose("config", overrides=["+participant=S1", "day=2"],
                      return_hydra_config=True)
    assert cfg.hydra.mode is None


def test_the_probe_is_skipped_only_for_the_call_that_cannot_set_the_mode() -> None:
    """A second run in the same process with ``hydra.mode=...`` is probed as Hydra does."""
    from hydra._internal.hydra import Hydra
    from omegaconf import OmegaConf

    class Composing:  # stands for Hydra: what its compose_config gives
        calls = 0

        def compose_config(self, **_kwargs: object) -> object:
            Composing.calls += 1
            return OmegaConf.create({"hydra": {"mode": "MULTIRUN"}})

    try:
        assert fast_yaml.skip_mode_probe(["+participant=S1", "day=1"])
        assert Hydra.get_mode(Composing(), "config", []) is None  # type: ignore[arg-type]
        assert Composing.calls == 0
        assert not fast_yaml.skip_mode_probe(["+participant=S1", "hydra.mode=MULTIRUN"])
        mode = Hydra.get_mode(Composing(), "config", ["hydra.mode=MULTIRUN"])  # type: ignore[arg-type]
        assert mode == "MULTIRUN" and Composing.calls == 1
    finally:
        fast_yaml.skip_mode_probe(["hydra"])  # this worker probes as Hydra does again
