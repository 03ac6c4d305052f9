"""``lensd install`` / ``lensd uninstall``: lensd as a systemd service on the robot.

What gets installed (system mode; every path under ``--root DIR`` when given):

| file | from | notes |
| --- | --- | --- |
| /etc/systemd/system/lensd.service | systemd/lensd.service | ExecStart = the lensd running this command |
| /etc/lensd/lensd.toml | config/lensd.toml | only if absent: an edited one is never overwritten |
| /etc/udev/rules.d/60-lensd-speck.rules | systemd/60-lensd-speck.rules | the devkit to group plugdev |
| /etc/sysusers.d/lensd.conf | systemd/lensd.sysusers | the ``lensd`` system user |
| /usr/local/share/doc/lensd/protocol.md | docs/protocol.md | the unit's Documentation= |
| /var/lib/lensd/maps, /var/cache/lensd | | state directories (systemd fixes their owner at start) |

then ``systemd-sysusers``, ``systemctl daemon-reload`` and ``udevadm control --reload``
(+ ``udevadm trigger`` for a devkit already plugged in) -- skipped, with a note, under
``--root`` or where systemd is not running (PID 1 is something else: a container, a
chroot). ``--user`` installs a user unit instead (``~/.config/systemd/user``), which
cannot have the system unit's sandbox (it needs privileges a user manager lacks), nor
the udev rule (root's job).

Everything is planned first (:func:`plan_install` -> a list of :class:`Step`), then
printed (``--dry-run``) or carried out; a step whose target already holds exactly what
it would write is "unchanged", so a second run does nothing and says so.

Why the unit is rewritten rather than copied: ExecStart must name the ``lensd`` that
runs this command -- on a Jetson that is a venv (``/opt/lensd/bin/lensd``), not
``/usr/local/bin`` -- and a venv under /home is invisible to a unit with
``ProtectHome=yes``, so such a unit gets ``ProtectHome=tmpfs`` plus a read-only view of
exactly the directories the interpreter needs.
"""
from __future__ import annotations

import os
import re
import shutil
import stat
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence, TextIO

from lensd.core.usbids import DEVKIT_USB_IDS, udev_rule_ids, udevadm_triggers
from lensd.errors import LensdError, OutputError, UsageError

UNIT_NAME = "lensd.service"
UDEV_RULE_NAME = "60-lensd-speck.rules"
SYSUSERS_NAME = "lensd.conf"
DOC_NAME = "protocol.md"
HOME_DIRS = ("/home", "/root", "/run/user")
"""What ProtectHome= hides."""

# Unit settings a user manager cannot apply (they need privileges or a cgroup
# controller it does not have): dropped from the --user unit.
SYSTEM_ONLY_KEYS = frozenset({
    "User", "Group", "SupplementaryGroups", "StateDirectory", "ConfigurationDirectory",
    "CapabilityBoundingSet", "AmbientCapabilities", "ProtectSystem", "ProtectHome", "PrivateTmp",
    "PrivateMounts", "PrivateDevices", "BindPaths", "BindReadOnlyPaths", "DevicePolicy", "DeviceAllow",
    "ProtectKernelTunables", "ProtectKernelModules", "ProtectKernelLogs", "ProtectControlGroups",
    "ProtectClock", "ProtectHostname", "ProtectProc", "RemoveIPC", "KeyringMode",
})


# Settings newer than the oldest systemd the unit supports (245, JetPack 5): the version
# that introduced each. The installer leaves them out for an older running systemd, which
# would otherwise log "Unknown key name" at every daemon-reload.
MIN_SYSTEMD = {"ProtectProc": 247}


def systemd_version(run: Callable[[list[str]], str] | None = None) -> int | None:
    """The running systemd's version (``systemctl --version``: "systemd 245 (...)"), or None."""
    def _out(argv: list[str]) -> str:
        try:
            return subprocess.run(argv, capture_output=True, text=True, timeout=10).stdout
        except (OSError, subprocess.SubprocessError):
            return ""

    text = (run or _out)(["systemctl", "--version"])
    parts = text.split()
    if len(parts) >= 2 and parts[0] == "systemd" and parts[1].isdigit():
        return int(parts[1])
    return None


class InstallError(OutputError):
    """A file or directory of the installation cannot be written or removed."""


# --- where things come from ---------------------------------------------------------------

