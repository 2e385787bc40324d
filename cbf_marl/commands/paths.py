"""Output paths checked before any work: one line naming the flag, never a traceback after the
first batch was simulated (issue 20 item 3).

:func:`check_output_dir` (``table --out``, ``train --out``, ``figures --out``, ``falsify
--out``) and :func:`check_output_file` (``bench --json``, ``animate --out``, ``demo --out``)
create nothing: they find the nearest existing ancestor of the path, require it to be a
directory, and write and remove one probe file there (so a read-only file system or a missing
permission is found too). The error is a ValueError (the CLI prints it as one line, exit 2).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _nearest_existing(path: Path) -> Path:
    q = path
    while not os.path.lexists(q):
        if q.parent == q:
            break
        q = q.parent
    return q


def _probe(directory: Path, flag: str, shown: str) -> None:
    try:
        fd, name = tempfile.mkstemp(prefix=".cbf_marl_probe_", dir=directory)
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ValueError(f"{flag} {shown}: cannot write in {directory} ({reason})") from None
    os.close(fd)
    os.unlink(name)


def _check_ancestor(path: Path, flag: str, shown: str) -> None:
    anc = _nearest_existing(path.parent if path.parent != path else path)
    if not anc.is_dir():
        raise ValueError(f"{flag} {shown}: lies under {anc}, which is not a directory")
    _probe(anc, flag, shown)


def check_output_dir(path: str | os.PathLike[str], flag: str = "--out") -> Path:
    """``path`` as an output directory (created later by the command): it must be a directory
    or not exist yet, and be writable; raises ValueError naming ``flag`` otherwise."""
    text = os.fspath(path)
    if not text.strip():
        raise ValueError(f"{flag} must name a directory, got an empty string")
    p = Path(text)
    shown = repr(text)
    if os.path.lexists(p):
        if not p.is_dir():
            raise ValueError(f"{flag} {shown}: exists and is not a directory")
        _probe(p, flag, shown)
    else:
        _check_ancestor(p, flag, shown)
    return p


def check_output_file(path: str | os.PathLike[str], flag: str = "--out") -> Path:
    """``path`` as an output file (written later, atomically in its directory): it must not be
    a directory, and its directory must exist or be creatable and be writable."""
    text = os.fspath(path)
    if not text.strip():
        raise ValueError(f"{flag} must name a file, got an empty string")
    p = Path(text)
    shown = repr(text)
    if text.endswith(("/", os.sep)) or p.is_dir():
        raise ValueError(f"{flag} {shown}: is a directory, not a file")
    if os.path.lexists(p.parent) and p.parent.is_dir():
        _probe(p.parent, flag, shown)
    else:
        _check_ancestor(p, flag, shown)
    return p
