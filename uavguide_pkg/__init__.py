"""uavguide: drone-guided ground-vehicle navigation."""

import importlib
import sys
import types
from pathlib import Path

__version__ = "0.1.0"

# Repository root when installed in editable mode (models/, configs/ live there).
REPO_ROOT = Path(__file__).resolve().parent.parent

_PLOTLY_MODULE = "open3d.visualization.draw_plotly"
_PLOTLY_NAMES = ("get_plotly_fig", "draw_plotly", "draw_plotly_server")


def _defer_open3d_plotly() -> None:
    """Make ``import open3d`` skip plotly and dash until someone draws with them.

    ``open3d.visualization`` imports its plotly viewer eagerly, and with it plotly and
    dash: 0.5 s of the 1.2 s ``import open3d`` takes, in every process that imports it
    (each CLI command, each render process). uavguide never draws with plotly. Until
    Open3D is imported, a placeholder module stands in for the viewer; its three
    functions import the real one at their first call and hand over to it (the real
    functions then replace them in ``open3d.visualization``), so nothing is lost.
    """
    if "open3d" in sys.modules or _PLOTLY_MODULE in sys.modules:
        return
    placeholder = types.ModuleType(_PLOTLY_MODULE, "placeholder until first use (uavguide)")

    def real_module():
        if sys.modules.get(_PLOTLY_MODULE) is placeholder:
            del sys.modules[_PLOTLY_MODULE]
        module = importlib.import_module(_PLOTLY_MODULE)
        parent = sys.modules["open3d.visualization"]
        for name in _PLOTLY_NAMES:  # the import bound the module to the parent's name
            setattr(parent, name, getattr(module, name))
        return module

    def deferred(name):
        def call(*args, **kwargs):
            return getattr(real_module(), name)(*args, **kwargs)

        call.__name__ = call.__qualname__ = name
        call.__doc__ = f"open3d.visualization.{name}, imported at its first call (uavguide)."
        return call

    for name in _PLOTLY_NAMES:
        setattr(placeholder, name, deferred(name))
    sys.modules[_PLOTLY_MODULE] = placeholder


_defer_open3d_plotly()
