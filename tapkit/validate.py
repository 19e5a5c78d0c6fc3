"""One validation pass over the composed configuration, before any data is read.

Every option a run uses is checked here, each by the config dataclass it belongs to: a bad
enum, range or sign is one :class:`~tapkit.errors.ConfigError` line naming the key, the value
and what is allowed (``train.steps=-3 is not allowed: it must be an integer >= 1``), raised
before the clip is loaded, the cache is touched or a model is built.

A config dataclass contributes its checks in either of two ways, which compose:

- a rule table: :func:`register_rules` maps field names to :class:`Rule` objects
  (:func:`at_least`, :func:`between`, :func:`one_of`, ...); tapkit's own tables are in
  :mod:`tapkit.rules`;
- a ``validate(self)`` method on the dataclass, raising :class:`ConfigError` (or
  ``ValueError``, whose text is prefixed with the node's key). A plugin's component config
  is validated through this method, exactly as the built-ins are, because
  :meth:`tapkit.registry.Registry.config_of` calls :func:`validate_object` on every
  component config it produces.

Nested dataclass fields (a loss :class:`~tapkit.engine.config.Ramp`) are walked with their
dotted key, and a NaN in any float field is refused: NaN is never a setting.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from tapkit.errors import ConfigError

#: The ``validate`` hook name a config dataclass may define.
HOOK = "validate"


@dataclass(frozen=True)
class Rule:
    """A check of one value: ``test(value)`` is True when it is allowed; ``allowed`` says
    what is, in words (it ends the error line)."""

    test: Callable[[Any], bool]
    allowed: str
    optional: bool = False  # None is allowed too

    def check(self, key: str, value: Any) -> None:
        if value is None and self.optional:
            return
        try:
            ok = bool(self.test(value))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ConfigError(f"{key}={value!r} is not allowed: {self.allowed}")


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(
        value)


def _integer(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def at_least(low: float, integer: bool = False, optional: bool = False) -> Rule:
    """``value >= low`` (a finite number; an integer when ``integer``)."""
    kind = "an integer" if integer else "a number"
    none = " (or null)" if optional else ""
    return Rule(lambda v: (_integer(v) if integer else _number(v)) and v >= low,
                f"it must be {kind} >= {low:g}{none}", optional)


def positive(optional: bool = False) -> Rule:
    """``value > 0`` (a finite number): learning rates, thresholds, scales."""
    none = " (or null)" if optional else ""
    return Rule(lambda v: _number(v) and v > 0, f"it must be a finite number > 0{none}",
                optional)


def between(low: float, high: float, open_low: bool = False, optional: bool = False) -> Rule:
    """``low <= value <= high`` (``low < value`` when ``open_low``)."""
    left = "(" if open_low else "["
    none = " (or null)" if optional else ""
    return Rule(lambda v: _number(v) and (v > low if open_low else v >= low) and v <= high,
                f"it must be a number in {left}{low:g}, {high:g}]{none}", optional)


def finite(optional: bool = False) -> Rule:
    """Any finite number."""
    none = " (or null)" if optional else ""
    return Rule(_number, f"it must be a finite number{none}", optional)


def one_of(values: Iterable[Any], optional: bool = False) -> Rule:
    """One of ``values`` (compared as given; the error lists them)."""
    allowed = tuple(values)
    none = " (or null)" if optional else ""
    return Rule(lambda v: v in allowed,
                f"choose one of {', '.join(str(a) for a in allowed)}{none}", optional)


def each(rule: Rule) -> Rule:
    """Every element of a non-empty list satisfies ``rule``."""
    return Rule(lambda v: len(v) > 0 and all(rule.test(x) for x in v),
                f"it must be a non-empty list; each entry: {rule.allowed.removeprefix('it ')}",
                rule.optional)


#: config class -> field -> rule (filled by :func:`register_rules`).
_RULES: dict[type, dict[str, Rule]] = {}


def register_rules(cls: type, rules: dict[str, Rule]) -> None:
    """Add field rules for the config dataclass ``cls`` (and its subclasses)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(rules) - names)
    if unknown:  # a rule for a renamed field would silently check nothing
        raise ValueError(f"{cls.__name__} has no field(s) {', '.join(unknown)}")
    _RULES.setdefault(cls, {}).update(rules)


def rules_of(cls: type) -> dict[str, Rule]:
    """The rules of ``cls``, its base classes' included (a subclass's rule wins)."""
    import tapkit.rules  # noqa: F401 - registers tapkit's own tables

    merged: dict[str, Rule] = {}
    for base in reversed(cls.__mro__):
        merged.update(_RULES.get(base, {}))
    return merged


