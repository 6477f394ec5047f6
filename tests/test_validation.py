"""The validation layer: every number finite, trial and break lengths bounded, paths closed.

In-process (the CLI cases are in test_cli_errors.py): composed with Hydra as the CLI
composes, validated with :func:`hilo_protocol.config.load.validate`.
"""

from __future__ import annotations

import copy
import math
import re
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from hypothesis import given, settings
from hypothesis import strategies as st
from omegaconf import DictConfig, OmegaConf

from hilo_protocol.config.load import (
    MAX_BREAK_S,
    MAX_TRIAL_S,
    check_ranges,
    config_yaml,
    first_kept_sample,
    kept_sample_count,
    load_yaml,
    numeric_leaves,
    plain_app_config,
    register_shipped_groups,
    validate,
)
from hilo_protocol.config.schema import AppConfig, ReferencePathConfig
from hilo_protocol.cost import kept_samples
from hilo_protocol.errors import UserError
from hilo_protocol.reference_path import (
    MAX_CLOSING_GAP_DEG,
    NORMATIVE_FOURIER,
    closing_gap_deg,
    load_path_csv,
    path_from_fourier,
)
from hilo_protocol.resources import conf_dir

#: Shipped configs whose numbers between them cover every group (the CAN profile has
#: many driver options).
SHIPPED = (
    ("+participant=S1",),
    ("+participant=S2", "protocol=quick", "device=exo_h3", "optimizer=pycma_noise"),
    ("+participant=S3", "optimizer=surrogate", "feedback.enabled=true"),
    ("+participant=S4", "optimizer=tpe", "protocol=quick"),
    ("+participant=S5", "optimizer=pycma", "device=exo_h3"),
    ("+participant=S6", "protocol=quick", "path=csv",
     f"path.csv_file={Path(__file__).parent / 'fixtures' / 'normative_cycle.csv'}"),
)


@cache
def composed(overrides: tuple[str, ...]) -> dict[str, Any]:
    """The composed config of ``overrides`` as plain containers."""
    register_shipped_groups()
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose("config", overrides=list(overrides))
    container = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(container, dict)
    return container


def config_from(container: dict[str, Any]) -> DictConfig:
    return OmegaConf.create(container)


def container_leaves(value: Any, key: str = "") -> list[str]:
    """Every number's full key in plain containers, independently of the walk under test."""
    if isinstance(value, dict):
        return [leaf for k, v in value.items()
                for leaf in container_leaves(v, f"{key}.{k}" if key else str(k))]
    if isinstance(value, list):
        return [leaf for i, v in enumerate(value) for leaf in container_leaves(v, f"{key}[{i}]")]
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return [key]
    return []


def key_parts(key: str) -> list[str | int]:
    """``a.b[1].c`` → ``["a", "b", 1, "c"]``."""
    return [int(index) if index else name
            for name, index in re.findall(r"([^.\[\]]+)|\[(\d+)\]", key)]


def set_key(node: Any, key: str, value: object) -> None:
    """Set ``a.b[1].c`` in nested dataclasses, dicts and lists."""
    *path, last = key_parts(key)
    for part in path:
        node = node[part] if isinstance(node, (dict, list)) else getattr(node, str(part))
    if isinstance(node, (dict, list)):
        node[last] = value
    else:
        setattr(node, str(last), value)


@cache
def typed_container(overrides: tuple[str, ...]) -> dict[str, Any]:
    """The composed config merged into the schema: every key, the schema's defaults too."""
    merged = OmegaConf.merge(OmegaConf.structured(AppConfig), composed(overrides))
    container = OmegaConf.to_container(merged, enum_to_str=True)
    assert isinstance(container, dict)
    return container


@cache
def numeric_keys(overrides: tuple[str, ...]) -> tuple[str, ...]:
    """The number keys of a shipped config: those of its files and of the typed schema."""
    return tuple(sorted(container_leaves(typed_container(overrides))))


@cache
def validated(overrides: tuple[str, ...]) -> AppConfig:
    return validate(config_from(composed(overrides)), [])


def test_the_shipped_configs_pass() -> None:
    for overrides in SHIPPED:
        assert isinstance(validated(overrides), AppConfig)


def test_the_config_copy_is_omegaconfs_yaml_and_gives_the_config_back(tmp_path: Path) -> None:
    """config_yaml (the session's config copy, the recording's) writes what OmegaConf's
    to_yaml of the structured config writes, to the character, for every shipped
    config; reading it back validates to the same config."""
    for overrides in SHIPPED:
        app = validated(overrides)
        text = config_yaml(app)
        assert text == OmegaConf.to_yaml(OmegaConf.structured(app))
        copy_file = tmp_path / "copy.yaml"
        copy_file.write_text(text)
        assert validate(load_yaml(copy_file)) == app


