"""Validate a composed config once, and register the shipped protocols and devices.

:func:`validate` turns Hydra's composed ``DictConfig`` into a plain :class:`AppConfig`,
raising :class:`UserError` with the full key and what was expected for a wrong type, an
unknown key, a missing value or an out-of-range number.
"""

from __future__ import annotations

import math
from pathlib import Path

import yaml
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import MissingMandatoryValue, OmegaConfBaseException

from hilo_protocol.config.schema import AppConfig, Condition, Phase
from hilo_protocol.errors import UserError
from hilo_protocol.optimizer.base import available_optimizers
from hilo_protocol.resources import devices_dir, protocols_dir

_GROUP_DIRS = {"protocol": protocols_dir, "device": devices_dir}


def register_shipped_groups() -> None:
    """Put ``protocols/*.yaml`` and ``devices/*.yaml`` in Hydra's ConfigStore.

    They become the ``protocol`` and ``device`` groups, so ``protocol=NAME`` and
    ``device=NAME`` select them, beside any a lab adds with ``--config-dir``.
    """
    store = ConfigStore.instance()
    for group, folder in _GROUP_DIRS.items():
        for file in sorted(folder().glob("*.yaml")):
            store.store(group=group, name=file.stem, node=load_yaml(file))


def load_yaml(file: Path) -> DictConfig:
    """Load one YAML file, or raise a :class:`UserError` naming it."""
    try:
        node = OmegaConf.load(file)
    except (yaml.YAMLError, OmegaConfBaseException) as exc:
        reason = " ".join(str(exc).split())
        raise UserError(f"malformed YAML in {file}: {reason}") from None
    if not isinstance(node, DictConfig):
        raise UserError(f"{file}: expected a mapping of keys to values")
    return node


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
    try:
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


def _require(ok: bool, key: str, expected: str, value: object) -> None:
    if not ok:
        raise UserError(f"invalid config: {key} must be {expected}, got {value!r}")


def _finite(x: float) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def check_ranges(app: AppConfig) -> None:
    """Check every number is in its range and the parts agree with each other."""
    p, c, k, pr, d = (app.participant, app.controller, app.cost, app.protocol, app.device)
    _require(bool(p.id.strip()), "participant.id", "a non-empty id", p.id)
    _require(_finite(p.untrained_stiffness) and p.untrained_stiffness >= 0,
             "participant.untrained_stiffness", "a number ≥ 0 Nm/rad", p.untrained_stiffness)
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
    _check_protocol(app)
    _require(d.rate_hz > 0 and _finite(d.rate_hz), "device.rate_hz", "> 0", d.rate_hz)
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
    _require(p.untrained_stiffness <= d.limits.max_stiffness, "participant.untrained_stiffness",
             f"≤ device.limits.max_stiffness={d.limits.max_stiffness}", p.untrained_stiffness)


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
    for key, value, low in (
        ("familiarisation.duration_s", f.duration_s, 0.0),
        ("familiarisation.break_after_s", f.break_after_s, 0.0),
        ("optimisation.break_s", op.break_s, 0.0),
        ("validation.break_between_rounds_s", v.break_between_rounds_s, 0.0),
    ):
        _require(_finite(value) and value >= low, f"protocol.{key}", f"≥ {low} s", value)
    _require(op.bouts_per_day >= 1, "protocol.optimisation.bouts_per_day", "≥ 1",
             op.bouts_per_day)
    _require(v.rounds >= 0, "protocol.validation.rounds", "≥ 0", v.rounds)
    _require(len(set(v.conditions)) == len(v.conditions), "protocol.validation.conditions",
             "each condition at most once", [str(x) for x in v.conditions])
    for key, trial_s, discard_s in (("optimisation", op.trial_s, op.discard_s),
                                    ("validation", v.trial_s, v.discard_s),
                                    ("final", fin.trial_s, fin.discard_s)):
        _require(_finite(trial_s) and trial_s > 0, f"protocol.{key}.trial_s", "> 0 s", trial_s)
        _require(_finite(discard_s) and 0 <= discard_s < trial_s, f"protocol.{key}.discard_s",
                 f"in [0, trial_s={trial_s}) s", discard_s)
    needs_optimum = {Condition.best, Condition.last_mean} & set(v.conditions) | (
        {fin.condition} & {Condition.best, Condition.last_mean})
    if needs_optimum and Phase.optimisation not in pr.sequence:
        raise UserError("invalid config: protocol.sequence has no optimisation, but validation "
                        "or the final trial uses 'best' or 'last_mean'")
