"""Networks named by Hydra specs, ``{_target_: dotted.path.to.constructor, **arguments}``, not by tables.

The model configs name the constructor of their network (the detection family: ``model.network``;
the Siamese family: ``model.backbone``), so a new architecture is a constructor plus a config file.
The spec is a plain dict in the module's hyperparameters, so a checkpoint rebuilds the same network
with nothing else to look up. The module passes each constructor the options it takes from its own
arguments (``num_classes``, ``scale``, ...; read from the constructor's signature) and the spec's
other keys as they are.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Mapping
from typing import Any

from vloc_runtime.subcommands import CommandError


def plain_spec(spec: Any, field: str) -> dict[str, Any]:
    """``spec`` as a plain dict (an OmegaConf node resolved) with a non-empty string ``_target_``."""
    try:  # omegaconf comes with hydra; a spec may arrive as a DictConfig when instantiated without _convert_
        from omegaconf import DictConfig, OmegaConf

        if isinstance(spec, DictConfig):
            spec = OmegaConf.to_container(spec, resolve=True)
    except ImportError:  # pragma: no cover - hydra-core is a dependency
        pass
    if not isinstance(spec, Mapping) or not isinstance(spec.get("_target_"), str) or not spec["_target_"]:
        raise CommandError(f"{field} must be a mapping with _target_ (the dotted path of the network's constructor), got {spec!r}")
    return dict(spec)


def spec_constructor(spec: Mapping[str, Any], field: str) -> Callable[..., Any]:
    """The callable that ``spec['_target_']`` names (``package.module.name``, as Hydra reads it).

    CommandError naming ``field`` and the reason when it cannot be imported.
    """
    target = spec["_target_"]
    parts = target.split(".")
    module, reason = None, f"no module in {target!r}"
    for length in range(len(parts) - 1, 0, -1):  # the longest importable module prefix
        try:
            module = importlib.import_module(".".join(parts[:length]))
            break
        except ModuleNotFoundError as error:
            reason = str(error)
            if error.name is None or not ".".join(parts[:length]).startswith(error.name):
                break  # the module exists but imports something missing: that is the reason
    if module is None:
        raise CommandError(f"{field}._target_ {target!r} cannot be imported ({reason})")
    found: Any = module
    for name in parts[length:]:
        if not hasattr(found, name):
            raise CommandError(f"{field}._target_ {target!r} cannot be imported ({found.__name__} has no {name!r})")
        found = getattr(found, name)
    if not callable(found):
        raise CommandError(f"{field}._target_ {target!r} is not callable")
    return found


def accepted_options(constructor: Callable[..., Any], options: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the options the constructor's signature names, the others). A ``**kwargs`` catch-all takes
    none: it would swallow options meant for other networks (``yolo_scale`` into a torchvision model)."""
    try:
        parameters = inspect.signature(constructor).parameters
    except (TypeError, ValueError):  # no signature to read: pass nothing the spec does not say
        return {}, dict(options)
    named = {name for name, p in parameters.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    taken = {key: value for key, value in options.items() if key in named}
    return taken, {key: value for key, value in options.items() if key not in named}


def build_from_spec(spec: Mapping[str, Any], field: str, options: Mapping[str, Any]) -> tuple[Any, dict[str, Any]]:
    """Call the spec's constructor with its own keys and the ``options`` it takes.

    Returns (the result, the options it does not take); the caller decides whether those matter.
    A spec key that is also one of ``options`` is refused: the module's argument is the one place to set it.
    """
    arguments = {key: value for key, value in spec.items() if key != "_target_"}
    duplicated = sorted(set(arguments) & set(options))
    if duplicated:
        raise CommandError(
            f"{field} sets {', '.join(duplicated)}, which the module passes itself; set model.{duplicated[0]} instead"
        )
    constructor = spec_constructor(spec, field)
    taken, left = accepted_options(constructor, options)
    return constructor(**arguments, **taken), left


def target_of(function: Callable[..., Any]) -> str:
    """The ``_target_`` string that names ``function``."""
    return f"{function.__module__}.{function.__qualname__}"
