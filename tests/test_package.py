"""The package imports cleanly: no side effects on third-party packages."""

from __future__ import annotations

import subprocess
import sys
import textwrap


def _run(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_importing_uavguide_imports_no_third_party_package():
    out = _run(
        """
        import sys
        before = set(sys.modules)
        import uavguide
        new = sorted(m.split(".")[0] for m in set(sys.modules) - before)
        print(sorted(set(new) - {"uavguide"}))
        """
    )
    assert out == "[]"