def test_the_walk_finds_every_number_of_the_typed_config() -> None:
    for overrides in SHIPPED:
        walked = [k for k, _ in numeric_leaves(validated(overrides))]
        assert sorted(walked) == list(numeric_keys(overrides))
    keys = numeric_keys(SHIPPED[1])
    for key in ("controller.critical_damping", "device.limits.max_torque_nm",
                "optimizer.mean0[1]", "path.fourier.knee.b[4]", "device.limits.hip_angle_deg[0]",
                "device.options.simulated_firmware.faults.delay_s", "protocol.days",
                "protocol.familiarisation.days[0]", "path.max_closing_gap_deg",
                "participant.untrained_stiffness", "feedback.rate_hz"):
        assert key in keys
    assert "feedback.enabled" not in keys and "realtime" not in keys  # booleans


NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])


@settings(max_examples=300, deadline=None)
@given(which=st.integers(0, len(SHIPPED) - 1), pick=st.integers(0, 10_000), bad=NON_FINITE)
def test_no_number_of_the_typed_config_may_be_nan_or_infinite(which: int, pick: int,
                                                              bad: float) -> None:
    keys = numeric_keys(SHIPPED[which])
    key = keys[pick % len(keys)]
    app = copy.deepcopy(validated(SHIPPED[which]))
    set_key(app, key, bad)
    with pytest.raises(UserError) as refused:
        check_ranges(app)
    assert str(refused.value) == (f"invalid config: {key} must be a finite number, "
                                  f"got {bad!r}")


@settings(max_examples=15, deadline=None)
@given(which=st.integers(0, len(SHIPPED) - 1), pick=st.integers(0, 10_000), bad=NON_FINITE)
def test_a_composed_config_with_a_non_finite_number_is_refused(which: int, pick: int,
                                                               bad: float) -> None:
    # as the CLI gets it: an int key refuses in the schema merge, a float key in the walk
    keys = numeric_keys(SHIPPED[which])
    key = keys[pick % len(keys)]
    changed = copy.deepcopy(typed_container(SHIPPED[which]))
    set_key(changed, key, bad)
    with pytest.raises(UserError) as refused:
        validate(config_from(changed), [])
    message = str(refused.value)
    assert "\n" not in message and key in message, message


def test_a_non_finite_number_is_named_before_any_range() -> None:
    changed = copy.deepcopy(composed(SHIPPED[0]))
    set_key(changed, "controller.critical_damping", math.inf)
    with pytest.raises(UserError, match=r"^invalid config: controller\.critical_damping must "
                                        r"be a finite number, got inf$"):
        validate(config_from(changed), [])


# -- trial and break lengths -------------------------------------------------------------


def driver_kept_count(trial_s: float, discard_s: float, rate_hz: float) -> int:
    """What the drivers and the engine keep: round(T·f) samples at i/f, then discard."""
    n = max(round(trial_s * rate_hz), 0)
    return int(np.count_nonzero(kept_samples(np.arange(n) / rate_hz, discard_s)))


@settings(max_examples=300, deadline=None)
@given(trial_s=st.floats(0.001, 3.0), share=st.floats(0.0, 0.999),
       rate_hz=st.sampled_from([10.0, 50.0, 100.0, 200.0, 333.0, 1000.0, 2000.0]))
def test_kept_sample_count_is_what_the_trial_keeps(trial_s: float, share: float,
                                                   rate_hz: float) -> None:
    discard_s = trial_s * share
    assert kept_sample_count(trial_s, discard_s, rate_hz) == driver_kept_count(
        trial_s, discard_s, rate_hz)


@settings(max_examples=200, deadline=None)
@given(discard_s=st.floats(0.0, 100.0),
       rate_hz=st.sampled_from([10.0, 50.0, 100.0, 200.0, 333.0, 1000.0, 2000.0]))
def test_the_shortest_trial_named_keeps_two_samples_and_no_shorter_does(
        discard_s: float, rate_hz: float) -> None:
    shortest = (first_kept_sample(discard_s, rate_hz) + 2) / rate_hz
    assert driver_kept_count(shortest, discard_s, rate_hz) == 2
    assert driver_kept_count(shortest - 1 / rate_hz, discard_s, rate_hz) < 2


