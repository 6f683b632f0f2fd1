"""Extension points: the built-in critics, controllers and samplers, plus those other installed
packages declare as entry points (as python-can merges its interfaces with ``can.interface``
entry points, and Nav2 loads its critics as plugins).

A package adds to the project by declaring, in its own ``pyproject.toml``::

    [project.entry-points."cfu.critics"]
    prefer_slow = "my_package.critics:PreferSlow"        # a CriticBase subclass

    [project.entry-points."cfu.controllers"]
    arcs-mppi = "my_package.controllers:ARCS_MPPI"        # a ControllerSpec

    [project.entry-points."cfu.samplers"]
    arcs = "my_package.samplers:ConstantArcs"             # f(vehicle) -> a policy sampler

After ``pip install my_package`` the names work in the YAML (``control.controller``,
``control.mpc.cost.critics``) like the built-in ones; no project file changes. The entry point's
name is the name in the YAML. A name that is taken by a built-in (or by another package) is
refused; a plugin that fails to import is reported when its name is asked for, with its error.
"""

from __future__ import annotations

import logging
from functools import cache
from importlib.metadata import entry_points

__all__ = ["GROUPS", "PluginError", "plugins", "merged", "refresh"]

log = logging.getLogger(__name__)

#: The entry-point groups the project reads.
GROUPS = ("cfu.critics", "cfu.controllers", "cfu.samplers")


class PluginError(ValueError):
    """A plugin that cannot be used (it does not import, or its name is taken)."""


@cache
def _declared(group: str) -> tuple:
    return tuple(entry_points(group=group))


def plugins(group: str) -> dict[str, object]:
    """``{name: object or PluginError}`` of the entry points in ``group`` (each loaded once)."""
    return {ep.name: _load(group, ep.name, ep.value) for ep in _declared(group)}


@cache
def _load(group: str, name: str, value: str):
    from importlib.metadata import EntryPoint

    try:
        return EntryPoint(name, value, group).load()
    except Exception as exc:  # noqa: BLE001 - reported when the name is used, never at import
        log.warning("plugin %s %r (%s) does not load: %s", group, name, value, exc)
        return PluginError(f"{group} plugin {name!r} ({value}) does not load: {type(exc).__name__}: {exc}")


def merged(group: str, builtins: dict) -> dict:
    """``builtins`` with the plugins of ``group`` added (a plugin that shadows a built-in is refused)."""
    out = dict(builtins)
    for name, obj in plugins(group).items():
        if name in builtins:
            out[name] = PluginError(f"{group} plugin {name!r} is refused: the name is a built-in")
        else:
            out[name] = obj
    return out


def refresh() -> None:
    """Forget what was discovered (after installing a package into a running interpreter: tests)."""
    _declared.cache_clear()
    _load.cache_clear()
