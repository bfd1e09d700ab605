"""The package's import-time set-up (uavguide/__init__.py)."""

from __future__ import annotations

import subprocess
import sys
import textwrap


def _run(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_open3d_imports_without_plotly_until_its_viewer_is_used():
    out = _run(
        """
        import sys
        import numpy as np
        import uavguide
        import open3d as o3d
        print("before", "dash" in sys.modules, "plotly" in sys.modules)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.rand(5, 3)))
        fig = o3d.visualization.get_plotly_fig([cloud])
        print("after", "dash" in sys.modules, type(fig).__name__)
        real = sys.modules["open3d.visualization.draw_plotly"]
        print("bound", all(getattr(o3d.visualization, n) is getattr(real, n)
                           for n in ("get_plotly_fig", "draw_plotly", "draw_plotly_server")))
        """
    )
    assert out.splitlines() == ["before False False", "after True Figure", "bound True"]