@pytest.mark.parametrize(("trial_s", "discard_s"), [(15.0, 15.0 - 1e-3), (1.0, 0.5), (60, 15)])
def test_kept_sample_count_at_whole_seconds(trial_s: float, discard_s: float) -> None:
    assert kept_sample_count(trial_s, discard_s, 100.0) == driver_kept_count(
        trial_s, discard_s, 100.0)


@settings(max_examples=200, deadline=None)
@given(trial_s=st.floats(0.001, 0.2), discard_s=st.floats(0.0, 0.1),
       rate_hz=st.sampled_from([50.0, 100.0, 1000.0]))
def test_a_trial_is_accepted_exactly_when_it_keeps_two_samples(trial_s: float,
                                                               discard_s: float,
                                                               rate_hz: float) -> None:
    app = copy.deepcopy(validated(SHIPPED[0]))
    app.protocol.optimisation.trial_s, app.protocol.optimisation.discard_s = trial_s, discard_s
    app.device.rate_hz = rate_hz
    if discard_s < trial_s and driver_kept_count(trial_s, discard_s, rate_hz) >= 2:
        check_ranges(app)
    else:
        with pytest.raises(UserError, match=r"protocol\.optimisation\.(trial_s|discard_s)"):
            check_ranges(app)


@pytest.mark.parametrize(("key", "value", "needle"), [
    ("protocol.optimisation.trial_s", 1e12, "≤ 3600 s"),
    ("protocol.optimisation.discard_s", 15.0, "in [0, trial_s=0.004) s"),
    ("protocol.validation.trial_s", MAX_TRIAL_S + 1, "≤ 3600 s"),
    ("protocol.final.trial_s", 15.01, "≥ 15.02 s"),
    ("protocol.familiarisation.duration_s", 0.0, "protocol.familiarisation.days=[]"),
    ("protocol.familiarisation.duration_s", 7200.0, "≤ 3600 s"),
    ("protocol.optimisation.break_s", MAX_BREAK_S * 2, "86400 s"),
    ("protocol.validation.break_between_rounds_s", -1.0, "between 0"),
    ("protocol.familiarisation.break_after_s", 1e9, "86400 s"),
])
def test_lengths_out_of_bounds_are_refused(key: str, value: float, needle: str) -> None:
    app = copy.deepcopy(validated(SHIPPED[0]))
    app.protocol.optimisation.trial_s = 0.004 if "discard" in key else 60.0
    set_key(app, key, value)
    with pytest.raises(UserError) as refused:
        check_ranges(app)
    assert key in str(refused.value) and needle in str(refused.value), refused.value


def test_a_trial_under_two_samples_is_refused() -> None:
    app = copy.deepcopy(validated(SHIPPED[0]))
    app.protocol.optimisation.trial_s, app.protocol.optimisation.discard_s = 0.004, 0.0
    with pytest.raises(UserError, match=r"^invalid config: protocol\.optimisation\.trial_s "
                                        r"must be ≥ 0\.02 s: the cost needs at least 2 samples "
                                        r"at device\.rate_hz=100, got 0\.004$"):
        check_ranges(app)


@pytest.mark.parametrize(("key", "value"), [
    ("protocol.optimisation.trial_s", MAX_TRIAL_S),
    ("protocol.optimisation.break_s", MAX_BREAK_S),
    ("protocol.optimisation.break_s", 0.0),
    ("protocol.final.trial_s", 15.02),
])
def test_lengths_at_the_bounds_pass(key: str, value: float) -> None:
    app = copy.deepcopy(validated(SHIPPED[0]))
    set_key(app, key, value)
    check_ranges(app)


def test_an_unused_familiarisation_length_is_not_checked() -> None:
    app = copy.deepcopy(validated(SHIPPED[0]))
    app.protocol.familiarisation.days, app.protocol.familiarisation.duration_s = [], 0.0
    check_ranges(app)


# -- a reference path CSV must close -----------------------------------------------------


def write_csv(file: Path, hip: np.ndarray, knee: np.ndarray) -> Path:
    rows = "".join(f"{h:.4f},{k:.4f}\n" for h, k in zip(hip, knee, strict=True))
    file.write_text("hip,knee\n" + rows)
    return file


def normative_rows(n: int) -> np.ndarray:
    return np.degrees(path_from_fourier(NORMATIVE_FOURIER, n).points)


def test_the_schema_default_is_the_loaders() -> None:
    assert ReferencePathConfig().max_closing_gap_deg == MAX_CLOSING_GAP_DEG == 10.0


