"""A lab's config folder and a study file that chooses its own cost, optimiser, path, ...

A lab keeps its files in a folder of its own (``--config-dir mylab``), in the sub-folders
Hydra reads (``protocol/``, ``device/``, ``participant/``, ...) or in the plural ones the
shipped files use (``protocols/``, ``devices/``, ...): both spellings work
(:func:`register_lab_groups`).

A study file (``protocol/NAME.yaml``) may choose the other parts of the run, so one file
defines a study and no day's command has to repeat them::

    defaults:                 # options of other groups, shipped or in the lab's folder
      - cost: lab-weights
      - optimizer: surrogate
      - controller: paper
      - path: csv
    overrides:                # single keys of those groups
      cost.w_tracking: 2.0
      path.csv_file: /data/lab/path-P02.csv

They apply as if typed first on the command line (:func:`study_overrides`): what the
command line says still wins (``cost=paper``, ``cost.w_tracking=1``). An entry that would
be ignored (a group a study cannot choose, an unknown option or key, Hydra's
``override``) is a one-line error naming the file.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, ListConfig, OmegaConf, open_dict

from hilo_protocol.errors import UserError
from hilo_protocol.resources import conf_dir, devices_dir, protocols_dir

#: The config groups a lab's folder may hold (each as ``<group>/`` or ``<group>s/``).
LAB_GROUPS = ("participant", "path", "controller", "cost", "optimizer", "protocol", "device")
#: The groups a study file may choose in its ``defaults:`` and set in its ``overrides:``.
STUDY_GROUPS = ("path", "controller", "cost", "optimizer", "device")
#: Keys of a study file that compose the run; they never become part of ``protocol``.
STUDY_KEYS = ("defaults", "overrides")
#: Shipped folders of groups whose options do not live in ``conf/<group>/``.
_SHIPPED = {"protocol": protocols_dir, "device": devices_dir}


def group_folders(folder: Path, group: str) -> list[Path]:
    """Where a config folder may hold ``group``: ``<group>/`` (Hydra's) and ``<group>s/``."""
    return [folder / group, folder / f"{group}s"]


def lab_group_files(folders: list[Path], group: str) -> dict[str, Path]:
    """Every option of ``group`` in the config folders, name → file (later folders win).

    ``protocol/`` and ``protocols/`` (``device/`` and ``devices/``, ...) are both read; a
    name in both of one folder is a :class:`UserError` naming the two files.
    """
    found: dict[str, Path] = {}
    for folder in folders:
        here: dict[str, Path] = {}
        for sub in group_folders(folder, group):
            for file in sorted(sub.glob("*.yaml")):
                if file.stem in here:
                    raise UserError(f"two files for {group} '{file.stem}': {here[file.stem]} "
                                    f"and {file}; keep one")
                here[file.stem] = file
        found.update(here)
    return found


def group_files(group: str, folders: list[Path]) -> dict[str, Path]:
    """Every option of ``group``: shipped, then the config folders' (``folders``, the
    primary conf/ first; later ones shadow earlier names)."""
    shipped = _SHIPPED.get(group)
    found = {f.stem: f for f in sorted(shipped().glob("*.yaml"))} if shipped else {}
    found.update(lab_group_files(folders, group))
    return found


def register_lab_groups(folders: list[Path]) -> None:
    """Put a lab's ``<group>s/`` files (``protocols/``, ``devices/``, ...) in the ConfigStore.

    Hydra itself reads ``<config-dir>/<group>/``; the plural folders, the spelling of the
    shipped ``protocols/`` and ``devices/``, are registered here, so both work.
    """
    from hilo_protocol.config.load import store_group_file

    for group in LAB_GROUPS:
        for name, file in lab_group_files(folders, group).items():
            if file.parent.name != group:  # the plural folder
                store_group_file(group, name, file)


def searched_folders(group: str, folders: list[Path]) -> str:
    """Where options of ``group`` were looked for (for a message)."""
    lab = [f"{f}/" for folder in folders for f in group_folders(folder, group)]
    shipped = {"protocol": "the shipped protocols/", "device": "the shipped devices/"}.get(
        group, f"the shipped conf/{group}/")
    return ", ".join([*lab, shipped])


def _default_choice(group: str) -> str | None:
    """The option the primary config (conf/config.yaml) chooses for ``group``."""
    node = cast(DictConfig, OmegaConf.load(conf_dir() / "config.yaml"))  # a mapping
    for entry in node.get("defaults", []):
        if isinstance(entry, DictConfig) and group in entry:
            return str(entry[group])
    return None


def _chosen(argv: list[str], group: str) -> str | None:
    """The option the command line chooses for ``group`` (the last one), if any."""
    chosen = None
    for arg in argv:
        key, sep, value = arg.lstrip("+").partition("=")
        if sep and key == group:
            chosen = value
    return chosen


def _value_text(value: Any) -> str:
    """A YAML value as a Hydra override's value (strings quoted, lists in brackets)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, int | float):
        return repr(value) if math.isfinite(value) else str(value)
    if isinstance(value, list | tuple | ListConfig):
        return "[" + ",".join(_value_text(v) for v in value) + "]"
    if isinstance(value, dict | DictConfig):
        return "{" + ",".join(f"{k!s}:{_value_text(v)}" for k, v in value.items()) + "}"
    text = str(value).replace("\\", "\\\\").replace("'", "\\'")
    return f"'{text}'"


def _defaults_entries(file: Path, node: DictConfig) -> list[tuple[str, str]]:
    """The study file's ``defaults:`` as (group, option), checked."""
    entries = node.get("defaults")
    if entries is None:
        return []
    if not isinstance(entries, ListConfig):
        raise UserError(f"{file}: defaults must be a list such as '- cost: NAME'")
    out = []
    for entry in entries:
        if entry == "_self_":
            continue
        if not isinstance(entry, DictConfig) or len(entry) != 1:
            raise UserError(f"{file}: defaults entry {OmegaConf.to_container(entry)!r}: "
                            "write one '- GROUP: OPTION' per line, e.g. '- cost: paper'")
        key, option = next(iter(entry.items()))
        group = str(key).strip()
        if group.startswith("override "):
            raise UserError(f"{file}: defaults entry '{group}: {option}': write "
                            f"'{group.removeprefix('override ').lstrip('/')}: {option}' "
                            "(the command line still wins)")
        if group.startswith("/"):
            raise UserError(f"{file}: defaults entry '{group}: {option}': write "
                            f"'{group.lstrip('/')}: {option}' (a study's defaults name "
                            "the top-level groups)")
        if group not in STUDY_GROUPS:
            raise UserError(f"{file}: defaults entry '{key!s}: {option}' would be ignored: a "
                            f"study chooses {', '.join(STUDY_GROUPS)}")
        out.append((group, str(option)))
    return out


def _overrides_entries(file: Path, node: DictConfig) -> list[tuple[str, Any]]:
    """The study file's ``overrides:`` as (dotted key, value), checked."""
    entries = node.get("overrides")
    if entries is None:
        return []
    if not isinstance(entries, DictConfig):
        raise UserError(f"{file}: overrides must be a mapping such as 'cost.w_tracking: 2.0'")
    out = []
    for key, value in entries.items_ex(resolve=False):
        group = str(key).split(".", 1)[0]
        if group not in STUDY_GROUPS or "." not in str(key):
            raise UserError(f"{file}: overrides key '{key!s}' would be ignored: a study sets "
                            f"keys of {', '.join(STUDY_GROUPS)} (e.g. cost.w_tracking); "
                            "the timeline's own keys go in the file itself")
        plain = OmegaConf.to_container(value) if isinstance(value, DictConfig | ListConfig) \
            else value
        out.append((str(key), plain))
    return out


def study_overrides(argv: list[str], folders: list[Path],
                    check: Callable[[list[str]], object] | None = None) -> list[str]:
    """The chosen study file's ``defaults:`` and ``overrides:`` as command-line overrides.

    Returned to go before ``argv``'s own: a group the command line chooses is not chosen
    again, and a key it sets is set after (so it wins). ``folders`` are the config folders
    (shipped first, then ``--config-dir``). Checks every entry (the one-line errors name
    the file) and registers placeholders so Hydra, which reads a lab's
    ``protocol/NAME.yaml`` itself, finds its ``defaults:`` entries (their content is
    dropped by :func:`without_study_keys`; these overrides are what applies).
    """
    from hilo_protocol.config.load import load_yaml

    choice = _chosen(argv, "protocol") or _default_choice("protocol")
    if choice is None:
        return []
    files = group_files("protocol", folders)
    if "," in choice:  # a sweep over studies: each job would need its own
        for name in choice.split(","):
            file = files.get(name.strip())
            if file is not None and any(k in load_yaml(file) for k in STUDY_KEYS):
                raise UserError(f"protocol={choice}: {file} chooses its own defaults or "
                                "overrides, which a sweep over studies cannot apply per job; "
                                "run each study on its own")
        return []
    file = files.get(choice)
    if file is None:
        return []  # an unknown protocol: the check of the choices says so
    node = load_yaml(file)
    out = []
    store = ConfigStore.instance()
    for group, option in _defaults_entries(file, node):
        options = group_files(group, folders)
        if option not in options:
            raise UserError(f"{file}: defaults entry '{group}: {option}': unknown {group} "
                            f"'{option}' (available: {', '.join(sorted(options))})")
        store.store(group=f"protocol/{group}", name=option, node={})
        if _chosen(argv, group) is None:
            out.append(f"{group}={option}")
    keys = [f"{key}={_value_text(value)}" for key, value in _overrides_entries(file, node)]
    if check is not None:
        try:
            check(keys)
        except UserError as exc:
            raise UserError(f"{file}: overrides: {exc}") from None
    return out + keys


def with_study_overrides(argv: list[str], study: list[str]) -> list[str]:
    """``argv`` with ``study``'s overrides before its own (after any leading flags)."""
    at = next((i for i, a in enumerate(argv) if "=" in a and not a.startswith("-")),
              len(argv))
    return [*argv[:at], *study, *argv[at:]]


def without_study_keys(cfg: DictConfig) -> DictConfig:
    """``cfg`` without what Hydra composed from a study file's ``defaults:`` (empty
    placeholders) and ``overrides:`` under ``protocol`` (applied as overrides instead)."""
    protocol = cfg.get("protocol") if "protocol" in cfg else None
    if not isinstance(protocol, DictConfig):
        return cfg
    # a defaults entry's placeholder is an empty node; a group's keys written into the
    # study file itself would be ignored: refused, saying where they go
    for key in STUDY_GROUPS:
        if key in protocol and not (isinstance(protocol[key], DictConfig)
                                    and len(protocol[key]) == 0):
            raise UserError(f"invalid config: protocol.{key}: a study file sets its {key} "
                            f"in 'defaults:' (- {key}: NAME) or 'overrides:' ({key}.KEY: "
                            "VALUE), see docs/writing-a-study.md")
    extra = [k for k in (*STUDY_KEYS, *STUDY_GROUPS) if k in protocol]
    if not extra:
        return cfg
    cfg = cfg.copy()
    with open_dict(cfg):
        for key in extra:
            cfg.protocol.pop(key)
    return cfg
