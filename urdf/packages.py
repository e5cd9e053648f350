"""Finding ROS-style packages without ROS: ``$(find NAME)`` and ``package://NAME/`` in xacro files.

Robot descriptions refer to their own files through a package's *share* folder. In a ROS
install, xacro asks the ament index (``ament_index_python``) where that is; a pip install has no
ament_index_python, but packages installed from PyPI that carry ROS data (example-robot-data and
the other cmeel wheels) lay out the same index under ``site-packages/cmeel.prefix``. A package
NAME is found at ``<prefix>/share/NAME`` for the first prefix of, in order: ``$AMENT_PREFIX_PATH``,
the ``cmeel.prefix`` folder of every site-packages directory on ``sys.path``, ``sys.prefix``; then
as a folder NAME (with a ``package.xml``) directly under an entry of ``$ROS_PACKAGE_PATH``.

:func:`resolving_packages` makes xacro use this for the duration of one expansion. The files it
reads are recorded by xacro and hashed by content, never by where they lie.
"""

from __future__ import annotations

import os
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

from oscarm.errors import InvalidValue, MissingFile

#: xacro keeps its state in module globals: one expansion at a time.
_XACRO_LOCK = threading.RLock()


def search_prefixes() -> list[Path]:
    """Install prefixes searched for ``share/NAME``, in order."""
    prefixes = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    for entry in sys.path:
        if entry.endswith("site-packages"):
            prefixes.append(Path(entry) / "cmeel.prefix")
    prefixes.append(Path(sys.prefix))
    return [p for p in dict.fromkeys(prefixes) if (p / "share").is_dir()]


def package_share(name: str) -> Path:
    """The share folder of package ``name``.

    Raises
    ------
    OscarmError
        If no prefix or package path holds it (the message lists where it looked).
    """
    if not name or "/" in name or name in (".", ".."):
        raise InvalidValue(f"{name!r} is not a package name")
    for prefix in search_prefixes():
        share = prefix / "share" / name
        if share.is_dir():
            return share.resolve()
    for entry in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep):
        candidate = Path(entry) / name
        if entry and (candidate / "package.xml").is_file():
            return candidate.resolve()
    where = ", ".join(str(p / "share") for p in search_prefixes())
    raise MissingFile(f"cannot find package {name!r} for $(find {name}) or package://{name}/ (looked in {where} "
                      "and $ROS_PACKAGE_PATH): install it (e.g. pip install example-robot-data) or set AMENT_PREFIX_PATH")


def resolve_package_url(url: str) -> str:
    """``package://NAME/rest`` as a file path; any other string unchanged."""
    if not url.startswith("package://"):
        return url
    name, _, rest = url[len("package://"):].partition("/")
    return str(package_share(name) / rest)


@contextmanager
def resolving_packages():
    """Within the block, xacro resolves ``$(find NAME)`` and ``package://NAME/`` include paths
    with :func:`package_share` (xacro itself would need ROS's ament index)."""
    import xacro
    import xacro.substitution_args as substitution_args

    with _XACRO_LOCK:
        find, absolute = substitution_args._eval_find, xacro.abs_filename_spec

        def find_share(name):
            return str(package_share(name))

        def abs_filename_spec(spec):
            return absolute(resolve_package_url(spec))

        substitution_args._eval_find, xacro.abs_filename_spec = find_share, abs_filename_spec
        try:
            yield
        finally:
            substitution_args._eval_find, xacro.abs_filename_spec = find, absolute
