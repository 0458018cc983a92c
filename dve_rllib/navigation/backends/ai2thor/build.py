"""AI2-THOR's Unity build, found on disk only; ai2thor imported on demand.

``find_build`` looks for ``local_executable_path`` or a release directory
with its ``metadata.json`` and raises ``MissingBuildError`` saying what is
missing (ai2thor itself would ask the network); ``import_ai2thor`` says how
to install ai2thor.
"""

from __future__ import annotations

import importlib.util
import os
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = [
    "INSTALL_HINT",
    "MissingBuildError",
    "ai2thor_controller",
    "ai2thor_installed",
    "find_build",
    "import_ai2thor",
    "releases_dir",
]

INSTALL_HINT = 'pip install -e ".[thor]"'


class MissingBuildError(RuntimeError):
    """No AI2-THOR build on this machine (see ``find_build``)."""


def releases_dir() -> Path:
    """Where ai2thor keeps its builds: ``~/.ai2thor/releases`` (``~`` from $HOME, as ai2thor)."""
    return Path(os.path.expanduser("~")) / ".ai2thor" / "releases"


def _installed_commit_id() -> str | None:
    """The build commit the installed ai2thor package asks for, None if it is not installed."""
    try:  # ai2thor is optional (the .[thor] extra): imported where used, in this file
        from ai2thor import _builds
    except ImportError:
        return None
    return getattr(_builds, "COMMIT_ID", None)


def ai2thor_installed() -> bool:

    try:
        return importlib.util.find_spec("ai2thor") is not None
    except (ImportError, ValueError):
        return False


def _release_dirs(platform: str, releases: Path) -> dict[str, Path]:
    """commit -> directory of the complete ``thor-<platform>-<commit>`` releases."""
    prefix = f"thor-{platform}-"
    if not releases.is_dir():
        return {}
    return {
        path.name[len(prefix) :]: path
        for path in releases.iterdir()
        if path.name.startswith(prefix)
        and len(path.name) > len(prefix)
        and path.is_dir()
        and (path / "metadata.json").is_file()
    }


def _missing_build_message(config: Mapping[str, Any], problem: str) -> str:
    platform = config["platform"]
    commit = config["commit_id"] or "<commit>"
    releases = releases_dir()
    release = f"thor-{platform}-{commit}"
    download = (
        'python -c "import ai2thor.controller, ai2thor.platform; ai2thor.controller.Controller('
        f'platform=ai2thor.platform.{platform}, download_only=True)"'
    )
    return (
        f"AI2-THOR cannot start: {problem}.\n"
        "(ai2thor would otherwise ask the network for the build and, offline, fail with a "
        "misleading 'Invalid commit_id ... no build exists'.)\n"
        "Provide the Unity build in one of two ways:\n"
        f"  1. a release directory {release}/ with its metadata.json under "
        f"~/.ai2thor/releases ({releases}): run {download} on a machine with network access "
        f"and the same ai2thor version, then copy its ~/.ai2thor/releases/{release} here;\n"
        "  2. or the config key local_executable_path: the path of an AI2-THOR executable "
        f"(in a release, {release}/{release})."
    )


def find_build(config: Mapping[str, Any]) -> dict[str, Any]:
    """The Controller's build arguments, from what is on disk; MissingBuildError if none is.

    ``config`` is the backend's resolved config (its keys ``platform``,
    ``x_display``, ``commit_id`` and ``local_executable_path`` are read).

    Returns ``{"local_executable_path": path}`` or ``{"platform": name,
    "commit_id": commit}`` (a commit passed to ai2thor so that its
    ``find_build`` finds the directory without the network). Never uses the
    network; ValueError for Linux64 without an X display.
    """
    executable = config["local_executable_path"]
    if executable is not None:
        path = Path(os.path.expanduser(str(executable)))
        if not path.is_file() or not os.access(path, os.X_OK):
            state = "is not executable" if path.is_file() else "does not exist"
            raise MissingBuildError(
                _missing_build_message(config, f"local_executable_path {str(executable)!r} {state}")
            )
        return {"local_executable_path": str(path)}
    platform = config["platform"]
    if platform == "Linux64" and not (config["x_display"] or os.environ.get("DISPLAY")):
        raise ValueError(
            "platform 'Linux64' renders through an X display, but x_display is None and "
            "$DISPLAY is unset; set x_display (e.g. ':0') or use platform 'CloudRendering'"
        )
    releases = releases_dir()
    found = _release_dirs(platform, releases)
    pinned = config["commit_id"]
    if pinned is not None:
        if pinned in found:
            return {"platform": platform, "commit_id": pinned}
        problem = (
            f"no release directory thor-{platform}-{pinned} with a metadata.json under "
            f"{releases} (commit_id {pinned!r} is pinned; present for platform {platform!r}: "
            f"{sorted(found) or 'none'})"
        )
        raise MissingBuildError(_missing_build_message(config, problem))
    if not found:
        problem = (
            f"no release directory thor-{platform}-<commit> with a metadata.json under "
            f"{releases} for platform {platform!r}"
        )
        raise MissingBuildError(_missing_build_message(config, problem))
    installed = _installed_commit_id()
    if installed in found:
        return {"platform": platform, "commit_id": installed}
    newest = max(found, key=lambda commit: found[commit].stat().st_mtime)
    if installed is not None:
        warnings.warn(
            f"the installed ai2thor asks for build {installed}, which is not under {releases}; "
            f"using the build of commit {newest} there instead (pin commit_id to choose)",
            stacklevel=3,
        )
    return {"platform": platform, "commit_id": newest}


def import_ai2thor():
    try:
        import ai2thor.controller
        import ai2thor.platform
    except ImportError as error:
        raise ImportError(
            f"backend 'ai2thor' needs the ai2thor package (AI2-THOR 5.0.0), which cannot be "
            f"imported ({error}); install it with {INSTALL_HINT} in the dve_rllib checkout "
            "(or pass controller_factory)"
        ) from None
    return ai2thor.controller, ai2thor.platform


def ai2thor_controller(**kwargs):
    """ai2thor's Controller, with ``platform`` given by name."""
    controller_module, platform_module = import_ai2thor()
    name = kwargs.pop("platform", None)
    if name is not None:
        kwargs["platform"] = getattr(platform_module, name)
    return controller_module.Controller(**kwargs)
