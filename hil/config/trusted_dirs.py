"""Directories trusted only if they are ours: an OpenSSH-StrictModes-like check.

A Unix socket or a session file is only as trustworthy as the directories above it: whoever can
write to the directory can rename our socket away and bind a fake one (the clinician's ``estop``
then reaches an impostor), or swap a session file. So before the service binds its control
socket or writes a session, every directory from the target up to ``/`` is checked
(:func:`check_trusted_dir`):

* it is a real directory (the target itself is not a symlink; parents are taken after
  resolving symlinks, so a symlinked parent is judged by what it points to);
* it is owned by root or by the effective user of this process;
* it is not group- or world-writable, with two exceptions: a parent with the sticky bit
  (``/tmp``: others cannot rename or remove what is ours in it), and, for the target only, group
  write when its group is the one we were told to share it with (``control.group``).

A failure is an :class:`~hil.errors.InitializationError` that names the directory, its owner and
mode, and what to do.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from hil.errors import InitializationError


def _describe(st: os.stat_result) -> str:
    try:
        import pwd

        owner = pwd.getpwuid(st.st_uid).pw_name
    except (KeyError, ImportError):
        owner = str(st.st_uid)
    return f"owner {owner} (uid {st.st_uid}), mode {stat.S_IMODE(st.st_mode):04o}"


def check_trusted_dir(path: str | Path, *, what: str = "directory", group_gid: int | None = None) -> Path:
    """Check that ``path`` and every directory above it can only be changed by us or root.

    Args:
        path: The directory (it must exist).
        what: What it is for, for the error message ("control socket directory", ...).
        group_gid: A group allowed to write to ``path`` itself (the socket's group), or None.

    Returns:
        ``path`` resolved.

    Raises:
        InitializationError: Missing, not a directory, a symlink, owned by someone else, or
            writable by others (see the module docstring).
    """
    p = Path(path)
    uid = os.geteuid()
    try:
        lst = os.lstat(p)
    except FileNotFoundError:
        raise InitializationError(f"{what} {p} does not exist") from None
    except OSError as err:
        raise InitializationError(f"{what} {p}: {err.strerror or err}") from None
    if stat.S_ISLNK(lst.st_mode):
        raise InitializationError(f"{what} {p} is a symlink; refusing it (use the real path)")
    if not stat.S_ISDIR(lst.st_mode):
        raise InitializationError(f"{what} {p} is not a directory")
    real = p.resolve()
    first = True
    for d in (real, *real.parents):
        st = os.stat(d)
        mode = stat.S_IMODE(st.st_mode)
        if st.st_uid not in (0, uid):
            raise InitializationError(
                f"{what} {p}: {d} belongs to another user ({_describe(st)}); anyone owning it can replace "
                f"what is inside. Remove it, or choose a path in a directory of your own"
            )
        writable_by_others = mode & 0o002 or (
            mode & 0o020 and not (first and group_gid is not None and st.st_gid == group_gid)
        )
        if writable_by_others and not (not first and mode & stat.S_ISVTX):
            raise InitializationError(
                f"{what} {p}: {d} is writable by others ({_describe(st)}); run 'chmod go-w {d}' or choose "
                f"another path"
            )
        first = False
    return real


def ensure_private_dir(
    path: str | Path, *, what: str = "directory", mode: int = 0o700, group_gid: int | None = None
) -> Path:
    """Create ``path`` (and missing parents, mode 0700) if needed, then :func:`check_trusted_dir`.

    A directory this call creates gets ``mode`` and, with ``group_gid``, that group. An existing
    one is never chmod'ed: if it is not ours it is refused, not repaired.

    Raises:
        InitializationError: It cannot be created, or it fails the check.
    """
    p = Path(path)
    if not os.path.lexists(p):
        try:
            p.mkdir(parents=True, mode=0o700)
            os.chmod(p, mode)
            if group_gid is not None:
                os.chown(p, -1, group_gid)
        except FileExistsError:
            pass  # raced with someone: the check below judges what is there
        except OSError as err:
            raise InitializationError(f"cannot create {what} {p}: {err.strerror or err}") from err
    return check_trusted_dir(p, what=what, group_gid=group_gid)


__all__ = ["check_trusted_dir", "ensure_private_dir"]