def validate_object(obj: Any, prefix: str) -> None:
    """Check one config dataclass instance: its rules, NaN floats, nested dataclasses, and
    its ``validate()`` hook. ``prefix`` is its key in the composed config (``train``)."""
    if not dataclasses.is_dataclass(obj) or isinstance(obj, type):
        return
    rules = rules_of(type(obj))
    for f in dataclasses.fields(obj):
        key, value = f"{prefix}.{f.name}", getattr(obj, f.name)
        if isinstance(value, float) and math.isnan(value):
            raise ConfigError(f"{key}=nan is not allowed: NaN is never a setting")
        if f.name in rules:
            rules[f.name].check(key, value)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            validate_object(value, key)
    hook = getattr(obj, HOOK, None)
    if callable(hook):
        try:
            hook()
        except ConfigError:
            raise
        except (ValueError, TypeError) as error:
            raise ConfigError(f"{prefix}: {error}") from None


def unknown_keys_error(key: str, node: str, valid: Iterable[str]) -> ConfigError:
    """The error for an option a node does not have, listing the ones it has."""
    return ConfigError(f"{node} has no option {key!r}; its options are: "
                       f"{', '.join(sorted(valid))}")


def structured(cls: type, node: Any, prefix: str) -> Any:
    """A config node merged into ``cls`` (unknown keys and wrong types as ConfigError, the
    valid keys listed), then validated."""
    from omegaconf import DictConfig, OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    if node is None:
        obj = cls()
    elif isinstance(node, cls):
        obj = node
    else:
        plain = OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) \
            else dict(node)
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(plain) - set(names))
        if unknown:
            raise unknown_keys_error(unknown[0], prefix, names)
        try:
            merged = OmegaConf.merge(OmegaConf.structured(cls), plain)
            # The rules first: a dataclass's own __post_init__ checks say less.
            values = OmegaConf.to_container(merged, resolve=True)
            for name, rule in rules_of(cls).items():
                value = values.get(name)
                if isinstance(value, float) and math.isnan(value):
                    raise ConfigError(f"{prefix}.{name}=nan is not allowed: NaN is never a "
                                      "setting")
                rule.check(f"{prefix}.{name}", value)
            obj = OmegaConf.to_object(merged)
        except OmegaConfBaseException as error:
            key = getattr(error, "full_key", None) or ""
            message = str(getattr(error, "msg", error)).splitlines()[0]
            raise ConfigError(f"bad value for {prefix}{'.' + key if key else ''}: "
                              f"{message}") from None
        except (ValueError, TypeError) as error:  # a __post_init__ check
            raise ConfigError(f"{prefix}: {error}") from None
    validate_object(obj, prefix)
    return obj


@dataclass(frozen=True)
class ValidConfig:
    """The composed config of a run as typed objects, each validated once
    (:func:`validate_run`): what :class:`~tapkit.pipeline.settings.RunSettings` is made of."""

    components: dict[str, Any]  # kind -> its config dataclass (a custom target: its node)
    loss_terms: tuple[Any, ...]  # the loss terms' configs, in registration order
    drop_max: bool
    data: Any  # tapkit.data.config.DataConfig, or None
    train: Any  # tapkit.engine.config.TrainConfig
    render: Any  # tapkit.engine.config.RenderConfig
    preprocess: Any  # tapkit.preprocess.config.PreprocessConfig
    eval: Any  # tapkit.config.EvalConfig
    output: Any  # tapkit.config.OutputConfig
    trainer: dict[str, Any]  # the trainer node's options


