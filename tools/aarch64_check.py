#!/usr/bin/env python3
"""Run lensd's test suite on aarch64: a Debian 12 arm64 userspace under qemu-user emulation.

lensd is meant for Jetsons and Raspberry Pis (aarch64). This runs its tests in an arm64
userspace on an x86-64 Debian or Ubuntu host, as root (it needs chroot and mount):

1. Host tools. If mmdebstrap, qemu-user-static, binfmt-support or arch-test (mmdebstrap
   needs it for a foreign architecture) is missing, it runs ``apt-get update`` and
   ``apt-get install`` for them and says so. That and step 2 are the only changes it makes
   to the host outside its own directories.
2. binfmt. It mounts binfmt_misc at /proc/sys/fs/binfmt_misc if that is not mounted and runs
   ``update-binfmts --enable qemu-aarch64`` if that is not enabled; at the end it undoes
   whichever of the two this run did (``--keep-binfmt`` leaves them).
3. The root. Once, it builds an arm64 Debian 12 root (5 minutes here)::

       mmdebstrap --arch=arm64 --variant=apt \\
           --include=python3,python3-venv,python3-pip,ca-certificates,libusb-1.0-0 bookworm ROOT

   (libusb-1.0-0, pyusb's backend, so the device test against a real libusb runs.) ROOT is
   ``$XDG_CACHE_HOME/lensd/aarch64-root`` (``~/.cache/lensd/aarch64-root``) unless ``--root``
   names another. Not inside the checkout: setuptools walks the project tree (following
   symbolic links) when ``pip install -e .`` builds, and a whole Debian root there, its
   /proc mounted during a run, makes that walk endless. Later runs reuse it; ``--fresh``
   rebuilds it; ``--clean`` deletes it at the end. The log and temporary files go to the
   checkout's ``build/`` (gitignored).
4. pip. The host's pip configuration (the values ``pip config list`` shows: pip.conf files
   and PIP_* variables) goes to ROOT/etc/pip.conf and the files it names (CA bundle,
   constraints) beside it, so that pip in the root reaches the same index. Host-local
   entries (find-links directories, file:// indexes) are left out, and named: they hold
   host wheels and are not visible in the root.
5. The checkout. The files ``git ls-files`` lists (tracked ones and untracked ones that are
   not ignored, as they are in the working tree) are copied to the same absolute path inside
   the root, so the tests' ``../shared/data`` resolves the same. A venv at /opt/lensd-venv
   in the root gets ``pip install '.[test,track,ros]'``: 5 to 15 minutes the first time
   (aarch64 wheels of numpy, scipy, zenoh and the rest, installed by an emulated pip);
   later runs reinstall only lensd (``--no-deps``, seconds) unless pyproject.toml changed.
6. The run. It mounts proc, sysfs (read-only), devpts and a tmpfs /dev/shm in the root (its
   /dev nodes are mmdebstrap's; the host's /dev is not mounted: no device is passed in), and
   the project's ``../shared/data`` read-only at the same path if the host has it, so the
   tests on real data run instead of skipping. It chroots, checks that ``uname -m`` says
   aarch64 and runs ``python -m pytest -q`` there: the whole suite, or what ``--tests`` says
   (``--tests numerics``: the chip, map file, .pth, network, matching, events, bus,
   protocol, device, metrics, Speck, localiser and track tests that exist). The output
   goes to the terminal and to ``build/aarch64-check.log``. The systemd tests skip (no
   systemd in the root; the unit file they check is the same on every architecture).
7. Cleanup. Everything it mounted is unmounted again, also on Ctrl-C, SIGTERM or a failure
   (try/finally; processes left inside the root are ended first); then /proc/mounts is
   checked and it exits 3 if anything is left under ROOT. Temporary files go to
   ``build/tmp-PID``, removed at the end.

It prints one result line, pytest's summary, and the wall time, e.g.::

    aarch64: 773 passed, 7 skipped, 1 warning in 2473.71s (0:41:13)
    wall time: 2505 s (root reused, install 14 s, pytest 2488 s)

Time on this project's 2-core x86-64 host: the whole suite took 41 to 53 minutes under
emulation (the host's load varies), against about 5 natively; ``--tests numerics`` takes
a few minutes. Not part of .ci/run: run it before closing an issue that touches numerics,
the bus, devices or install.

Command (from the checkout, as root)::

    nice -n 10 python3 tools/aarch64_check.py                    # the whole suite
    nice -n 10 python3 tools/aarch64_check.py --tests numerics   # the numerics subset
    nice -n 10 python3 tools/aarch64_check.py --tests "tests/test_chip.py -k overflow"
    nice -n 10 python3 tools/aarch64_check.py --command "python -c 'import lensd'"

Exit status: pytest's (0 all passed, 1 failures, ...) or the command's, 2 setup failed,
3 a mount was left behind, 130 interrupted. Standard library only.
"""
from __future__ import annotations

import argparse
import ast
import fcntl
import hashlib
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

CHECKOUT = Path(__file__).resolve().parents[1]
VENV = "/opt/lensd-venv"  # inside the root
PIP_DIR = "/etc/lensd-host-pip"  # inside the root: files the host's pip configuration names
# libusb-1.0-0 beyond the list: pyusb's backend, so that the device tests against a
# real libusb run (a robot needs it for the Speck2f too); apt packages only, no -dev.
INCLUDE = "python3,python3-venv,python3-pip,ca-certificates,libusb-1.0-0"
MARKER = ".lensd-aarch64-root"  # written into the root once mmdebstrap succeeded
BINFMT = Path("/proc/sys/fs/binfmt_misc")
QEMU_BINFMT_INTERP = Path("/usr/libexec/qemu-binfmt/aarch64-binfmt-P")
HOST_PACKAGES = {"mmdebstrap": "mmdebstrap", "qemu-user-static": "qemu-aarch64-static",
                 "binfmt-support": "update-binfmts", "arch-test": "arch-test"}  # package: program

# The numerics subset (--tests numerics): chip integer numerics, matching, the map file and
# .pth readers (byte order), the float network, events, bus and protocol payloads, devices,
# metrics and the software Speck. Names that do not exist (files move) are left out; nested
# test directories are searched too.
NUMERICS = ["test_chip.py", "test_matching.py", "test_network.py", "test_mapfile.py",
            "test_pth.py", "test_speck_config.py", "test_events.py", "test_bus.py",
            "test_protocol.py", "test_device.py", "test_metrics.py", "test_speck.py",
            "test_localiser.py", "test_track.py"]

PIP_FILE_KEYS = {"cert", "client-cert", "constraint", "build-constraint", "requirement"}
PIP_LOCATION_KEYS = {"find-links", "index-url", "extra-index-url"}


class SetupError(Exception):
    """A step before pytest failed; the message says which."""


class Terminated(BaseException):
    """SIGTERM or SIGHUP: unwinds like Ctrl-C so that the finally clauses unmount."""


def say(msg: str) -> None:
    print(f"aarch64_check: {msg}", flush=True)


def run(cmd, **kw) -> subprocess.CompletedProcess:
    kw.setdefault("check", True)
    kw.setdefault("stdin", subprocess.DEVNULL)
    try:
        return subprocess.run([str(c) for c in cmd], **kw)
    except subprocess.CalledProcessError as e:
        raise SetupError(f"{shlex.join(map(str, cmd))} exited {e.returncode}") from None
    except FileNotFoundError:
        raise SetupError(f"{cmd[0]}: not found") from None


def under(path: str, root: Path) -> bool:
    r = str(root)
    return path == r or path.startswith(r.rstrip("/") + "/")


def mounts_under(root: Path) -> list[str]:
    out = []
    with open("/proc/mounts") as f:
        for line in f:
            mnt = line.split()[1].encode().decode("unicode_escape")  # \040 for spaces
            if under(mnt, root):
                out.append(mnt)
    return out


def safe_rmtree(path: Path, root: Path) -> None:
    """rmtree, refusing while anything is mounted under ``root`` (rmtree would descend into
    a bind mount of the host's /dev or data)."""
    left = mounts_under(root)
    if left:
        raise SetupError(f"refusing to delete {path}: still mounted under it: {', '.join(left)}")
    if path.is_symlink() or path.is_file():
        path.unlink()
    elif path.exists():
        shutil.rmtree(path)


