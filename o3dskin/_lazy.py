"""Imports deferred until used: Open3D without its plotly viewer's Dash and plotly, and stand-ins for modules an
import chain pulls in that nothing here uses.

``import open3d`` imports Dash (web-app framework of ``o3d.visualization.draw_plotly``) and plotly unconditionally
(~0.3-0.6 s, more than a third of Open3D's import), for a viewer o3dskin never opens. Every module of o3dskin gets
Open3D through :func:`open3d`, which imports it with those two deferred: their names resolve to the real packages on
first use (the plotly viewer still works), and any later ``import dash`` or ``import plotly`` gets the real package.
"""
from __future__ import annotations

import sys
import types


class _Deferred(types.ModuleType):
    """A stand-in for module ``module`` (or, with ``attr``, for that attribute of it) which an import chain pulls
    in and nothing here uses: the real one is imported the first time anything of it is used (so nothing breaks, it
    only costs then). :func:`_install` puts module stand-ins in place, :func:`_withdraw` takes them out."""

    def __init__(self, module: str, attr: str | None = None):
        super().__init__(module if attr is None else f"{module}.{attr}")
        self._module, self._attr = module, attr

    def _target(self):
        import importlib

        if self._attr is None:
            _withdraw([self])  # (so that the import below finds the real module)
            return importlib.import_module(self._module)
        return getattr(importlib.import_module(self._module), self._attr)

    def __getattr__(self, attr):
        if attr.startswith("__"):  # (probes such as __path__ or __file__: a stand-in has none)
            raise AttributeError(attr)
        return getattr(self._target(), attr)

    def __call__(self, *args, **kwargs):
        return self._target()(*args, **kwargs)


def _install(stubs: list) -> list:
    """Module stand-ins into ``sys.modules`` (and onto their parent module, as an import would); returns them."""
    for stub in stubs:
        sys.modules[stub.__name__] = stub
        parent, _, attr = stub.__name__.rpartition(".")
        if parent in sys.modules:
            setattr(sys.modules[parent], attr, stub)
    return stubs


def _withdraw(stubs: list, keep_attributes: bool = False) -> None:
    """Stand-ins out of ``sys.modules`` and their parent: a later import gets the real module (references already
    taken to a stand-in keep working through it). ``keep_attributes``: left as attributes of their parent (a
    submodule its package's namespace carries, such as ``scipy.spatial.transform``: the attribute then resolves to
    the real module on first use)."""
    for stub in stubs:
        if sys.modules.get(stub.__name__) is stub:
            del sys.modules[stub.__name__]
        parent, _, attr = stub.__name__.rpartition(".")
        if not keep_attributes and parent in sys.modules and vars(sys.modules[parent]).get(attr) is stub:
            delattr(sys.modules[parent], attr)


def open3d():
    """The ``open3d`` module, imported (the first time) with Dash and plotly deferred; ImportError if it is not
    installed."""
    mod = sys.modules.get("open3d")
    if mod is None:
        import_open3d_deferring_dash()
        import open3d as mod
    return mod


def import_open3d_deferring_dash() -> None:
    """Import Open3D with its plotly viewer's imports (Dash, plotly) deferred.

    ``import open3d`` imports Dash (web-app framework of ``o3d.visualization.draw_plotly``) and plotly
    unconditionally (~0.3-0.6 s together), for a viewer o3dskin never opens. While Open3D imports, ``dash`` and
    ``plotly.graph_objects`` are stand-ins whose names (``html``, ``dcc``, ``Dash``; any of plotly's figure
    classes) resolve to the real packages on first use; the stand-ins are then removed, so any later ``import
    dash`` or ``import plotly`` gets the real package.
    """
    if any(m in sys.modules for m in ("open3d", "dash", "plotly")):
        return
    dash = types.ModuleType("dash")  # (a plain module: ``from dash import html`` must not import Dash)
    dash.html, dash.dcc, dash.Dash = _Deferred("dash", "html"), _Deferred("dash", "dcc"), _Deferred("dash", "Dash")
    plotly = types.ModuleType("plotly")
    sys.modules.update(dash=dash, plotly=plotly)
    stubs = _install([_Deferred("plotly.graph_objects")])
    try:
        import open3d  # noqa: F401
    except ImportError:
        pass  # (raised again by :func:`open3d`, or reported by the command that needs it)
    finally:
        _withdraw(stubs)
        for name, stub in (("dash", dash), ("plotly", plotly)):
            if sys.modules.get(name) is stub:
                del sys.modules[name]