_SHARE = Path(__file__).resolve().parents[1] / "share"
_SOURCE_TREE = Path(__file__).resolve().parents[2]
_RESOURCES = {
    "unit": ("lensd.service", "systemd/lensd.service"),
    "udev": ("60-lensd-speck.rules", "systemd/60-lensd-speck.rules"),
    "sysusers": ("lensd.sysusers", "systemd/lensd.sysusers"),
    "config": ("lensd.toml", "config/lensd.toml"),
    "doc": ("protocol.md", "docs/protocol.md"),
}


def resource(name: str) -> str:
    """The text of a shipped file: ``lensd/share/<file>`` in an installed package
    (symlinks into the source tree, copied into wheels), else the source tree's copy."""
    packaged, in_tree = _RESOURCES[name]
    for p in (_SHARE / packaged, _SOURCE_TREE / in_tree):
        if p.is_file():
            return p.read_text(encoding="utf-8")
    raise InstallError(f"lensd's {in_tree} is missing from this installation ({_SHARE / packaged})")


def lensd_command(argv0: str | None = None, executable: str | None = None) -> list[str]:
    """The command that runs this lensd: the ``lensd`` script that is running (absolute,
    symlinks kept so a venv stays a venv), else ``<python> -m lensd``."""
    argv0 = sys.argv[0] if argv0 is None else argv0
    executable = sys.executable if executable is None else executable
    p = Path(argv0)
    if p.name == "lensd" and p.is_file() and os.access(p, os.X_OK):
        return [os.path.abspath(p)]
    found = shutil.which("lensd")
    if found and Path(found).resolve().parent == Path(executable).resolve().parent:
        return [os.path.abspath(found)]
    return [os.path.abspath(executable), "-m", "lensd"]


def runtime_paths(command: Sequence[str]) -> list[str]:
    """Directories the service must be able to read to run ``command``: the venv, the
    interpreter's installation, and lensd's own package (an editable install lives
    in its checkout). Only those under a ProtectHome= directory matter."""
    import lensd

    cands = [Path(sys.prefix), Path(sys.base_prefix), Path(sys.executable).resolve().parent.parent,
             Path(lensd.__file__).resolve().parent.parent, Path(command[0]).parent.parent]
    out: list[str] = []
    for c in cands:
        s = os.path.abspath(c)
        if any(s == h or s.startswith(h + "/") for h in HOME_DIRS) and s not in HOME_DIRS:
            if not any(s == o or s.startswith(o + "/") for o in out):
                out = [o for o in out if not o.startswith(s + "/")] + [s]
    return sorted(out)


def unreachable_by_others(path: str) -> str | None:
    """The first ancestor of ``path`` that a user other than its owner cannot enter
    (no o+x), or None -- the lensd user would fail to exec a venv behind it."""
    p = Path(path)
    for parent in [*reversed(p.parents), p]:
        try:
            mode = parent.stat().st_mode
        except OSError:
            return None
        if not mode & stat.S_IXOTH:
            return f"{parent} (mode {stat.S_IMODE(mode):04o})"
    return None


# --- rendering ------------------------------------------------------------------------------

@dataclass(frozen=True)
class Layout:
    """Where each file goes, as seen on the target system (``root`` is prepended to write)."""

    user: bool
    unit: str
    config: str
    udev: str | None
    sysusers: str | None
    doc: str
    state: tuple[str, ...]
    maps: str

    @classmethod
    def system(cls) -> Layout:
        return cls(False, f"/etc/systemd/system/{UNIT_NAME}", "/etc/lensd/lensd.toml",
                   f"/etc/udev/rules.d/{UDEV_RULE_NAME}", f"/etc/sysusers.d/{SYSUSERS_NAME}",
                   f"/usr/local/share/doc/lensd/{DOC_NAME}", ("/var/lib/lensd", "/var/lib/lensd/maps", "/var/cache/lensd"),
                   "/var/lib/lensd/maps")

    @classmethod
    def for_user(cls, home: str | None = None) -> Layout:
        h = os.path.abspath(home or str(Path.home()))
        cfg = os.environ.get("XDG_CONFIG_HOME") or f"{h}/.config"
        data = os.environ.get("XDG_DATA_HOME") or f"{h}/.local/share"
        st = os.environ.get("XDG_STATE_HOME") or f"{h}/.local/state"
        cache = os.environ.get("XDG_CACHE_HOME") or f"{h}/.cache"
        return cls(True, f"{cfg}/systemd/user/{UNIT_NAME}", f"{cfg}/lensd/lensd.toml", None, None,
                   f"{data}/doc/lensd/{DOC_NAME}", (f"{st}/lensd", f"{st}/lensd/maps", f"{cache}/lensd"), f"{st}/lensd/maps")


def render_unit(template: str, command: Sequence[str], layout: Layout, home_paths: Sequence[str] = (),
                systemd: int | None = None) -> str:
    """The unit for ``layout`` from the shipped template: ExecStart runs ``command``,
    Documentation= names the installed protocol document, a venv under a home
    directory gets ``ProtectHome=tmpfs`` + ``BindReadOnlyPaths=`` of ``home_paths``, and
    a user unit leaves out the settings a user manager cannot apply (and the comments
    above them), and settings newer than ``systemd`` (the target's version, when known)
    are left out with a comment saying so."""
    # systemd expands $VAR in the arguments but not in the executable's path (systemd-analyze verify)
    exec_start = " ".join([systemd_word(command[0], env=False),
                           *(systemd_word(c) for c in [*command[1:], "run", "--config", layout.config])])
    out: list[str] = []
    comments: list[str] = []
    in_header = True
    for line in template.splitlines():
        stripped = line.strip()
        if stripped.startswith("["):
            in_header = False
        if stripped.startswith("#") and not in_header:
            comments.append(line)
            continue
        if not stripped:
            if not layout.user:
                out.extend(comments)
            comments = []
            if out and out[-1].strip():
                out.append("")
            continue
        key = line.split("=", 1)[0].strip() if "=" in line else ""
        if layout.user and (key in SYSTEM_ONLY_KEYS or (key in ("After", "Wants") and "network-online" in line)):
            if not layout.user:
                out.extend(comments)
            comments = []
            continue
        out.extend(comments)
        comments = []
        if systemd is not None and systemd < MIN_SYSTEMD.get(key, 0):
            out.append(f"# {key}= needs systemd {MIN_SYSTEMD[key]}; this one is {systemd}: left out")
            continue
        if key == "ExecStart":
            line = f"ExecStart={exec_start}"
        elif key == "Documentation":
            line = "Documentation=file://" + _specifiers(layout.doc).replace(" ", "%20")
        elif layout.user and key == "WantedBy":
            line = "WantedBy=default.target"
        elif key == "ProtectHome" and home_paths:
            out.append("# the interpreter and lensd live under a home directory: an empty /home, plus those, read-only")
            out.append("ProtectHome=tmpfs")
            line = "BindReadOnlyPaths=" + " ".join(systemd_word(p, env=False) for p in home_paths)
        if layout.user and line.startswith("[Unit]"):
            out.append("# A user unit (lensd install --user): no udev rule, no system user, and only the parts")
            out.append("# of the system unit's sandbox that a user manager can set up without privileges.")
        out.append(line)
    out.extend(comments)
    while out and not out[-1].strip():
        out.pop()
    return "\n".join(out) + "\n"


_PLAIN_WORD = re.compile(r"^[A-Za-z0-9_@%+=:,./-]+$")


def _specifiers(text: str) -> str:
    """``%`` doubled: systemd expands ``%h``, ``%n``, ... in most unit settings."""
    return text.replace("%", "%%")


def systemd_word(arg: str, env: bool = True) -> str:
    """``arg`` as one word of a unit setting that systemd splits like a command line
    (ExecStart=, BindReadOnlyPaths=), meaning exactly ``arg``: ``%`` doubled (specifiers),
    ``$`` doubled where systemd expands environment variables (``env``: ExecStart='s
    arguments, not its executable), and a word with
    anything but plain path characters in double quotes with C escapes (systemd's own
    quoting, which is not the shell's: ``'"'"'`` does not work there)."""
    if any(ord(ch) < 0x20 or ord(ch) == 0x7F for ch in arg):
        raise InstallError(f"{arg!r} holds a control character, which a unit file cannot carry")
    word = _specifiers(arg)
    if env:
        word = word.replace("$", "$$")
    if _PLAIN_WORD.match(word):
        return word
    return '"' + word.replace("\\", "\\\\").replace('"', '\\"') + '"'


def render_config(template: str, layout: Layout) -> str:
    """The default configuration; a user install keeps its maps in its own state dir."""
    if not layout.user:
        return template
    return template.replace('dir = "/var/lib/lensd/maps"', f'dir = "{layout.maps}"', 1)


# --- planning ---------------------------------------------------------------------------------

@dataclass
class Step:
    """One thing the installer does: write or remove a file, make a directory, run a command.

    ``state`` after planning: "write" (new or different), "unchanged", "keep" (exists and
    is never overwritten), "mkdir", "exists", "remove", "absent", "run", "skip".
    """

    kind: str  # "file", "dir", "remove", "rmtree", "run"
    target: str  # the path on the target system, or the command line
    state: str
    content: bytes | None = None
    mode: int = 0o644
    note: str = ""
    argv: list[str] = field(default_factory=list)

    @property
    def changes(self) -> bool:
        return self.state in ("write", "mkdir", "remove", "run")


def _real(root: str, path: str) -> Path:
    """Where ``path`` of the target system is on this one. Under ``--root``, a symbolic
    link in the image (``/etc/lensd -> /data/lensd``) means a path of the image, but this
    process would follow it on the host, out of the root: refused, naming the link."""
    if root in ("", "/"):
        return Path(path)
    p = Path(root + path)
    top = os.path.realpath(root)
    where = os.path.realpath(p.parent)
    if where != top and not where.startswith(top.rstrip("/") + "/"):
        link = next((str(a) for a in [*reversed(p.parents), p] if a.is_symlink()), str(p.parent))
        raise InstallError(f"{path} under --root {root}: {link} is a symbolic link that leads out of the root "
                           f"(to {where}); lensd writes nothing outside --root (make it a directory, or install without --root)")
    return p


def _file_step(root: str, target: str, text: str, mode: int = 0o644, keep_existing: bool = False, note: str = "") -> Step:
    data = text.encode("utf-8")
    p = _real(root, target)
    if p.exists():
        if keep_existing:
            same = p.is_file() and p.read_bytes() == data
            return Step("file", target, "keep", None, mode,
                        "exists; never overwritten" + ("" if same else " (it differs from the shipped default: yours is kept)"))
        if p.is_file() and p.read_bytes() == data and stat.S_IMODE(p.stat().st_mode) == mode:
            return Step("file", target, "unchanged", data, mode, note)
    return Step("file", target, "write", data, mode, note)


def _dir_step(root: str, target: str) -> Step:
    return Step("dir", target, "exists" if _real(root, target).is_dir() else "mkdir")


def systemd_running(root: str = "/") -> bool:
    """sd_booted(3): PID 1 is systemd iff /run/systemd/system exists."""
    return root in ("", "/") and Path("/run/systemd/system").is_dir()


def _user_manager_running() -> bool:
    rt = os.environ.get("XDG_RUNTIME_DIR")
    return bool(rt) and Path(rt, "systemd", "private").exists()


def _commands(root: str, layout: Layout, changed: bool, *, systemd: bool, user_manager: bool,
              which: Callable[[str], str | None]) -> list[Step]:
    if layout.user:
        cmds = [["systemctl", "--user", "daemon-reload"]]
        live = user_manager
        why = "no systemd user manager is running for this user"
    else:
        cmds = [["systemd-sysusers", layout.sysusers or ""], ["systemctl", "daemon-reload"],
                ["udevadm", "control", "--reload"], *udevadm_triggers()]
        live = systemd
        why = "systemd is not running here (PID 1 is not systemd)"
    if root not in ("", "/"):
        live, why = False, f"installing under --root {root}"
    steps = []
    for argv in cmds:
        line = " ".join(argv)
        if not changed:
            steps.append(Step("run", line, "skip", note="nothing changed", argv=argv))
        elif not live:
            steps.append(Step("run", line, "skip", note=why, argv=argv))
        elif which(argv[0]) is None:
            steps.append(Step("run", line, "skip", note=f"{argv[0]} is not installed", argv=argv))
        else:
            steps.append(Step("run", line, "run", argv=argv))
    return steps


