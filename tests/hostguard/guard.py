"""The test suite's host guard (see tests/conftest.py): an audit hook that logs every
write-like call aimed at a protected directory (``$LENSD_TEST_PROTECTED``, minus
``$LENSD_TEST_ALLOWED``) to ``$LENSD_TEST_GUARD_LOG``. It only records: the call goes on."""
from __future__ import annotations

import os
import sys

STATE = {"on": True, "busy": False}
_WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_APPEND
_EVENTS = ("os.mkdir", "os.remove", "os.rmdir", "os.chmod", "os.truncate", "os.symlink", "os.link",
           "shutil.rmtree", "os.utime", "os.chown")


def _roots(var: str) -> tuple[str, ...]:
    return tuple(p for p in os.environ.get(var, "").split(os.pathsep) if p)


def _inside(path: str, roots: tuple[str, ...]) -> bool:
    return any(path == r or path.startswith(r.rstrip("/") + "/") for r in roots)


def install() -> None:
    protected, allowed, log = _roots("LENSD_TEST_PROTECTED"), _roots("LENSD_TEST_ALLOWED"), os.environ.get("LENSD_TEST_GUARD_LOG")
    if not protected or not log or getattr(sys, "_lensd_hostguard", False):
        return
    sys._lensd_hostguard = True
    fspath, abspath, realpath = os.fsdecode, os.path.abspath, os.path.realpath

    def hit(target) -> str | None:
        if isinstance(target, int) or target is None:
            return None
        try:
            path = abspath(fspath(target))
        except (TypeError, ValueError):
            return None
        if not _inside(path, protected) or _inside(path, allowed) or _inside(realpath(path), allowed):
            return None
        return path

    def audit(event: str, args: tuple) -> None:
        if not STATE["on"] or STATE["busy"]:
            return
        if event == "open":
            path, mode, flags = (tuple(args) + (None, None, None))[:3]
            writes = (isinstance(mode, str) and any(c in mode for c in "wax+")) or \
                     (isinstance(flags, int) and bool(flags & _WRITE_FLAGS))
            targets = (path,) if writes else ()
        elif event in _EVENTS:
            targets = args[:1]
        elif event == "os.rename":
            targets = args[:2]
        else:
            return
        for t in targets:
            p = hit(t)
            if p is None:
                continue
            STATE["busy"] = True
            try:
                fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
                try:
                    os.write(fd, f"{event} {p} (pid {os.getpid()})\n".encode("utf-8", "replace"))
                finally:
                    os.close(fd)
            except OSError:
                pass
            finally:
                STATE["busy"] = False

    sys.addaudithook(audit)
