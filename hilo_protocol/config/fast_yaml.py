"""Hydra's YAML parsed by libyaml, and Hydra's composition done once per run.

Start-up of the CLI was about 4 s of CPU a process; two parts of it are Hydra's and
OmegaConf's, not ours:

* OmegaConf parses every YAML file with PyYAML's pure-Python ``SafeLoader`` (its own
  subclass, which refuses duplicate keys and reads no timestamps). PyYAML ships libyaml's
  C parser too; :func:`use_libyaml` makes OmegaConf's loader that parser under the very
  same constructor and resolvers, so every file gives the same objects (tested per shipped
  file and for every kind of scalar) in about a tenth of the time.
* Before it composes the run's config, Hydra composes it once more only to read
  ``hydra.mode`` (``Hydra.get_mode``). Our config never sets it, so where nothing on the
  command line may (no ``hydra`` key or group, no other config folder or primary config),
  :func:`skip_mode_probe` answers what that composition would: nothing set (Hydra then
  runs, or multiruns with ``--multirun``).

Both reach into the libraries' internals; each checks what it replaces is there and
otherwise leaves the library as it is.
"""

from __future__ import annotations

from typing import Any

import yaml

#: Command-line words after which a config other than ours may set ``hydra.mode``.
_OTHER_CONFIG_FLAGS = ("--config-dir", "-cd", "--config-name", "-cn", "--config-path",
                       "-cp")

_fast_loader: Any = None
_original_get_yaml_loader: Any = None
_original_get_mode: Any = None
_skip_probe = False


def _libyaml_loader(reference: Any) -> Any:
    """OmegaConf's loader class (``reference``) on libyaml's parser."""

    class OmegaConfCLoader(yaml.CSafeLoader):  # type: ignore[misc, name-defined]
        """OmegaConf's ``OmegaConfLoader`` with libyaml's parser and scanner."""

        def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> Any:
            keys = set()  # OmegaConf's duplicate-key check, word for word
            for key_node, _value_node in node.value:
                if key_node.tag != yaml.resolver.BaseResolver.DEFAULT_SCALAR_TAG:
                    continue
                if key_node.value in keys:
                    raise yaml.constructor.ConstructorError(
                        "while constructing a mapping", node.start_mark,
                        f"found duplicate key {key_node.value}", key_node.start_mark)
                keys.add(key_node.value)
            return super().construct_mapping(node, deep=deep)

    OmegaConfCLoader.yaml_implicit_resolvers = {
        key: list(resolvers) for key, resolvers in reference.yaml_implicit_resolvers.items()}
    OmegaConfCLoader.yaml_constructors = dict(reference.yaml_constructors)
    return OmegaConfCLoader


def use_libyaml() -> bool:
    """OmegaConf (so Hydra) parses YAML with libyaml; False where PyYAML lacks it."""
    global _fast_loader, _original_get_yaml_loader
    try:
        from omegaconf import _utils
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        return False
    if _fast_loader is not None:
        return True
    original = getattr(_utils, "get_yaml_loader", None)
    if not getattr(yaml, "__with_libyaml__", False) or original is None:
        return False
    _original_get_yaml_loader = original
    _fast_loader = _libyaml_loader(original())
    _utils.get_yaml_loader = lambda: _fast_loader
    return True


def python_loader() -> Any:
    """OmegaConf's own loader (pure Python), to compare :func:`use_libyaml`'s with."""
    from omegaconf import _utils

    return (_original_get_yaml_loader or _utils.get_yaml_loader)()


def may_set_hydra_mode(argv: list[str]) -> bool:
    """Whether anything on the command line may set ``hydra.mode`` (then Hydra reads it)."""
    return any("hydra" in arg or arg.split("=", 1)[0] in _OTHER_CONFIG_FLAGS
               for arg in argv)


def skip_mode_probe(argv: list[str]) -> bool:
    """Hydra does not compose the config twice, where ``argv`` cannot set ``hydra.mode``.

    Decided again at every call (a process may run the CLI more than once, in tests):
    ``Hydra.get_mode`` is wrapped once, and it probes as Hydra does whenever the last
    ``argv`` may set the mode. True if the probe is skipped.
    """
    global _original_get_mode, _skip_probe
    try:
        from hydra._internal.hydra import Hydra
    except ImportError:  # pragma: no cover - hydra is a dependency
        return False
    if _original_get_mode is None:
        original = getattr(Hydra, "get_mode", None)
        if not callable(original):
            return False
        _original_get_mode = original

        def get_mode(self: Any, config_name: str | None, overrides: list[str]) -> Any:
            if _skip_probe:  # what the composition gives: our config sets no hydra.mode
                return None
            return _original_get_mode(self, config_name, overrides)

        Hydra.get_mode = get_mode  # type: ignore[method-assign]
    _skip_probe = not may_set_hydra_mode(argv)
    return _skip_probe
