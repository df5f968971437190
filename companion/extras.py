"""The `desktop` extra (pyproject.toml): MAVSDK for `uam rehearse`'s watching ground station, matplotlib for the
PNG plots of `uam review --out` and `uam paper --out`. The Pi installs the package without it (deploy/install.sh),
so a desktop job asks here, before it starts anything, whether what it is about to use can be imported."""

from __future__ import annotations

import importlib.util
import sys

EXTRA = "desktop"
INSTALL = f"pip install 'uam-contact[{EXTRA}]'"
PACKAGES = {"mavsdk": "MAVSDK", "matplotlib": "matplotlib"}  # the extra's modules and the names users know them by


def importable(module: str) -> bool:
    """Whether `import module` would find it, without importing it (find_spec; None in sys.modules: blocked)."""
    if module in sys.modules:
        return sys.modules[module] is not None
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def missing(module: str, needed_by: str, otherwise: str) -> str | None:
    """None when `module` (one of PACKAGES) is importable, else the one-line refusal: `needed_by` needs it, from
    the desktop extra, how to install that, then `otherwise` in parentheses (what works without it)."""
    if importable(module):
        return None
    return f"{needed_by} needs {PACKAGES[module]}, from the {EXTRA} extra: {INSTALL} ({otherwise})"
