"""Adapter registry: a decorator registers, ``get_adapter`` / ``list_adapters`` discover.

Adapters also arrive through the ``importlib.metadata`` entry-point group ``patchwrap.adapters``
(name = adapter name, value = ``module:Class``), loaded lazily the first time the registry is
read. patchwrap's own adapters are known to this module (``BUILTIN_ADAPTERS``), so they resolve from
a source checkout without install metadata; each is imported only when it is asked for, and takes its
``name`` from that table (``builtin_name``), the one place it is written. A plugin
that fails to import is reported under its entry-point name (``plugin_errors()`` and a warning) and
never hides the others. Every read and write holds one lock: threads may plan and predict at once.
"""

from __future__ import annotations

import importlib
import threading
import warnings
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any, Optional, TypeVar

__all__ = ["ENTRY_POINT_GROUP", "BUILTIN_ADAPTERS", "builtin_name", "register_adapter", "get_adapter", "list_adapters",
           "plugin_errors", "reload_plugins", "import_object"]

ENTRY_POINT_GROUP = "patchwrap.adapters"

#: patchwrap's own adapters: name -> ``module:Class``, imported on first use (no entry point needed).
#: Each class takes its ``name`` from here (``builtin_name``).
BUILTIN_ADAPTERS = {
    "callable": "patchwrap.model.adapter:CallableAdapter",
    "metric3d": "patchwrap.adapters.metric3d:Metric3DAdapter",
    "unidepth": "patchwrap.adapters.unidepth:UniDepthAdapter",
    "newcrfs": "patchwrap.adapters.newcrfs:NeWCRFsAdapter",
    "dpt": "patchwrap.adapters.dpt:DPTAdapter",
    "depth_anything_v2": "patchwrap.adapters.depth_anything_v2:DepthAnythingV2Adapter",
    "hf": "patchwrap.adapters.hf:HFDepthAdapter",
    "baseline": "patchwrap.adapters.baseline:BaselineAdapter",
}

_BUILTIN_NAMES = {spec: name for name, spec in BUILTIN_ADAPTERS.items()}

T = TypeVar("T")

_registry: dict[str, Any] = {}
_entry_points: dict[str, Any] = {}
_errors: dict[str, str] = {}
_scanned = False
_lock = threading.RLock()


def builtin_name(cls: type) -> Optional[str]:
    """The name ``BUILTIN_ADAPTERS`` gives the class ``cls``; None for every other class."""
    return _BUILTIN_NAMES.get(f"{cls.__module__}:{cls.__qualname__}")


def register_adapter(name: str) -> Callable[[T], T]:
    """Class decorator: make an adapter available as ``get_adapter(name)``.

    Registering the same object twice is harmless; a different object under a taken name raises.
    """
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"adapter name must be an identifier-like string, got {name!r}")

    def decorate(obj: T) -> T:
        with _lock:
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
    with _lock:
        if _scanned:
            return
        _scanned = True
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            _entry_points.setdefault(ep.name, ep)


# Modules are imported outside the lock (an adapter module's decorator takes it while Python holds that
# module's import lock; holding both in the other order in another thread would deadlock).


def _load_builtin(name: str) -> Any:
    module_name, _, attr = BUILTIN_ADAPTERS[name].partition(":")
    obj = getattr(importlib.import_module(module_name), attr)
    with _lock:
        _add(name, obj)
    return obj


def _load(name: str) -> Any:
    with _lock:
        ep = _entry_points.get(name)
    if ep is None:
        return None
    try:
        obj = ep.load()
    except Exception as exc:  # a broken plugin must not hide the others
        with _lock:
            _errors[name] = f"{type(exc).__name__}: {exc}"
            _entry_points.pop(name, None)
        warnings.warn(f"patchwrap adapter plugin {name!r} ({ep.value}) failed to load: {_errors[name]}",
                      RuntimeWarning, stacklevel=3)
        return None
    with _lock:
        _entry_points.pop(name, None)
        _add(name, obj)
    return obj


def get_adapter(name: str) -> Any:
    """The adapter class registered under ``name`` (built-in, decorated, or from an entry point)."""
    _scan()
    with _lock:
        if name in _registry:
            return _registry[name]
    if name in BUILTIN_ADAPTERS:
        return _load_builtin(name)
    if _load(name) is not None:
        with _lock:
            return _registry[name]
    with _lock:
        error = _errors.get(name)
    if error is not None:
        raise ValueError(f"adapter {name!r} failed to load: {error}")
    raise ValueError(f"unknown adapter {name!r}; available: {', '.join(list_adapters()) or 'none'}")


def list_adapters() -> list[str]:
    """Names of the adapters that load, sorted (plugins that fail are in ``plugin_errors()``)."""
    _scan()
    for name in BUILTIN_ADAPTERS:
        get_adapter(name)
    with _lock:
        pending = [name for name in _entry_points if name not in _registry]
    for name in pending:
        _load(name)
    with _lock:
        return sorted(_registry)


def plugin_errors() -> dict[str, str]:
    """Entry-point name -> error, for every plugin that failed to import."""
    with _lock:
        return dict(_errors)


def reload_plugins() -> None:
    """Scan the entry points again (after installing a plugin at run time); loaded adapters stay."""
    global _scanned
    with _lock:
        _scanned = False
        _entry_points.clear()
        _errors.clear()
    _scan()


def import_object(spec: str, what: str = "factory") -> Any:
    """The object named by ``module:attr`` (``attr`` may be dotted), the entry-point syntax; ``what`` names
    the option in errors."""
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