def validate_run(cfg: Any, registry: Any) -> ValidConfig:
    """Validate the whole composed config of a run (``python -m tapkit`` or the API) before
    anything is read, and return it as typed objects: every component node through the
    registry (its dataclass, rules and ``validate()``), every loss term's node (``loss.<term>``,
    one per registered term), ``data``, ``train``/``render``, ``preprocess``, ``eval``,
    ``output``, the ``trainer`` node and the top-level keys.

    Raises:
        ConfigError: the first bad value, naming its key, the value and what is allowed.
    """
    from omegaconf import DictConfig, OmegaConf

    from tapkit.config import EvalConfig, OutputConfig
    from tapkit.data.config import data_config_from
    from tapkit.engine.config import RenderConfig, TrainConfig
    from tapkit.preprocess.config import PreprocessConfig
    from tapkit.registry import BUILT_FROM_NODES
    from tapkit.rules import SEED

    SEED.check("seed", cfg.get("seed", 0))
    _check_size(cfg.get("size"), registry)
    components: dict[str, Any] = {}
    for kind in BUILT_FROM_NODES:
        node = cfg.get(kind)
        if node is None:
            continue
        if "_target_" in node and cfg.get("allow_custom_targets", False):
            components[kind] = node  # the user's own class, built as given
            continue
        # validate_object included; the run's size fills the component's size fields.
        components[kind] = registry.config_of(kind, node, size=cfg.get("size"))
    loss = cfg.get("loss")
    loss = OmegaConf.to_container(loss, resolve=True) if isinstance(loss, DictConfig) else (
        dict(loss or {}))
    terms = []
    for name in registry.names_in_order("loss"):
        node = dict(loss.pop(name, None) or {})
        if node.setdefault("name", name) != name:
            raise ConfigError(f"loss.{name}.name={node['name']!r} is not allowed: a term's "
                              f"name is its key (loss.{name})")
        terms.append(registry.config_of("loss", node, key=f"loss.{name}"))
    drop_max = loss.pop("drop_max", True)
    if loss:
        key = sorted(loss)[0]
        raise ConfigError(f"loss.{key}: no loss term {key!r} is registered",
                          hint=f"the terms are: {', '.join(registry.names_in_order('loss'))} "
                          "(and loss.drop_max); a plugin registers more (docs/plugins.md)")
    if not isinstance(drop_max, bool):
        raise ConfigError(f"loss.drop_max={drop_max!r} is not allowed: it must be true or false")
    data = data_config_from(cfg.data) if cfg.get("data") is not None else None
    validate_object(data, "data")
    train = structured(TrainConfig, cfg.get("train"), "train")
    render = structured(RenderConfig, cfg.get("render"), "render")
    trainer = _check_trainer(cfg.get("trainer"))
    if render.max_depth <= render.min_depth:
        raise ConfigError(f"render.max_depth={render.max_depth!r} is not allowed: it must be "
                          f"greater than render.min_depth={render.min_depth!r}")
    _check_resume_from(train.resume_from)
    return ValidConfig(
        components=components, loss_terms=tuple(terms), drop_max=drop_max, data=data,
        train=train, render=render,
        preprocess=structured(PreprocessConfig, cfg.get("preprocess"), "preprocess"),
        eval=structured(EvalConfig, cfg.get("eval"), "eval"),
        output=structured(OutputConfig, cfg.get("output"), "output"),
        trainer=trainer,
    )


def _check_size(size: Any, registry: Any) -> None:
    """``size`` names a row of some registered component's size table (or the default): a
    typo would otherwise give every component its default sizes without a word."""
    from tapkit.components.base import DEFAULT_SIZE

    if size is None:
        return
    known = {DEFAULT_SIZE} | {name for spec in registry.specs()
                              for name in getattr(spec.config, "SIZES", {})}
    if str(size) not in known:
        raise ConfigError(f"size={size!r} is not allowed: choose one of "
                          f"{', '.join(sorted(known))}",
                          hint="preset= sets it (preset=fast: size fast)")


def _check_trainer(node: Any) -> dict[str, Any]:
    """The ``trainer`` node's options as a dict, checked."""
    from omegaconf import DictConfig, OmegaConf

    from tapkit.engine.fit import TRAINER_KEYS
    from tapkit.rules import PRECISIONS

    if node is None:
        return {}
    plain = OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else node
    if not isinstance(plain, dict):
        raise ConfigError(f"trainer={plain!r} is not allowed: it must be a mapping of "
                          f"{', '.join(TRAINER_KEYS)}")
    unknown = sorted(set(plain) - set(TRAINER_KEYS))
    if unknown:
        raise unknown_keys_error(unknown[0], "trainer", TRAINER_KEYS)
    precision = plain.get("precision")
    if precision is not None and str(precision) not in PRECISIONS:
        raise ConfigError(f"trainer.precision={precision!r} is not allowed: choose one of "
                          f"{', '.join(PRECISIONS)}")
    strategy = plain.get("strategy")
    if strategy is not None and not isinstance(strategy, str):
        raise ConfigError(f"trainer.strategy={strategy!r} is not allowed: it must be a name")
    for key in ("devices", "num_nodes"):
        value = plain.get(key)
        if isinstance(value, int) and not isinstance(value, bool) and value < (
                -1 if key == "devices" else 1):
            raise ConfigError(f"trainer.{key}={value!r} is not allowed: it must be >= 1"
                              + (" (or -1: all)" if key == "devices" else ""))
    return dict(plain)


def _check_resume_from(resume_from: str | None) -> None:
    from pathlib import Path

    if not resume_from:
        return
    path = Path(str(resume_from)).expanduser()
    if path.is_dir():
        path = path / "checkpoints" / "last.ckpt"
    if not path.is_file():
        raise ConfigError(f"train.resume_from={str(resume_from)!r} is not allowed: no "
                          f"checkpoint at {path}")
