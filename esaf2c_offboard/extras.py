"""Optional dependencies: import one where it is used, or say in one line which extra to install.

The app installs lean (numpy, scipy, pymavlink, mavsdk, tomli-w); plots, the study and the log readers need
the ``study`` extra. A command that needs an extra catches :class:`MissingExtra` and exits 2 with its message.
"""

from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType

#: extra -> the modules it brings (import names), as ``[project.optional-dependencies]`` declares them
EXTRAS: dict[str, tuple[str, ...]] = {
    "study": ("dask", "distributed", "matplotlib", "tqdm", "pyulog", "cmaes"),
}


class MissingExtra(ImportError):
    """A module of an extra is not installed; the message is the one line to show (it names the extra)."""


def install_hint(extra: str) -> str:
    """The pip command that installs ``extra``."""
    return f"pip install 'esaf2c-offboard[{extra}]'"


def require(module: str, extra: str) -> ModuleType:
    """``module`` imported, or :class:`MissingExtra` naming ``extra`` when it is not installed."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingExtra(f"{module} is not installed; it comes with the [{extra}] extra: "
                           f"{install_hint(extra)}") from exc


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ImportError:
        return False


def require_extra(extra: str, needed_by: str) -> None:
    """Check, without importing them, that every module of ``extra`` is installed; else :class:`MissingExtra`.

    ``needed_by`` names the command in the message (e.g. ``"esaf2c-study"``). Decision: the check looks the
    modules up (``importlib.util.find_spec``) rather than importing them, so a command fails before it works,
    not after, and pays no import cost for it.
    """
    missing = [m for m in EXTRAS[extra] if not _installed(m)]
    if missing:
        raise MissingExtra(f"{needed_by} needs the [{extra}] extra ({', '.join(missing)} not installed): "
                           f"{install_hint(extra)}")