def plan_install(root: str = "/", *, user: bool = False, command: Sequence[str] | None = None,
                 home: str | None = None, systemd: bool | None = None, user_manager: bool | None = None,
                 which: Callable[[str], str | None] = shutil.which, target_systemd: int | None = None) -> list[Step]:
    """Every step of an install, with what each would do; nothing is touched.
    ``target_systemd``: the version the unit is for (installing on this system, the
    running one: see :func:`cmd_install`); under ``--root`` it is not known."""
    layout = Layout.for_user(home) if user else Layout.system()
    command = list(command or lensd_command())
    homes = [] if user else runtime_paths(command)
    version = target_systemd if root in ("", "/") else None
    steps = [
        _file_step(root, layout.unit, render_unit(resource("unit"), command, layout, homes, version)),
        _file_step(root, layout.config, render_config(resource("config"), layout), keep_existing=True),
    ]
    if layout.udev:
        rule = resource("udev")
        if udev_rule_ids(rule) != set(DEVKIT_USB_IDS):  # a packaging mistake: never grant what discovery does not mean
            raise InstallError(f"the packaged udev rule grants {sorted(udev_rule_ids(rule), key=str)}, not the devkit ids "
                               f"{list(DEVKIT_USB_IDS)}: reinstall lensd")
        steps.append(_file_step(root, layout.udev, rule))
    if layout.sysusers:
        steps.append(_file_step(root, layout.sysusers, resource("sysusers")))
    steps.append(_file_step(root, layout.doc, resource("doc")))
    steps.extend(_dir_step(root, d) for d in layout.state)
    changed = any(s.changes for s in steps)
    steps.extend(_commands(root, layout, changed,
                           systemd=systemd_running(root) if systemd is None else systemd,
                           user_manager=_user_manager_running() if user_manager is None else user_manager,
                           which=which))
    return steps


def plan_uninstall(root: str = "/", *, user: bool = False, purge: bool = False, home: str | None = None,
                   systemd: bool | None = None, user_manager: bool | None = None,
                   which: Callable[[str], str | None] = shutil.which) -> list[Step]:
    """The reverse of :func:`plan_install`: the unit, the udev rule, the sysusers
    file and the document go; the configuration and the maps stay unless ``purge``."""
    layout = Layout.for_user(home) if user else Layout.system()
    live = (user_manager if user_manager is not None else _user_manager_running()) if user else \
        (systemd if systemd is not None else systemd_running(root))
    if root not in ("", "/"):
        live = False
    steps: list[Step] = []
    unit_there = _real(root, layout.unit).exists()
    ctl = ["systemctl", "--user"] if user else ["systemctl"]
    if unit_there:
        argv = [*ctl, "disable", "--now", "lensd"]
        steps.append(Step("run", " ".join(argv), "run" if live and which("systemctl") else "skip",
                          note="" if live else "systemd is not running here" if root in ("", "/") else f"--root {root}",
                          argv=argv))
    for target in (layout.unit, layout.udev, layout.sysusers, layout.doc):
        if target:
            steps.append(Step("remove", target, "remove" if _real(root, target).exists() else "absent"))
    doc_dir = str(Path(layout.doc).parent)
    if _real(root, doc_dir).is_dir():
        steps.append(Step("rmdir", doc_dir, "remove", note="if empty"))
    state_root = layout.state[0]
    if purge:
        steps.append(Step("remove", layout.config, "remove" if _real(root, layout.config).exists() else "absent"))
        for d in (state_root, layout.state[2]):
            what = "maps and state" if d == state_root else "cache"
            p = _real(root, d)
            if p.is_symlink():  # the link is lensd's; where it points is not known to be
                steps.append(Step("remove", d, "remove", note=f"{what}: a symbolic link to {os.readlink(p)}; "
                                  "the link is removed, what it points to is left as it is"))
            else:
                steps.append(Step("rmtree", d, "remove" if p.exists() else "absent", note=what))
        cfg_dir = str(Path(layout.config).parent)
        steps.append(Step("rmdir", cfg_dir, "remove" if _real(root, cfg_dir).is_dir() else "absent",
                          note="if empty (certificates and keys you put there stay)"))
    else:
        for target, what in ((layout.config, "configuration"), (layout.maps, "maps")):
            if _real(root, target).exists():
                steps.append(Step("keep", target, "keep", note=f"{what} kept (--purge removes it)"))
    changed = any(s.changes for s in steps)
    reload_argv = [*ctl, "daemon-reload"]
    cmds = [reload_argv] if user else [reload_argv, ["udevadm", "control", "--reload"]]
    for argv in cmds:
        line = " ".join(argv)
        if not changed:
            steps.append(Step("run", line, "skip", note="nothing changed", argv=argv))
        elif not live or which(argv[0]) is None:
            steps.append(Step("run", line, "skip", note="systemd is not running here" if root in ("", "/") else f"--root {root}", argv=argv))
        else:
            steps.append(Step("run", line, "run", argv=argv))
    return steps