def test_an_open_path_is_refused_naming_the_file_and_the_gap(tmp_path: Path) -> None:
    hip = np.linspace(0.0, 40.0, 50)  # 40° from the first row at the last
    knee = np.linspace(0.0, 60.0, 50)
    file = write_csv(tmp_path / "open.csv", hip, knee)
    with pytest.raises(UserError) as refused:
        load_path_csv(file, 200)
    message = str(refused.value)
    assert "\n" not in message
    assert str(file) in message
    assert "40.0° (hip) and 60.0° (knee)" in message
    assert "path.max_closing_gap_deg=10°" in message
    assert load_path_csv(file, 200, max_closing_gap_deg=60.0).size == 200  # if allowed


@pytest.mark.parametrize("rows", [20, 50, 51, 100])
def test_the_normative_path_closes_at_any_sampling(tmp_path: Path, rows: int) -> None:
    d = normative_rows(rows)
    assert max(closing_gap_deg(d[:, 0], d[:, 1])) < 1.1  # measured: ≤ 1.01° knee
    load_path_csv(write_csv(tmp_path / "n.csv", d[:, 0], d[:, 1]), 1000)


def test_a_cycle_from_heel_strike_to_heel_strike_closes(tmp_path: Path) -> None:
    # 0 … 100 % with both heel strikes: the repeated row is dropped, nothing to bridge
    d = normative_rows(100)
    d = np.vstack([d, d[:1]])
    assert closing_gap_deg(d[:, 0], d[:, 1]) == (pytest.approx(0.03, abs=0.01),
                                                 pytest.approx(0.71, abs=0.01))
    load_path_csv(write_csv(tmp_path / "c.csv", d[:, 0], d[:, 1]), 1000)


def test_a_recorded_cycle_with_stride_variability_closes(tmp_path: Path) -> None:
    # the next heel strike 3° away on each joint: about the largest gap of 286 simulated
    # strides (S1–S6, 60 s each; 3.04° at most)
    d = normative_rows(101)
    d[-1] = d[0] + 3.0
    load_path_csv(write_csv(tmp_path / "r.csv", d[:, 0], d[:, 1]), 1000)


def test_a_negative_gap_limit_is_refused() -> None:
    app = copy.deepcopy(validated(SHIPPED[0]))
    app.path.max_closing_gap_deg = -1.0
    with pytest.raises(UserError, match=r"path\.max_closing_gap_deg must be ≥ 0"):
        check_ranges(app)


def omegaconf_app(cfg: DictConfig) -> AppConfig:
    """The conversion validate() falls back on: OmegaConf's merge into the schema."""
    app = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(AppConfig), cfg))
    assert isinstance(app, AppConfig)
    return app


def test_the_plain_conversion_gives_omegaconfs_config_for_every_shipped_one() -> None:
    for overrides in SHIPPED:
        cfg = config_from(composed(overrides))
        plain = plain_app_config(cfg)
        assert plain is not None, overrides  # the fast way is the one these take
        assert plain == omegaconf_app(cfg)


@settings(max_examples=150, deadline=None)
@given(which=st.integers(0, len(SHIPPED) - 1), pick=st.integers(0, 10_000),
       value=st.one_of(st.integers(-5, 500), st.floats(-5, 500), st.booleans(), st.none(),
                       st.sampled_from(["3", "2.5", "true", "baseline", "???", "x"]),
                       st.lists(st.integers(0, 9), max_size=3)))
def test_the_plain_conversion_is_omegaconfs_or_leaves_the_value_to_it(
        which: int, pick: int, value: object) -> None:
    """Any value at any key: the plain conversion gives what OmegaConf gives, or nothing
    (then validate() asks OmegaConf, which coerces it or says what is wrong)."""
    container = copy.deepcopy(composed(SHIPPED[which]))
    keys = [*container_leaves(container), "participant.id", "protocol.sequence[0]",
            "optimizer.name", "day", "unknown_key"]
    key = keys[pick % len(keys)]
    if key == "unknown_key":
        container[key] = value
    else:
        set_key(container, key, value)
    cfg = config_from(container)
    plain = plain_app_config(cfg)
    try:
        expected = omegaconf_app(cfg)
    except Exception:
        assert plain is None
        return
    assert plain is None or plain == expected


def test_the_plain_config_is_the_config_copy_read_back() -> None:
    """The recorder's /config message takes plain_config(app) instead of parsing the
    config copy's YAML again: the same object."""
    from hilo_protocol.config.load import config_yaml, plain_config
    from hilo_protocol.recording.writer import _yaml_to_object

    for overrides in SHIPPED:
        app = validated(overrides)
        assert plain_config(app) == _yaml_to_object(config_yaml(app)), overrides
