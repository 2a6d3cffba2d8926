"""The names of the controller kinds: the ``aero_rt.kinds`` entry-point group.

Each entry point names a kind and the module that designs it (the paper's ``dnrc``,
the ``lqri`` and ``pid`` baselines, and whatever another installed distribution
declares). Only the names are read here, so the config can check ``[design] method``
without loading a controller; :mod:`aero_rt.controllers.kinds` loads the modules.
"""

from __future__ import annotations

from importlib.metadata import entry_points

__all__ = ["DEFAULT_KIND", "GROUP", "kind_names"]

GROUP = "aero_rt.kinds"

#: the paper's controller: listed first, the default of ``[design] method``
DEFAULT_KIND = "dnrc"


def kind_names() -> tuple[str, ...]:
    """The registered kinds: :data:`DEFAULT_KIND` first, then the others by name."""
    names = {ep.name for ep in entry_points(group=GROUP)}
    return tuple(sorted(names, key=lambda n: (n != DEFAULT_KIND, n)))
