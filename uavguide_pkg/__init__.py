"""uavguide: drone-guided ground-vehicle navigation."""

from pathlib import Path

__version__ = "0.1.0"

# Repository root when installed in editable mode (models/, configs/ live there).
REPO_ROOT = Path(__file__).resolve().parent.parent
