"""Adapter registry: a decorator registers, ``get_adapter`` / ``list_adapters`` discover.

Adapters also arrive through the ``importlib.metadata`` entry-point group ``patchwrap.adapters``
(name = adapter name, value = ``module:Class``), loaded lazily the first time the registry is
read. patchwrap's own adapters are declared the same way in its ``pyproject.toml``. A plugin that
fails to import is reported under its entry-point name (``plugin_errors()`` and a warning) and
never hides the others.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any, TypeVar

__all__ = ["ENTRY_POINT_GROUP", "register_adapter", "get_adapter", "list_adapters", "plugin_errors", "reload_plugins",
           "import_object"]

ENTRY_POINT_GROUP = "patchwrap.adapters"

T = TypeVar("T")

_registry: dict[str, Any] = {}
_entry_points: dict[str, Any] = {}
_errors: dict[str, str] = {}
_scanned = False


def register_adapter(name: str) -> Callable[[T], T]:
    """Class decorator: make an adapter available as ``get_adapter(name)``.

    Registering the same object twice is harmless; a different object under a taken name raises.
    """
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"adapter name must be an identifier-like string, got {name!r}")

    def decorate(obj: T) -> T:
        _add(name, obj)
        return obj

    return decorate


def _add(name: str, obj: Any) -> None:
    known = _registry.get(name)
    if known is not None and known is not obj:
        raise ValueError(f"adapter name {name!r} is taken by {_qualname(known)}; cannot register {_qualname(obj)}")
    _registry[name] = obj


def _qualname(obj: Any) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


def _scan() -> None:
    global _scanned
    if _scanned:
        return
    _scanned = True
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        _entry_points.setdefault(ep.name, ep)


def _load(name: str) -> Any:
    ep = _entry_points.get(name)
    if ep is None:
        return None
    try:
        obj = ep.load()
    except Exception as exc:  # a broken plugin must not hide the others
        _errors[name] = f"{type(exc).__name__}: {exc}"
        warnings.warn(f"patchwrap adapter plugin {name!r} ({ep.value}) failed to load: {_errors[name]}",
                      RuntimeWarning, stacklevel=3)
        del _entry_points[name]
        return None
    del _entry_points[name]
    _add(name, obj)
    return obj


def get_adapter(name: str) -> Any:
    """The adapter class registered under ``name`` (built-in, decorated, or from an entry point)."""
    _scan()
    if name in _registry:
        return _registry[name]
    if _load(name) is not None:
        return _registry[name]
    if name in _errors:
        raise ValueError(f"adapter {name!r} failed to load: {_errors[name]}")
    raise ValueError(f"unknown adapter {name!r}; available: {', '.join(list_adapters()) or 'none'}")


def list_adapters() -> list[str]:
    """Names of the adapters that load, sorted (plugins that fail are in ``plugin_errors()``)."""
    _scan()
    for name in list(_entry_points):
        if name not in _registry:
            _load(name)
    return sorted(_registry)


def plugin_errors() -> dict[str, str]:
    """Entry-point name -> error, for every plugin that failed to import."""
    return dict(_errors)


def reload_plugins() -> None:
    """Scan the entry points again (after installing a plugin at run time); loaded adapters stay."""
    global _scanned
    _scanned = False
    _entry_points.clear()
    _errors.clear()
    _scan()


def import_object(spec: str, what: str = "factory") -> Any:
    """The object named by ``module:attr`` (``attr`` may be dotted), the entry-point syntax; ``what`` names
    the option in errors."""
    import importlib

    if not isinstance(spec, str) or ":" not in spec:
        raise ValueError(f"{what} must be 'module:factory' (a callable, e.g. patchwrap.synthetic:distance_oracle), got {spec!r}")
    module_name, attr = spec.split(":", 1)
    try:
        obj = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"{what}: cannot import module {module_name!r}: {exc}") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"{what}: {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj
