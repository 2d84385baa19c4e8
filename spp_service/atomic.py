"""Writing a file so that readers see the old one or the whole new one, never half.

A Ctrl-C or a crash mid-write leaves the previous file in place (write to a
temporary file in the same folder, then ``os.replace``).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from spp_service.errors import ConfigError


def _mode_for(target: Path) -> int:
    """The existing file's permissions, else what ``open()`` would give (0666 & ~umask)."""
    with contextlib.suppress(OSError):
        return target.stat().st_mode & 0o7777
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_path(path: str | Path, what: str) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; when the block ends normally it
    replaces ``path`` (with the permissions a plain write would give), else it is removed.

    Raises:
        ConfigError: the folder does not exist or cannot be written (``what``
            names the file for the message, e.g. "the strategy table").
    """
    target = Path(path)
    try:
        fd, tmp_name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
        os.close(fd)
    except OSError as exc:
        raise ConfigError(f"cannot write {what} to {str(target)!r}: {exc}") from exc
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.chmod(tmp, _mode_for(target))
        os.replace(tmp, target)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"cannot write {what} to {str(target)!r}: {exc}") from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def check_writable(path: str | Path, what: str) -> None:
    """Fail early, before a long run, when ``path``'s folder cannot take the file.

    Raises:
        ConfigError: naming ``what``, the path and the folder.
    """
    folder = Path(path).parent
    if not folder.is_dir() or not os.access(folder, os.W_OK):
        raise ConfigError(
            f"cannot write {what} to {str(path)!r}: "
            f"folder {str(folder)!r} does not exist or is not writable"
        )
