"""Where the user's PX4 SITL build is, and whether it can be flown.

A PX4 SITL build is the ``build/px4_sitl_default`` folder of the user's own PX4 checkout:
``bin/px4`` (with its ``px4-*`` links and ``px4-alias.sh``) and ``etc/`` (the startup scripts and
airframes) are all it needs at run time. It is looked for, first to last:

1. an explicit folder (``--px4-build DIR``);
2. the environment variable ``FLOWDRONE_PX4_BUILD``;
3. ``~/PX4-Autopilot/build/px4_sitl_default``: where PX4's documentation clones and builds it.

Each check says what is wrong in words a user can act on; nothing here starts PX4.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

ENV_VAR = "FLOWDRONE_PX4_BUILD"
DEFAULT_BUILD = Path("~/PX4-Autopilot/build/px4_sitl_default")
SIH_AIRFRAME = "10040_sihsim_quadx"  # PX4's SIH quad-X (SYS_AUTOSTART 10040)
BRIDGE_AIRFRAME_FILE = "10016_none_iris"  # a quad-X flown by an external simulator (simulator_mavlink)
HOW_TO_BUILD = (
    "build PX4 v1.15's px4_sitl_default target as PX4's developer guide describes (Building PX4 "
    f"Software), then name its build/px4_sitl_default folder with --px4-build DIR or {ENV_VAR}=DIR, or "
    f"build it in {DEFAULT_BUILD}"
)


class Px4BuildError(RuntimeError):
    """No usable PX4 SITL build: the message says where it looked and what is missing."""


@dataclass(frozen=True)
class Px4Build:
    """A PX4 SITL build folder that has what a headless SIH flight needs."""

    root: Path
    source: str  # how it was found: "--px4-build", the environment variable, or "default folder"
    version: str  # the git tag it was built from where the build says it ("v1.15.2"), else "unknown"

    @property
    def px4(self) -> Path:
        return self.root / "bin" / "px4"

    @property
    def etc(self) -> Path:
        return self.root / "etc"

    @property
    def is_v1_15(self) -> bool:
        return self.version.startswith("v1.15")


def candidate(explicit: Path | str | None = None, environ: dict[str, str] | None = None) -> tuple[Path, str]:
    """The folder to use and how it was chosen (not checked)."""
    env = os.environ if environ is None else environ
    if explicit is not None and str(explicit) != "":
        return Path(explicit).expanduser(), "--px4-build"
    if env.get(ENV_VAR):
        return Path(env[ENV_VAR]).expanduser(), ENV_VAR
    return DEFAULT_BUILD.expanduser(), "default folder"


def find_build(explicit: Path | str | None = None, environ: dict[str, str] | None = None) -> Px4Build:
    """The PX4 SITL build to fly, or :class:`Px4BuildError` saying why there is none."""
    root, source = candidate(explicit, environ)
    where = f"{root} ({source})"
    if not root.exists():
        raise Px4BuildError(f"no PX4 SITL build at {where}: {HOW_TO_BUILD}")
    if not root.is_dir():
        raise Px4BuildError(f"{where} is not a folder: {HOW_TO_BUILD}")
    px4 = root / "bin" / "px4"
    if not px4.is_file():
        raise Px4BuildError(f"{where} has no bin/px4: is it a PX4 build folder (build/px4_sitl_default)?")
    if not os.access(px4, os.X_OK):
        raise Px4BuildError(f"{px4} is not executable (chmod +x, or rebuild)")
    with px4.open("rb") as f:
        if f.read(4) != b"\x7fELF":
            raise Px4BuildError(f"{px4} is not a program for this machine (no ELF header)")
    rcs = root / "etc" / "init.d-posix" / "rcS"
    if not rcs.is_file():
        raise Px4BuildError(f"{where} has no etc/init.d-posix/rcS: not a SITL (posix) build, or incomplete")
    for airframe, what in (
        (SIH_AIRFRAME, "SIH quad-X airframe (--px4-physics sih)"),
        (BRIDGE_AIRFRAME_FILE, "generic quad-X airframe for an external simulator (FlowDrone's bridge)"),
    ):
        if not (root / "etc" / "init.d-posix" / "airframes" / airframe).is_file():
            raise Px4BuildError(
                f"{where} has no {what} (etc/init.d-posix/airframes/{airframe}): build px4_sitl_default "
                "of PX4 v1.15"
            )
    if not (root / "bin" / "px4-shutdown").exists():
        raise Px4BuildError(f"{where} has no bin/px4-shutdown: the bin/ folder is incomplete (copy it whole)")
    return Px4Build(root=root, source=source, version=read_version(root))


_TAG = re.compile(r'#define PX4_GIT_TAG_STR "([^"]*)"')


def read_version(root: Path) -> str:
    """The git tag the build says it was made from (``build_git_version.h``), else "unknown" (a copied
    runtime, bin/ and etc/ only, does not say)."""
    header = root / "src" / "lib" / "version" / "build_git_version.h"
    try:
        match = _TAG.search(header.read_text(encoding="utf-8", errors="replace"))
    except OSError:
        return "unknown"
    return match.group(1) if match else "unknown"
