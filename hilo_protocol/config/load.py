"""Validate a composed config once, and register the shipped protocols and devices.

:func:`validate` turns Hydra's composed ``DictConfig`` into a plain :class:`AppConfig`,
raising :class:`UserError` with the full key and what was expected for a wrong type, an
unknown key, a missing value, a number that is not finite or is out of its range.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import types
import typing
from enum import Enum
from pathlib import Path
from typing import Any

import yaml
from hydra.core.config_store import ConfigNode, ConfigStore
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import MissingMandatoryValue, OmegaConfBaseException

from hilo_protocol.config.schema import AppConfig, Condition, Phase
from hilo_protocol.cost import kept_samples
from hilo_protocol.errors import UserError
from hilo_protocol.optimizer.base import (
    BUILTIN_OPTIMIZERS,
    available_optimizers,
    optimizer_class,
)
from hilo_protocol.resources import devices_dir, protocols_dir

_GROUP_DIRS = {"protocol": protocols_dir, "device": devices_dir}

#: The longest trial (and familiarisation walk) a protocol may ask for: one hour. A trial's
#: samples are held in memory until it is scored (≈ 150 MB more for an hour at 100 Hz).
MAX_TRIAL_S = 3600.0
#: The longest break a protocol may ask for: a day.
MAX_BREAK_S = 86400.0
#: Eq. 1's effort term averages over N − 1 samples: a trial must keep at least 2.
MIN_KEPT_SAMPLES = 2


def register_shipped_groups() -> None:
    """Put ``protocols/*.yaml`` and ``devices/*.yaml`` in Hydra's ConfigStore.

    They become the ``protocol`` and ``device`` groups, so ``protocol=NAME`` and
    ``device=NAME`` select them, beside any a lab adds with ``--config-dir``.
    """
    for group, folder in _GROUP_DIRS.items():
        for file in sorted(folder().glob("*.yaml")):
            store_group_file(group, file.stem, file)


class _FileConfigNode(ConfigNode):
    """A ConfigStore entry whose ``DictConfig`` is built from its file on first use.

    ``ConfigStore.store`` builds every option's ``DictConfig`` at once (~15 ms each); a
    run composes one option of a group. Hydra reaches an entry only through
    ``ConfigStore.load``, which copies it and reads ``node``: built here then, once (the
    copies share the built node, which ``load`` deep-copies as for any entry).
    """

    def __init__(self, name: str, group: str, file: Path) -> None:
        self._built: list[Any] = []  # shared by copy.copy: built once for all copies
        self._source = (group, file)
        super().__init__(name=name, node=None, group=group, package=None,  # type: ignore[arg-type]
                         provider="hilo_protocol")

    @property  # type: ignore[override]
    def node(self) -> Any:
        """The option's config, as ``ConfigStore.store`` would have built it."""
        own = self.__dict__.get("_own_node")
        if own is not None:
            return own
        if not self._built:
            self._built.append(OmegaConf.structured(group_node(*self._source)))
        return self._built[0]

    @node.setter
    def node(self, value: Any) -> None:
        self.__dict__["_own_node"] = value  # the copy ConfigStore.load hands out


def store_group_file(group: str, name: str, file: Path) -> None:
    """Put ``file`` in Hydra's ConfigStore as option ``name`` of ``group``, built when a
    run composes it (what ``ConfigStore.store(group, name, node)`` does, on demand)."""
    store = ConfigStore.instance()
    if not hasattr(store, "repo") or not hasattr(store, "load"):  # not the Hydra we know
        store.store(group=group, name=name, node=group_node(group, file))
        return
    cur = store.repo
    for part in group.split("/"):
        cur = cur.setdefault(part, {})
    cur[f"{name}.yaml"] = _FileConfigNode(f"{name}.yaml", group, file)


def group_node(group: str, file: Path) -> dict[str, Any]:
    """A group's file as the ConfigStore is given it: a study file without its
    ``defaults:`` and ``overrides:`` (the run's composition, applied by :mod:`.study`).

    Plain data (:func:`read_yaml`): the ConfigStore makes the one ``DictConfig`` of it.
    """
    from hilo_protocol.config.study import STUDY_KEYS

    node = read_yaml(file)
    if group == "protocol":
        for key in STUDY_KEYS:
            node.pop(key, None)
    return node


def read_yaml(file: Path) -> dict[str, Any]:
    """Parse one YAML file as OmegaConf does (its loader: duplicate keys refused, its
    number and boolean rules) into plain data, or raise a :class:`UserError` naming it.

    What :func:`load_yaml` checks, without building a ``DictConfig`` (a tenth of the
    time): for the preflight, which only checks that every file parses, and for the
    ConfigStore, which builds its own.
    """
    from omegaconf._utils import get_yaml_loader

    try:
        # absolute, as OmegaConf.load opens it: the same name in the error's marks
        with open(os.path.abspath(file), encoding="utf-8") as stream:
            data = yaml.load(stream, Loader=get_yaml_loader())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        reason = " ".join(str(exc).split())
        raise UserError(f"malformed YAML in {file}: {reason}") from None
    except OSError as exc:
        raise UserError(f"{file}: cannot be read ({exc.strerror or exc})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise UserError(f"{file}: expected a mapping of keys to values")
    return data


def load_yaml(file: Path) -> DictConfig:
    """Load one YAML file (what ``OmegaConf.load`` does: :func:`read_yaml`, then one
    ``DictConfig``), or raise a :class:`UserError` naming it."""
    data = read_yaml(file)
    try:
        return OmegaConf.create(data)
    except OmegaConfBaseException as exc:
        reason = " ".join(str(exc).split())
        raise UserError(f"malformed YAML in {file}: {reason}") from None


def config_yaml(app: Any) -> str:
    """The YAML of a validated config (the session's config copy, the recording's), as
    ``OmegaConf.to_yaml(OmegaConf.structured(app))`` writes it, without building
    OmegaConf's tree: the same text (``tests/test_validation.py``), a tenth of the time.

    Enums are written by name, tuples as lists; :func:`load_yaml` then :func:`validate`
    give ``app`` back.
    """
    from omegaconf._utils import get_omega_conf_dumper

    return yaml.dump(_plain(app), default_flow_style=False, allow_unicode=True,
                     sort_keys=False, Dumper=get_omega_conf_dumper())


def plain_config(app: AppConfig) -> dict[str, Any]:
    """The validated config as plain JSON-able containers: what :func:`config_yaml`
    writes, as ``OmegaConf.to_container`` would read it back (enums by name)."""
    plain = _plain(app)
    assert isinstance(plain, dict)
    return plain


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Enum):
        return value.name
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    return value


def _one_line(exc: Exception) -> str:
    text = getattr(exc, "msg", None) or str(exc)
    first = text.strip().splitlines()[0] if text.strip() else type(exc).__name__
    key = getattr(exc, "full_key", None)
    return f"{key}: {first}" if key and key not in first else first


def validate(cfg: DictConfig, available_participants: list[str] | None = None) -> AppConfig:
    """Merge ``cfg`` into the schema, convert it to plain objects and check ranges."""
    if "participant" not in cfg or cfg.get("participant") is None:
        ids = ", ".join(available_participants or []) or "none found"
        raise UserError(f"no participant given: add +participant=ID (available: {ids})")
    from hilo_protocol.config.study import without_study_keys

    cfg = without_study_keys(cfg)
    plain = plain_app_config(cfg)
    if plain is not None:
        check_ranges(plain)
        return plain
    try:  # OmegaConf's own conversion: its coercions, and its messages for what is wrong
        merged = OmegaConf.merge(OmegaConf.structured(AppConfig), cfg)
        app = OmegaConf.to_object(merged)
    except MissingMandatoryValue as exc:
        raise UserError(f"missing value for {exc.full_key}: set it in its YAML file or as "
                        f"{exc.full_key}=VALUE") from None
    except OmegaConfBaseException as exc:
        raise UserError(f"invalid config: {_one_line(exc)}") from None
    assert isinstance(app, AppConfig)
    check_ranges(app)
    return app


class _NotPlain(Exception):
    """A value the plain conversion leaves to OmegaConf (a coercion or an error)."""


def plain_app_config(cfg: DictConfig) -> AppConfig | None:
    """``cfg`` as an :class:`AppConfig` without building OmegaConf's structured tree, or
    None if any value needs more than that (then :func:`validate` merges into the schema).

    ``OmegaConf.merge(OmegaConf.structured(AppConfig), cfg)`` then ``to_object`` is
    ~0.1 s of every start-up; this, ~7 ms. Here every value must already have its field's type (an
    int for a float is widened, an enum is given by name) and every key must be in the
    schema; anything else — a string for a number, an unknown key, a missing value —
    returns None, so what OmegaConf coerces or refuses, and how it says so, is unchanged.
    ``tests/test_validation.py`` checks both ways give the same config.
    """
    try:
        plain = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
        return _build(AppConfig, plain)
    except (_NotPlain, OmegaConfBaseException):
        return None


@functools.cache
def _field_types(cls: type) -> tuple[dict[str, Any], frozenset[str]]:
    """A schema dataclass's field types and the fields without a default."""
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)
    required = frozenset(f.name for f in fields if f.default is dataclasses.MISSING
                         and f.default_factory is dataclasses.MISSING)
    return {f.name: hints[f.name] for f in fields}, required


def _build(cls: type, value: Any) -> Any:
    if not isinstance(value, dict):
        raise _NotPlain(cls)
    hints, required = _field_types(cls)
    if any(key not in hints for key in value) or any(key not in value for key in required):
        raise _NotPlain(cls)
    made = {}
    for key, item in value.items():
        if item == "???":  # MISSING, as the schema's defaults say it
            raise _NotPlain(key)
        made[key] = _plain_value(hints[key], item)
    return cls(**made)


def _plain_value(kind: Any, value: Any) -> Any:
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin is types.UnionType or origin is typing.Union:
        if value is None and type(None) in args:
            return None
        for arm in (a for a in args if a is not type(None)):
            try:
                return _plain_value(arm, value)
            except _NotPlain:
                continue
        raise _NotPlain(kind)
    if kind is Any:
        return value
    if origin is list:
        if not isinstance(value, list):
            raise _NotPlain(kind)
        return [_plain_value(args[0], item) for item in value]
    if origin is dict:
        if not isinstance(value, dict) or args[1] is not Any:
            raise _NotPlain(kind)
        return value
    if dataclasses.is_dataclass(kind):
        return _build(kind, value)  # type: ignore[arg-type]
    if isinstance(kind, type) and issubclass(kind, Enum):
        if isinstance(value, str) and value in kind.__members__:
            return kind[value]
        raise _NotPlain(kind)
    if kind is bool:
        if type(value) is not bool:
            raise _NotPlain(kind)
        return value
    if kind is int:
        if type(value) is not int:
            raise _NotPlain(kind)
        return value
    if kind is float:
        if type(value) not in (int, float):
            raise _NotPlain(kind)
        return float(value)
    if kind is str:
        if type(value) is not str:
            raise _NotPlain(kind)
        return value
    raise _NotPlain(kind)


def _require(ok: bool, key: str, expected: str, value: object) -> None:
    if not ok:
        raise UserError(f"invalid config: {key} must be {expected}, got {value!r}")


def _finite(x: float) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def numeric_leaves(value: Any, key: str = "") -> list[tuple[str, float]]:
    """Every number in a config object, by its full key (``optimizer.mean0[1]``).

    Walks dataclass fields, dict values (``device.options``) and list items; booleans
    are not numbers here.
    """
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        children: list[tuple[str, Any]] = [
            (f"{key}.{f.name}" if key else f.name, getattr(value, f.name))
            for f in dataclasses.fields(value)]
    elif isinstance(value, dict):
        children = [(f"{key}.{k}" if key else str(k), v) for k, v in value.items()]
    elif isinstance(value, (list, tuple)):
        children = [(f"{key}[{i}]", v) for i, v in enumerate(value)]
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        return [(key, value)]
    else:
        return []
    return [leaf for child_key, child in children for leaf in numeric_leaves(child, child_key)]


def check_finite(app: AppConfig) -> None:
    """Refuse nan and ±inf anywhere in the config (the journal stores JSON, which has none)."""
    for key, value in numeric_leaves(app):
        # an int is always finite (and may be too large for a float)
        _require(isinstance(value, int) or math.isfinite(value), key, "a finite number",
                 value)


def first_kept_sample(discard_s: float, rate_hz: float) -> int:
    """Index of the first sample at ``i / rate_hz`` that is scored after ``discard_s``."""
    first = max(math.ceil(discard_s * rate_hz) - 1, 0)  # the float product is off by ≤ 1
    while not kept_samples([first / rate_hz], discard_s)[0]:
        first += 1
    return first


def kept_sample_count(trial_s: float, discard_s: float, rate_hz: float) -> int:
    """How many samples of a ``trial_s`` trial at ``rate_hz`` are scored after ``discard_s``.

    As the drivers sample: ``round(trial_s · rate_hz)`` samples at ``i / rate_hz``, kept
    from ``discard_s`` on (:func:`hilo_protocol.cost.kept_samples`).
    """
    return max(round(trial_s * rate_hz) - first_kept_sample(discard_s, rate_hz), 0)


def _check_trial_length(key: str, trial_s: float, discard_s: float, rate_hz: float,
                        hint: str = "") -> None:
    """``protocol.<key>`` is a trial of ``trial_s`` whose first ``discard_s`` are not scored."""
    _require(0 < trial_s <= MAX_TRIAL_S, f"protocol.{key}",
             f"> 0 s and ≤ {MAX_TRIAL_S:g} s (one hour{hint})", trial_s)
    _require(0 <= discard_s < trial_s, f"protocol.{key.replace('trial_s', 'discard_s')}",
             f"in [0, trial_s={trial_s:g}) s", discard_s)
    shortest = (first_kept_sample(discard_s, rate_hz) + MIN_KEPT_SAMPLES) / rate_hz
    after = f" after discarding {discard_s:g} s" if discard_s else ""
    _require(kept_sample_count(trial_s, discard_s, rate_hz) >= MIN_KEPT_SAMPLES,
             f"protocol.{key}", f"≥ {shortest:g} s: the cost needs at least "
             f"{MIN_KEPT_SAMPLES} samples at device.rate_hz={rate_hz:g}{after}", trial_s)


def check_ranges(app: AppConfig) -> None:
    """Check every number is finite and in its range, and the parts agree with each other."""
    check_finite(app)
    p, c, k, pr, d = (app.participant, app.controller, app.cost, app.protocol, app.device)
    _require(bool(p.id.strip()), "participant.id", "a non-empty id", p.id)
    _require(_finite(p.untrained_stiffness) and p.untrained_stiffness >= 0,
             "participant.untrained_stiffness", "a number ≥ 0 Nm/rad", p.untrained_stiffness)
    _check_path(app)
    from hilo_protocol.sim import MODELS

    _require(p.model in MODELS, "participant.model", " or ".join(repr(m) for m in MODELS),
             p.model)
    _require(c.dead_band_deg >= 0 and _finite(c.dead_band_deg), "controller.dead_band_deg",
             "a number ≥ 0", c.dead_band_deg)
    _require(c.critical_damping >= 0, "controller.critical_damping", "≥ 0", c.critical_damping)
    _require(c.torque_limit_nm > 0, "controller.torque_limit_nm", "> 0", c.torque_limit_nm)
    _require(_finite(c.error_rate_cutoff_hz) and 0 <= c.error_rate_cutoff_hz <= d.rate_hz / 2,
             "controller.error_rate_cutoff_hz",
             f"between 0 (no filter) and half the device rate ({d.rate_hz / 2:g} Hz)",
             c.error_rate_cutoff_hz)
    _require(0 <= c.baseline_stiffness <= d.limits.max_stiffness, "controller.baseline_stiffness",
             f"within [0, device.limits.max_stiffness={d.limits.max_stiffness}]",
             c.baseline_stiffness)
    for name in ("w_effort", "w_tracking", "w_stiffness"):
        v = getattr(k, name)
        _require(_finite(v) and v >= 0, f"cost.{name}", "a number ≥ 0", v)
    for name in ("j_effort_nm", "j_tracking_deg", "j_stiffness_nm_per_rad"):
        v = getattr(k, name)
        _require(_finite(v) and v > 0, f"cost.{name}", "a number > 0", v)
    _require(k.normalisation in ("as_printed", "squared"), "cost.normalisation",
             "'as_printed' or 'squared'", k.normalisation)
    _check_optimizer(app)
    _require(d.rate_hz > 0 and _finite(d.rate_hz), "device.rate_hz", "> 0", d.rate_hz)
    _check_protocol(app)
    _require(d.limits.max_stiffness > 0, "device.limits.max_stiffness", "> 0",
             d.limits.max_stiffness)
    _require(d.limits.max_torque_nm > 0, "device.limits.max_torque_nm", "> 0",
             d.limits.max_torque_nm)
    if isinstance(app.day, str) and app.day.strip().isdecimal():
        app.day = int(app.day)  # day: "2" in a YAML file means day 2, as it always did
    _require(app.day == "all" or (isinstance(app.day, int) and 1 <= app.day <= pr.days), "day",
             f"between 1 and protocol.days={pr.days}, or 'all'", app.day)
    _require(app.mode in ("run", "plan"), "mode", "'run' or 'plan'", app.mode)
    _require(app.console in ("auto", "rich", "plain"), "console", "'auto', 'rich' or 'plain'",
             app.console)
    _check_feedback(app)
    _require(_finite(app.lsl.wait_s) and 0 <= app.lsl.wait_s <= MAX_BREAK_S, "lsl.wait_s",
             f"between 0 (do not wait for a recorder) and {MAX_BREAK_S:g} s", app.lsl.wait_s)
    _require(p.untrained_stiffness <= d.limits.max_stiffness, "participant.untrained_stiffness",
             f"≤ device.limits.max_stiffness={d.limits.max_stiffness}", p.untrained_stiffness)


def _check_path(app: AppConfig) -> None:
    pa = app.path
    _require(pa.max_closing_gap_deg >= 0, "path.max_closing_gap_deg", "≥ 0°",
             pa.max_closing_gap_deg)
    for joint in ("hip", "knee"):
        least = getattr(pa.min_range_of_motion_deg, joint)
        _require(least >= 0, f"path.min_range_of_motion_deg.{joint}", "≥ 0° (0: no check)",
                 least)
    _require(pa.max_abs_angle_deg > 0, "path.max_abs_angle_deg", "> 0°", pa.max_abs_angle_deg)


def _check_feedback(app: AppConfig) -> None:
    f = app.feedback
    _require(bool(f.host.strip()), "feedback.host", "an address such as 127.0.0.1 or 0.0.0.0",
             f.host)
    _require(0 <= f.port <= 65535, "feedback.port", "between 0 (any free port) and 65535",
             f.port)
    _require(_finite(f.rate_hz) and 1 <= f.rate_hz <= 120, "feedback.rate_hz",
             "between 1 and 120 updates a second", f.rate_hz)


def _check_optimizer(app: AppConfig) -> None:
    o, limit = app.optimizer, app.device.limits.max_stiffness
    names = available_optimizers()
    _require(o.name in names, "optimizer.name", f"one of {', '.join(names)}", o.name)
    if o.name not in BUILTIN_OPTIMIZERS:  # a package's entry point: loadable, an Optimizer
        try:
            optimizer_class(o.name)
        except ValueError as exc:
            raise UserError(f"invalid config: optimizer.name: {exc}") from None
    _require(o.preset in ("paper", "pycma"), "optimizer.preset", "paper or pycma", o.preset)
    for name in ("reevaluations", "startup_trials", "surrogate_after"):
        _require(getattr(o, name) >= 0, f"optimizer.{name}", "an integer ≥ 0", getattr(o, name))
    if o.name == "cmaes_noise":
        _require(1 <= o.reevaluations <= o.popsize - 4, "optimizer.reevaluations",
                 f"between 1 and popsize − 4 = {o.popsize - 4} (CMA-ES keeps ≥ 4 new samples)",
                 o.reevaluations)
    _require(o.popsize >= 2, "optimizer.popsize", "≥ 2 (λ, candidates per generation)",
             o.popsize)
    # The tutorial's rates with μ = ⌊λ/2⌋ = 1 give c1 > c_c, which CMA-ES cannot use.
    _require(o.popsize >= 4 or o.preset != "paper", "optimizer.popsize",
             "≥ 4 with preset 'paper' (the tutorial's learning rates need μ = ⌊λ/2⌋ ≥ 2)",
             o.popsize)
    _require(_finite(o.sigma0) and o.sigma0 > 0, "optimizer.sigma0", "a number > 0", o.sigma0)
    _require(_finite(o.c_mean) and 0 < o.c_mean <= 1, "optimizer.c_mean", "in (0, 1]", o.c_mean)
    for name in ("mean0", "lower", "upper"):
        v = getattr(o, name)
        _require(len(v) == 2, f"optimizer.{name}", "two values [hip, knee]", v)
        _require(all(_finite(x) for x in v), f"optimizer.{name}", "finite numbers", v)
    for j, joint in enumerate(("hip", "knee")):
        lo, hi, m = o.lower[j], o.upper[j], o.mean0[j]
        _require(lo >= 0, f"optimizer.lower[{j}]", f"≥ 0 ({joint} stiffness bound)", lo)
        _require(hi <= limit, f"optimizer.upper[{j}]",
                 f"≤ device.limits.max_stiffness={limit}", hi)
        _require(lo < hi, f"optimizer.lower[{j}]", f"< optimizer.upper[{j}]={hi}", lo)
        _require(lo <= m <= hi, f"optimizer.mean0[{j}]", f"within [{lo}, {hi}]", m)


def _check_protocol(app: AppConfig) -> None:
    pr = app.protocol
    _require(bool(pr.name.strip()) and "/" not in pr.name, "protocol.name",
             "a non-empty name without '/'", pr.name)
    _require(pr.days >= 1, "protocol.days", "≥ 1", pr.days)
    _require(len(set(pr.sequence)) == len(pr.sequence), "protocol.sequence",
             "each phase at most once", [str(s) for s in pr.sequence])
    f, op, v, fin = pr.familiarisation, pr.optimisation, pr.validation, pr.final
    if Phase.familiarisation in pr.sequence:
        _require(all(1 <= d <= pr.days for d in f.days), "protocol.familiarisation.days",
                 f"days between 1 and protocol.days={pr.days}", f.days)
    for key, value in (
        ("familiarisation.break_after_s", f.break_after_s),
        ("optimisation.break_s", op.break_s),
        ("validation.break_between_rounds_s", v.break_between_rounds_s),
    ):
        _require(_finite(value) and 0 <= value <= MAX_BREAK_S, f"protocol.{key}",
                 f"between 0 (none) and {MAX_BREAK_S:g} s (a day)", value)
    _require(op.bouts_per_day >= 1, "protocol.optimisation.bouts_per_day", "≥ 1",
             op.bouts_per_day)
    _require(v.rounds >= 0, "protocol.validation.rounds", "≥ 0", v.rounds)
    _require(len(set(v.conditions)) == len(v.conditions), "protocol.validation.conditions",
             "each condition at most once", [str(x) for x in v.conditions])
    rate = app.device.rate_hz
    if Phase.familiarisation in pr.sequence and f.days:  # scored too, from its first sample
        _check_trial_length("familiarisation.duration_s", f.duration_s, 0.0, rate,
                            "; to walk none, protocol.familiarisation.days=[]")
    for key, trial_s, discard_s in (("optimisation", op.trial_s, op.discard_s),
                                    ("validation", v.trial_s, v.discard_s),
                                    ("final", fin.trial_s, fin.discard_s)):
        _check_trial_length(f"{key}.trial_s", trial_s, discard_s, rate)
    needs_optimum = {Condition.best, Condition.last_mean} & set(v.conditions) | (
        {fin.condition} & {Condition.best, Condition.last_mean})
    if needs_optimum and Phase.optimisation not in pr.sequence:
        raise UserError("invalid config: protocol.sequence has no optimisation, but validation "
                        "or the final trial uses 'best' or 'last_mean'")