# --- carrying out ---------------------------------------------------------------------------------

def apply(steps: Iterable[Step], root: str = "/", run: Callable[[list[str]], int] | None = None) -> list[str]:
    """Carry out the planned steps; returns the commands that failed (as text)."""
    from lensd.io.fileio import atomic_write

    run = run or _run
    failed: list[str] = []
    for s in steps:
        p = _real(root, s.target) if s.kind != "run" else None
        try:
            if s.kind == "file" and s.state == "write":
                assert s.content is not None and p is not None
                atomic_write(p, s.content, s.mode)
            elif s.kind == "dir" and s.state == "mkdir":
                assert p is not None
                p.mkdir(parents=True, exist_ok=True)
            elif s.kind == "remove" and s.state == "remove":
                assert p is not None
                p.unlink()
            elif s.kind == "rmtree" and s.state == "remove":
                assert p is not None
                shutil.rmtree(p)
            elif s.kind == "rmdir" and s.state == "remove":
                assert p is not None
                try:
                    p.rmdir()
                    s.note = ""
                except OSError:
                    s.state, s.note = "keep", "not empty: left as is"
        except OSError as exc:
            raise InstallError(f"cannot {'write' if s.kind in ('file', 'dir') else 'remove'} {p}: {exc.strerror or exc}") from None
        if s.kind == "run" and s.state == "run":
            rc = run(s.argv)
            if rc != 0:
                s.state, s.note = "failed", f"exit status {rc}"
                failed.append(s.target)
    return failed


def _run(argv: list[str]) -> int:
    try:
        return subprocess.run(argv, check=False).returncode
    except OSError as exc:
        print(f"lensd: {argv[0]}: {exc.strerror or exc}", file=sys.stderr)
        return 127


_LABELS = {
    ("file", "write"): ("wrote", "would write"), ("file", "unchanged"): ("unchanged", "unchanged"),
    ("file", "keep"): ("kept", "would keep"), ("dir", "mkdir"): ("created", "would create"),
    ("dir", "exists"): ("exists", "exists"), ("remove", "remove"): ("removed", "would remove"),
    ("remove", "absent"): ("absent", "absent"), ("rmtree", "remove"): ("removed", "would remove"),
    ("rmtree", "absent"): ("absent", "absent"), ("rmdir", "remove"): ("removed", "would remove"),
    ("rmdir", "absent"): ("absent", "absent"), ("rmdir", "keep"): ("kept", "would keep"),
    ("keep", "keep"): ("kept", "would keep"), ("run", "run"): ("ran", "would run"),
    ("run", "skip"): ("skipped", "would skip"), ("run", "failed"): ("FAILED", "FAILED"),
}


def report(steps: Sequence[Step], out: TextIO, *, dry_run: bool) -> None:
    for s in steps:
        done, would = _LABELS.get((s.kind, s.state), (s.state, s.state))
        label = would if dry_run else done
        note = f"  ({s.note})" if s.note else ""
        out.write(f"  {label:<12} {s.target}{note}\n")


# --- command line -----------------------------------------------------------------------------------

def add_arguments(sub) -> None:
    i = sub.add_parser(
        "install", help="install lensd as a systemd service (unit, config, udev rule, system user)",
        description="Install the systemd unit (ExecStart: the lensd running this command), /etc/lensd/lensd.toml "
                    "if there is none (an edited one is never overwritten), the udev rule for the devkit, the lensd "
                    "system user and the protocol document; create the state directories; reload systemd and udev "
                    "(skipped, with a note, under --root or where systemd is not running). A second run changes "
                    "nothing and says so. Exit 0 when done, 73 when a file cannot be written, 1 when a command failed.")
    i.add_argument("--root", default="/", metavar="DIR", help="install under DIR (an image being built); runs no command")
    i.add_argument("--dry-run", action="store_true", help="print every file and command, touch nothing")
    i.add_argument("--user", action="store_true",
                   help="a systemd user unit for this user instead (no udev rule, no system user, a lighter sandbox)")
    i.set_defaults(func=cmd_install)
    u = sub.add_parser(
        "uninstall", help="remove what 'lensd install' installed (maps and config stay unless --purge)",
        description="Stop and disable the service, remove the unit, the udev rule, the sysusers file and the "
                    "document, reload systemd and udev. The configuration and the maps stay unless --purge; "
                    "files of yours in /etc/lensd (certificates) always stay.")
    u.add_argument("--root", default="/", metavar="DIR", help="uninstall from under DIR; runs no command")
    u.add_argument("--dry-run", action="store_true", help="print every file and command, touch nothing")
    u.add_argument("--user", action="store_true", help="the user unit that 'lensd install --user' wrote")
    u.add_argument("--purge", action="store_true", help="also remove the configuration, the maps and the cache")
    u.set_defaults(func=cmd_uninstall)


