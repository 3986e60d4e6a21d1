"""A strategy's config resolved: the class its ``_target_`` names, built from its keys, each
of which the class must take (``strategy_of``), after the old keys of older configs and
command lines are read as their new ones (``with_aliases``)."""

from __future__ import annotations

import inspect
import logging

from hydra.errors import InstantiationException
from hydra.utils import get_class, instantiate
from omegaconf import DictConfig, open_dict

from fillsense.formats.legacy_keys import RENAMED_KEYS
from fillsense.strategies.errors import StrategyError
from fillsense.strategies.kinds import Strategy

log = logging.getLogger(__name__)
# A strategy config's old keys (``formats.legacy_keys``: conf/strategy/mid_fusion.yaml keeps
# them as null aliases, so that a command line like strategy.stacking=in_sample keeps working,
# read as the new key with a warning; docs: training and strategies), by their name in the
# strategy's node -> the new dotted key. No class takes them.
ALIASES = {
    old.removeprefix("strategy."): new
    for old, new in RENAMED_KEYS.items()
    if old.startswith("strategy.")
}


def with_aliases(cfg: DictConfig) -> DictConfig:
    """``cfg`` with its strategy's old keys (``strategy.stacking``, ...) moved to their new
    ones (``stacking.method``, ...; ``ALIASES``), null ones dropped."""
    old = [k for k in ALIASES if k in cfg.strategy]
    if not old:
        return cfg
    cfg = cfg.copy()
    with open_dict(cfg):
        for k in old:
            value = cfg.strategy.pop(k)
            if value is None:
                continue
            new = ALIASES[k]
            log.warning("strategy.%s is the old name of %s: read as %s=%s", k, new, new, value)
            group, leaf = new.split(".")
            if cfg.get(group) is None:
                cfg[group] = {}
            cfg[group][leaf] = value
    return cfg


def settings_of(cls: type) -> list[str]:
    """The keywords a strategy class takes: its ``__init__``'s and, where that passes
    ``**kwargs`` on, its bases' in turn (a kind that adds a setting names only that one)."""
    names: list[str] = []
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        params = list(inspect.signature(init).parameters.values())
        names += [
            p.name
            for p in params
            if p.name != "self"
            and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)
            and p.name not in names
        ]
        if not any(p.kind == p.VAR_KEYWORD for p in params):
            break
    return names


def strategy_of(node: DictConfig) -> Strategy:
    """The strategy that a strategy config names (``_target_``), built from its keys, each
    of which the class must take."""
    name = node.get("name", "?")
    if "_target_" not in node:
        raise StrategyError(
            f"strategy {name}: its config names no class (_target_), as a config of an "
            "older fillsense; see conf/strategy/*.yaml for the form, or retrain the run"
        )
    try:
        cls = get_class(node._target_)
    except Exception as e:
        raise StrategyError(f"strategy {name}: {node._target_} is not a class ({e})") from None
    if not (isinstance(cls, type) and issubclass(cls, Strategy)):
        raise StrategyError(
            f"strategy {name}: {node._target_} is not a fillsense.strategies.kinds.Strategy"
        )
    takes = settings_of(cls)
    aliases = [k for k in ALIASES if k in node and node[k] is None]  # unset (with_aliases)
    if unknown := sorted(set(node) - set(takes) - {"_target_", *aliases}):
        moved = [k for k in unknown if k in ALIASES]
        raise StrategyError(
            f"strategy {name}: {', '.join(f'strategy.{k}' for k in unknown)} is not a setting "
            f"of {cls.__name__} (its settings: {', '.join(takes)})"
            + (
                f"; {', '.join(moved)} moved to the stacking group ({', '.join(ALIASES.values())})"
                if moved
                else "; check the spelling in conf/strategy/ or in the override"
            )
        )
    if aliases:
        node = node.copy()
        with open_dict(node):
            for k in aliases:
                node.pop(k)
    try:
        # the nets' and optimizers' _target_ are built later, with their inputs
        return instantiate(node, _recursive_=False)
    except InstantiationException as e:
        if isinstance(e.__cause__, StrategyError):
            raise e.__cause__ from None
        raise StrategyError(f"strategy {name}: {e}") from None