# ----- host tools and binfmt ---------------------------------------------------------------

def ensure_host_tools(env: dict) -> None:
    missing = [pkg for pkg, exe in HOST_PACKAGES.items() if not shutil.which(exe)]
    if not missing:
        return
    if not shutil.which("apt-get"):
        raise SetupError(f"missing {', '.join(missing)} and no apt-get to install them")
    say(f"installing on the host (apt-get update; apt-get install {' '.join(missing)})")
    apt_env = dict(env, DEBIAN_FRONTEND="noninteractive")
    run(["apt-get", "update", "-qq"], env=apt_env)
    run(["apt-get", "install", "-y", "-qq", "--no-install-recommends", *missing], env=apt_env,
        stdout=subprocess.DEVNULL)


class Binfmt:
    """Registers qemu-aarch64 for the run and restores the previous state afterwards.

    A shared flock on the qemu interpreter marks "a run is using it"; only a run that gets the
    lock exclusively at the end (no other run going) undoes the registration."""

    def __init__(self, keep: bool):
        self.keep = keep
        self.mounted = False
        self.enabled = False
        self.lock = None

    def __enter__(self) -> "Binfmt":
        if not (BINFMT / "status").exists():
            run(["mount", "-t", "binfmt_misc", "binfmt_misc", BINFMT])
            self.mounted = True
            say(f"mounted binfmt_misc at {BINFMT}")
        entry = BINFMT / "qemu-aarch64"
        if not entry.exists() or not entry.read_text().startswith("enabled"):
            run(["update-binfmts", "--enable", "qemu-aarch64"])
            self.enabled = True
            say("registered qemu-aarch64 with binfmt_misc (update-binfmts --enable qemu-aarch64)")
        text = entry.read_text() if entry.exists() else ""
        if not text.startswith("enabled"):
            raise SetupError("qemu-aarch64 is not enabled in binfmt_misc")
        if "flags: " in text and "F" not in text.split("flags: ")[1].split()[0]:
            say("warning: the qemu-aarch64 binfmt entry lacks the F flag; the interpreter must exist inside the root")
        if QEMU_BINFMT_INTERP.exists():
            self.lock = open(QEMU_BINFMT_INTERP, "rb")
            fcntl.flock(self.lock, fcntl.LOCK_SH)
        return self

    def __exit__(self, *exc) -> None:
        last = True
        if self.lock is not None:
            try:
                fcntl.flock(self.lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                last = False
        if self.keep or not last:
            if self.enabled or self.mounted:
                say("binfmt left as it is (" + ("--keep-binfmt" if self.keep else "another run uses it") + ")")
        else:
            if self.enabled:
                subprocess.run(["update-binfmts", "--disable", "qemu-aarch64"], check=False)
                say("unregistered qemu-aarch64 again")
            if self.mounted:
                subprocess.run(["umount", BINFMT], check=False)
                say("unmounted binfmt_misc again")
        if self.lock is not None:
            self.lock.close()


# ----- the root ----------------------------------------------------------------------------

def apt_proxy_options() -> list[str]:
    """The host's apt proxy settings, for mmdebstrap's apt (it does not read the host's)."""
    try:
        dump = subprocess.run(["apt-config", "dump"], capture_output=True, text=True, check=False).stdout
    except FileNotFoundError:
        return []
    opts = []
    for line in dump.splitlines():
        m = re.match(r'^(Acquire::(?:https?|ftp)::Proxy(?:::[^ ]+)?) "(.*)";$', line)
        if m:
            opts += ["--aptopt", f'{m.group(1)} "{m.group(2)}"']
    return opts


def build_root(root: Path, tmp: Path, env: dict, mirror: list[str]) -> float:
    """mmdebstrap into ``ROOT.partial``, renamed to ``root`` once complete (with the marker
    file), so an interrupted build never leaves a root that looks usable."""
    t0 = time.monotonic()
    partial = root.with_name(root.name + ".partial")
    safe_rmtree(partial, partial)
    say(f"building the arm64 Debian 12 root in {root} (mmdebstrap, about 5 minutes)")
    cmd = ["mmdebstrap", "--arch=arm64", "--variant=apt", f"--include={INCLUDE}",
           *apt_proxy_options(), "bookworm", partial, *mirror]
    say("  " + shlex.join(map(str, cmd)))
    try:
        run(cmd, env=dict(env, TMPDIR=str(tmp)))
        (partial / MARKER).write_text(shlex.join(map(str, cmd)) + "\n")
        partial.rename(root)
    finally:
        if partial.exists() and not mounts_under(partial):
            shutil.rmtree(partial, ignore_errors=True)
    return time.monotonic() - t0


def missing_packages(root: Path) -> list[str]:
    """INCLUDE packages not installed in the root (one built before INCLUDE grew)."""
    status = root / "var" / "lib" / "dpkg" / "status"
    installed, pkg = set(), None
    for line in status.read_text(errors="replace").splitlines():
        if line.startswith("Package: "):
            pkg = line.split(None, 1)[1]
        elif line.startswith("Status: ") and line.endswith(" installed") and pkg:
            installed.add(pkg)
    return [p for p in INCLUDE.split(",") if p not in installed]


def top_up_root(root: Path) -> None:
    missing = missing_packages(root)
    if missing:
        say(f"installing {' '.join(missing)} in the root (apt-get)")
        env = dict(host_proxy_env(), DEBIAN_FRONTEND="noninteractive")
        in_root(root, ["apt-get", "update", "-qq"], env=env, stdout=subprocess.DEVNULL)
        in_root(root, ["apt-get", "install", "-y", "-qq", "--no-install-recommends", *missing], env=env,
                stdout=subprocess.DEVNULL)
        in_root(root, ["apt-get", "clean"], env=env)


# ----- pip configuration ---------------------------------------------------------------------

def host_pip_config() -> list[tuple[str, str, str]]:
    """``[(variant, key, value)]`` from ``pip config list`` on the host (env wins over files)."""
    p = subprocess.run([sys.executable, "-m", "pip", "config", "list"], capture_output=True,
                       text=True, check=False)
    if p.returncode != 0:
        say("pip config list failed on the host; the root's pip uses its defaults")
        return []
    items = []
    for line in p.stdout.splitlines():
        m = re.match(r"^([^.=]*)\.([^=]+)=(.*)$", line)
        if not m:
            continue
        try:
            value = ast.literal_eval(m.group(3))
        except (ValueError, SyntaxError):
            value = m.group(3)
        items.append((m.group(1), m.group(2), str(value)))
    return items


def host_ca_bundle(items) -> Path | None:
    for variant, key, value in items:
        if key == "cert" and Path(value).is_file():
            return Path(value)
    for var in ("PIP_CERT", "REQUESTS_CA_BUNDLE", "SSL_CERT_FILE"):
        if os.environ.get(var) and Path(os.environ[var]).is_file():
            return Path(os.environ[var])
    for cand in ("/etc/ssl/certs/ca-certificates.crt", "/etc/pki/tls/certs/ca-bundle.crt"):
        if Path(cand).is_file():
            return Path(cand)
    return None


def write_pip_config(root: Path) -> None:
    """ROOT/etc/pip.conf from the host's configuration; named files copied to PIP_DIR."""
    items = host_pip_config()
    pipdir = root / PIP_DIR.lstrip("/")
    if pipdir.exists():
        shutil.rmtree(pipdir)
    pipdir.mkdir(parents=True)
    sections: dict[str, dict[str, str]] = {}
    env_items = [(k, v) for var, k, v in items if var == ":env:"]
    dropped, copied = [], []
    for var, key, value in [i for i in items if i[0] != ":env:"] + [("global", k, v) for k, v in env_items]:
        if key in PIP_FILE_KEYS:
            src = Path(value)
            if not src.is_file():
                dropped.append(f"{key} {value} (not a file)")
                continue
            dst = pipdir / f"{key}-{src.name}"
            shutil.copy2(src, dst)
            value = f"{PIP_DIR}/{dst.name}"
            copied.append(key)
        elif key in PIP_LOCATION_KEYS:
            keep = []
            for loc in value.split():
                if re.match(r"^(https?)://", loc):
                    keep.append(loc)
                else:  # a host directory or file:// index: host wheels, not in the root
                    dropped.append(f"{key} {loc}")
            if not keep:
                continue
            value = " ".join(keep)
        sections.setdefault(var, {})[key] = value
    # pip applies [global], then the command's section, then PIP_* variables: a variable
    # beats a command section, so drop command-section keys that a variable sets.
    for var in sections:
        if var != "global":
            for k, _ in env_items:
                sections[var].pop(k, None)
    bundle = host_ca_bundle(items)
    if bundle is not None and "cert" not in sections.get("global", {}):
        shutil.copy2(bundle, pipdir / "ca-bundle.crt")
        sections.setdefault("global", {})["cert"] = f"{PIP_DIR}/ca-bundle.crt"
        copied.append("CA bundle")
    lines = ["# Written by tools/aarch64_check.py from the host's pip configuration.\n"]
    for var, kv in sections.items():
        if kv:
            lines.append(f"[{var}]\n" + "".join(f"{k} = {v}\n" for k, v in kv.items()))
    (root / "etc" / "pip.conf").write_text("\n".join(lines))
    copied, dropped = list(dict.fromkeys(copied)), list(dict.fromkeys(dropped))
    say(f"pip configuration copied into the root ({len(items)} host values; files: {', '.join(copied) or 'none'})")
    for d in dropped:
        say(f"  left out (host-local): {d}")


# ----- the checkout and the venv --------------------------------------------------------------

def copy_checkout(root: Path) -> Path:
    dest = root / str(CHECKOUT).lstrip("/")
    safe_rmtree(dest, root)
    dest.mkdir(parents=True)
    files = run(["git", "-C", CHECKOUT, "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                capture_output=True).stdout.decode().split("\0")
    n = 0
    for rel in sorted(set(f for f in files if f)):
        src = CHECKOUT / rel
        if not (src.exists() or src.is_symlink()):  # deleted in the working tree
            continue
        dst = dest / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():
            os.symlink(os.readlink(src), dst)
        else:
            shutil.copy2(src, dst)
        n += 1
    say(f"copied the checkout ({n} files) to {CHECKOUT} inside the root")
    return dest


def host_proxy_env() -> dict:
    names = ("http_proxy", "https_proxy", "no_proxy", "all_proxy")
    return {k: v for k, v in os.environ.items() if k.lower() in names}


def chroot_env(extra: dict | None = None) -> dict:
    env = {"PATH": f"{VENV}/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
           "HOME": "/root", "LANG": "C.UTF-8", "LC_ALL": "C.UTF-8", "TMPDIR": "/tmp"}
    env.update(extra or {})
    return env


def in_root(root: Path, argv: list[str], cwd: str = "/", env: dict | None = None, **kw):
    """Run ``argv`` chrooted into ``root`` with a clean environment."""
    script = f"cd {shlex.quote(cwd)} && exec " + shlex.join(argv)
    return run(["chroot", root, "/usr/bin/env", "-i", *[f"{k}={v}" for k, v in chroot_env(env).items()],
                "/bin/sh", "-c", script], **kw)


def install(root: Path, extras: str) -> float:
    """``pip install '.[extras]'`` in the root's venv. When pyproject.toml and the extras are
    what the last full install had (a stamp in the venv), only lensd itself is rebuilt and
    reinstalled (--no-deps, no network): the dependencies are there already."""
    t0 = time.monotonic()
    pip_env = host_proxy_env()
    venv = root / VENV.lstrip("/")
    stamp_file = venv / ".lensd-install-stamp"
    stamp = hashlib.sha256((CHECKOUT / "pyproject.toml").read_bytes() + extras.encode()).hexdigest()
    if not (venv / "bin" / "python").exists():
        say(f"creating the venv {VENV} in the root")
        in_root(root, ["python3", "-m", "venv", VENV], env=pip_env)
    pip = [f"{VENV}/bin/python", "-m", "pip", "install", "-q", "--disable-pip-version-check"]
    if stamp_file.is_file() and stamp_file.read_text().strip() == stamp:
        say("dependencies unchanged since the last install: reinstalling lensd only (--no-deps)")
        try:
            in_root(root, [*pip, "--no-deps", "--no-build-isolation", "--force-reinstall", "."],
                    cwd=str(CHECKOUT), env=pip_env)
            return time.monotonic() - t0
        except SetupError as e:
            say(f"{e}; doing the full install")
    say(f"pip install '.[{extras}]' in the root (the first time takes minutes)")
    if stamp_file.exists():
        stamp_file.unlink()
    # setuptools and wheel in the venv too, for the quick --no-build-isolation reinstall next time
    in_root(root, [*pip, f".[{extras}]", "setuptools>=61", "wheel"], cwd=str(CHECKOUT), env=pip_env)
    stamp_file.write_text(stamp + "\n")
    return time.monotonic() - t0


# ----- mounts --------------------------------------------------------------------------------

class Mounts:
    """The mounts for the run, unmounted in reverse order on exit whatever happened."""

    def __init__(self, root: Path):
        self.root = root
        self.made: list[Path] = []

    def mount(self, target: str, *args: str, ro_bind: bool = False) -> None:
        where = self.root / target.lstrip("/")
        where.mkdir(parents=True, exist_ok=True)
        run(["mount", *args, where])
        self.made.append(where)
        if "--bind" in args:
            run(["mount", "--make-private", where])
        if ro_bind:
            run(["mount", "-o", "remount,bind,ro", where])

    def __enter__(self) -> "Mounts":
        return self

    def __exit__(self, *exc) -> None:
        kill_root_processes(self.root)
        for where in reversed(self.made):
            if subprocess.run(["umount", where], check=False, stderr=subprocess.DEVNULL).returncode != 0:
                time.sleep(1)
                if subprocess.run(["umount", where], check=False).returncode != 0:
                    subprocess.run(["umount", "-l", where], check=False)
                    say(f"{where} was busy: lazily unmounted")
        self.made.clear()


def kill_root_processes(root: Path) -> None:
    """End processes still running inside the root (started by this run: a test's stray
    child) so that the unmounts are not busy."""
    def inside() -> list[int]:
        pids = []
        for d in Path("/proc").iterdir():
            if d.name.isdigit() and int(d.name) != os.getpid():
                try:
                    if under(os.readlink(d / "root"), root):
                        pids.append(int(d.name))
                except OSError:
                    pass
        return pids

    for sig in (signal.SIGTERM, signal.SIGKILL):
        pids = inside()
        if not pids:
            return
        say(f"ending {len(pids)} process(es) left inside the root ({sig.name})")
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        for _ in range(50):
            if not inside():
                return
            time.sleep(0.1)


def find_shared_data() -> Path | None:
    # ../shared/data beside the project (a worktree one level deeper also finds it)
    for p in list(CHECKOUT.parents)[:3]:
        if (p / "shared" / "data").is_dir():
            return p / "shared" / "data"
    return None


def mount_all(m: Mounts, data: Path | None) -> None:
    m.mount("/proc", "-t", "proc", "proc")
    try:
        m.mount("/sys", "-t", "sysfs", "-o", "ro,nosuid,nodev,noexec", "sysfs")
    except SetupError:
        m.mount("/sys", "--bind", "/sys", ro_bind=True)
    m.mount("/dev/pts", "-t", "devpts", "-o", "newinstance,ptmxmode=0666,mode=0620", "devpts")
    m.mount("/dev/shm", "-t", "tmpfs", "-o", "nosuid,nodev,mode=1777,size=512m", "tmpfs")
    if data is not None:
        m.mount(str(data), "--bind", str(data), ro_bind=True)


def check_dev(root: Path) -> None:
    """mmdebstrap (root mode) makes /dev/null, zero, random, urandom, tty... in the root;
    the host's /dev is not bind-mounted (nothing of the host's devices is needed)."""
    for node in ("null", "zero", "random", "urandom"):
        if not (root / "dev" / node).exists():
            run(["cp", "-a", f"/dev/{node}", root / "dev" / node])
    ptmx = root / "dev" / "ptmx"
    if not ptmx.exists() and not ptmx.is_symlink():
        os.symlink("pts/ptmx", ptmx)


# ----- pytest --------------------------------------------------------------------------------

def pytest_args(spec: str | None) -> tuple[list[str], str]:
    if not spec:
        return [], "whole suite"
    if spec == "numerics":
        found = []
        for name in NUMERICS:
            hits = sorted((CHECKOUT / "tests").rglob(name))
            found += [str(h.relative_to(CHECKOUT)) for h in hits]
        if not found:
            say("none of the numerics test files exist; running the whole suite")
            return [], "whole suite"
        return found, f"numerics subset ({len(found)} files)"
    return shlex.split(spec), f"subset: {spec}"


SUMMARY = re.compile(r"^=*\s*(\d+ (?:passed|failed|skipped|error|errors|deselected|xfailed|xpassed|warnings?)\b.*?)\s*=*$")


def run_pytest(root: Path, args: list[str], log: Path, timeout: float | None,
               command: str | None = None) -> tuple[int, str, float]:
    """pytest (or ``command``, through sh) in the checkout inside the root; its output goes
    to the terminal and to ``log``. Returns (exit status, pytest's summary line, seconds)."""
    t0 = time.monotonic()
    argv = [f"{VENV}/bin/python", "-m", "pytest", "-q", "-p", "no:cacheprovider", *args]
    if command:
        argv = ["/bin/sh", "-c", command]
    script = f"cd {shlex.quote(str(CHECKOUT))} && exec " + shlex.join(argv)
    cmd = ["chroot", str(root), "/usr/bin/env", "-i",
           *[f"{k}={v}" for k, v in chroot_env({"PYTHONUNBUFFERED": "1"}).items()], "/bin/sh", "-c", script]
    say(f"running in the root: {shlex.join(argv)}  (output: {log})")
    summary = ""
    with open(log, "w") as out:
        p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, start_new_session=True)
        timed_out = threading.Event()

        def expire() -> None:
            timed_out.set()
            os.killpg(p.pid, signal.SIGTERM)

        timer = threading.Timer(timeout, expire) if timeout else None
        try:
            if timer:
                timer.daemon = True
                timer.start()
            for raw in p.stdout:
                line = raw.decode(errors="replace")
                out.write(line)
                out.flush()
                sys.stdout.write(line)
                sys.stdout.flush()
                m = SUMMARY.match(line.strip())
                if m:
                    summary = m.group(1)
            rc = p.wait()
            if timed_out.is_set():
                summary = f"timed out after {timeout:.0f} s ({summary or 'no summary'})"
                rc = 124
        finally:
            if timer:
                timer.cancel()
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
    if command:
        summary = f"command exited {rc}"
    return rc, summary or f"pytest exited {rc} without a summary line", time.monotonic() - t0


# ----- main ----------------------------------------------------------------------------------

def default_root() -> Path:
    """``$XDG_CACHE_HOME/lensd/aarch64-root`` (``~/.cache`` without it): a cache that
    outlives checkouts, and outside the project tree (see step 3 above)."""
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "lensd" / "aarch64-root"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=default_root(),
                    help="the arm64 root (default: $XDG_CACHE_HOME/lensd/aarch64-root; reused between runs)")
    ap.add_argument("--fresh", action="store_true", help="delete and rebuild the root first")
    ap.add_argument("--clean", action="store_true", help="delete the root at the end (default: keep it for the next run)")
    ap.add_argument("--tests", metavar="ARGS",
                    help="pytest arguments (one string), or 'numerics' for the numerics subset; default: the whole suite")
    ap.add_argument("--command", metavar="CMD",
                    help="run CMD (sh -c, in the checkout inside the root, the venv first on PATH) instead of pytest")
    ap.add_argument("--extras", default="test,track,ros", help="extras to install (default: test,track,ros)")
    ap.add_argument("--no-data", action="store_true", help="do not mount ../shared/data (its tests skip)")
    ap.add_argument("--timeout", type=float, default=4 * 3600, help="seconds for pytest (default 4 h)")
    ap.add_argument("--keep-binfmt", action="store_true", help="leave qemu-aarch64 registered at the end")
    ap.add_argument("--mirror", action="append", default=[], help="Debian mirror for mmdebstrap (default: its own)")
    a = ap.parse_args(argv)

    t_start = time.monotonic()
    if os.geteuid() != 0:
        print("aarch64_check: needs root (chroot, mount)", file=sys.stderr)
        return 2
    root = a.root.resolve()
    build = CHECKOUT / "build"
    tmp = build / f"tmp-{os.getpid()}"
    tmp.mkdir(parents=True, exist_ok=True)
    log = build / "aarch64-check.log"
    env = dict(os.environ, TMPDIR=str(tmp))
    args, what = pytest_args(a.tests)
    if a.command:
        what = f"command: {a.command}"

    def on_signal(signum, frame):
        raise Terminated(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGHUP, on_signal)

    rc, summary, notes = 2, "", []
    lockf, locked = None, False
    try:
        ensure_host_tools(env)
        if root.exists() and mounts_under(root):
            raise SetupError(f"something is mounted under {root} already (another run, or one that was killed: "
                             f"umount them): {', '.join(mounts_under(root))}")
        with Binfmt(a.keep_binfmt):
            root.parent.mkdir(parents=True, exist_ok=True)
            # one run per root; the lock lives in build/ (nothing beside a --root elsewhere)
            lockf = open(build / f"aarch64-check-{hashlib.sha256(str(root).encode()).hexdigest()[:12]}.lock", "w")
            try:
                fcntl.flock(lockf, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                raise SetupError(f"another aarch64_check run uses {root}") from None
            locked = True
            if a.fresh and root.exists():
                say(f"--fresh: deleting {root}")
                safe_rmtree(root, root)
            if not (root / MARKER).exists():
                if root.exists():
                    safe_rmtree(root, root)  # an unfinished root
                notes.append(f"root built in {build_root(root, tmp, env, a.mirror):.0f} s")
            else:
                notes.append("root reused")
            arch = in_root(root, ["uname", "-m"], capture_output=True, text=True).stdout.strip()
            if arch != "aarch64":
                raise SetupError(f"uname -m in the root says {arch!r}, not aarch64")
            write_pip_config(root)
            copy_checkout(root)
            check_dev(root)
            safe_rmtree(root / "tmp", root)
            (root / "tmp").mkdir()
            os.chmod(root / "tmp", 0o1777)
            data = None if a.no_data else find_shared_data()
            with Mounts(root) as m:
                mount_all(m, data)
                top_up_root(root)
                notes.append(f"install {install(root, a.extras):.0f} s")
                info = in_root(root, ["python3", "-c", "import platform, sys; print(platform.machine(), sys.byteorder, platform.python_version())"],
                               capture_output=True, text=True).stdout.split()
                say(f"in the root: uname -m {arch}; python {info[2]} on {info[0]}, {info[1]}-endian; "
                    f"shared data {'mounted read-only' if data else 'not mounted (its tests skip)'}; {what}")
                rc, summary, t_py = run_pytest(root, args, log, a.timeout, a.command)
                notes.append(f"{'command' if a.command else 'pytest'} {t_py:.0f} s")
    except SetupError as e:
        print(f"aarch64_check: {e}", file=sys.stderr)
        rc, summary = 2, f"setup failed: {e}"
    except (KeyboardInterrupt, Terminated) as e:
        rc, summary = 130, f"interrupted ({e.__class__.__name__} {e})".replace(" )", ")")
    finally:
        left = mounts_under(root) if locked else []  # without the lock, the mounts are another run's
        if left:
            print(f"aarch64_check: MOUNTS LEFT under {root}: {', '.join(left)} (umount them)", file=sys.stderr)
            rc = 3
        elif locked:
            say(f"no mounts left under {root} (/proc/mounts checked)")
        if a.clean and locked and not left and root.exists():
            safe_rmtree(root, root)
            say(f"--clean: deleted {root}")
        if lockf is not None:
            lockf.close()
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"aarch64: {summary}" + ("" if rc in (0, 1) else f" [exit {rc}]"))
    print(f"wall time: {time.monotonic() - t_start:.0f} s ({', '.join(notes)})", flush=True)
    return rc


if __name__ == "__main__":
    sys.exit(main())