def _root_arg(a) -> str:
    root = os.path.abspath(a.root) if a.root not in ("", "/") else "/"
    if root != "/" and not Path(root).is_dir():
        raise UsageError(f"--root {a.root!r} is not a directory")
    return root


def cmd_install(a, out: TextIO | None = None) -> int:
    out = out or sys.stdout
    try:
        root = _root_arg(a)
        steps = plan_install(root, user=a.user, target_systemd=systemd_version() if root == "/" else None)
        where = "user unit" if a.user else "system service"
        out.write(f"lensd install: {where}{'' if root == '/' else ' under ' + root}{' (dry run: nothing is touched)' if a.dry_run else ''}\n")
        if not a.dry_run:
            _check_writable(root, steps)
            failed = apply(steps, root)
        else:
            failed = []
        report(steps, out, dry_run=a.dry_run)
    except LensdError as exc:
        print(f"lensd install: {exc}", file=sys.stderr)
        return exc.exit_code
    _warn_unreachable(steps, a.user, out)
    if not any(s.changes for s in steps if s.kind != "run"):
        out.write("nothing to do: everything is already installed\n")
    if failed:
        out.write(f"some commands failed: {', '.join(failed)}\n")
        return 1
    if not a.dry_run:
        ctl = "systemctl --user" if a.user else "systemctl"
        if root != "/":
            out.write(f"next (on the target system): {ctl} enable --now lensd\n")
        else:
            out.write(f"next: {ctl} enable --now lensd   (then: journalctl {'--user ' if a.user else ''}-u lensd -f)\n")
    return 0


def _check_writable(root: str, steps: Sequence[Step]) -> None:
    for s in steps:
        if s.kind in ("file", "dir") and s.state in ("write", "mkdir"):
            p = _real(root, s.target)
            q = p.parent if s.kind == "file" else p
            while not q.exists():
                q = q.parent
            if not os.access(q, os.W_OK):
                raise InstallError(f"cannot write {p} ({q} is not writable by uid {os.getuid()}): run it with sudo, "
                                   f"or --user for a user unit, or --root DIR")


def _warn_unreachable(steps: Sequence[Step], user: bool, out: TextIO) -> None:
    if user:
        return
    unit = next(s for s in steps if s.kind == "file")
    text = (unit.content or b"").decode()
    for line in text.splitlines():
        if line.startswith("ExecStart="):
            exe = line.split("=", 1)[1].split()[0]
            if exe.startswith(("/tmp/", "/var/tmp/")):
                out.write(f"warning: {exe} is under a temporary directory, which the service cannot see "
                          f"(PrivateTmp=yes): install lensd elsewhere (python3 -m venv /opt/lensd)\n")
        if line.startswith("BindReadOnlyPaths="):
            for p in line.split("=", 1)[1].split():
                blocked = unreachable_by_others(p)
                if blocked:
                    out.write(f"warning: the lensd user cannot reach {p}: {blocked} is closed to other users; "
                              f"put the venv under /opt (python3 -m venv /opt/lensd) or chmod o+x it\n")


def cmd_uninstall(a, out: TextIO | None = None) -> int:
    out = out or sys.stdout
    try:
        root = _root_arg(a)
        steps = plan_uninstall(root, user=a.user, purge=a.purge)
        out.write(f"lensd uninstall{' --purge' if a.purge else ''}{'' if root == '/' else ' under ' + root}"
                  f"{' (dry run: nothing is touched)' if a.dry_run else ''}\n")
        failed = [] if a.dry_run else apply(steps, root)
        report(steps, out, dry_run=a.dry_run)
    except LensdError as exc:
        print(f"lensd uninstall: {exc}", file=sys.stderr)
        return exc.exit_code
    if not any(s.changes for s in steps if s.kind != "run"):
        out.write("nothing to do: lensd is not installed here\n")
    if not a.user and not a.dry_run and a.purge:
        out.write("the system user lensd is left in place (userdel lensd removes it)\n")
    return 1 if failed else 0
