"""The installed unit against systemd's own tools, and the daemon's dependencies under
the unit's MemoryDenyWriteExecute.

- ``systemd-analyze verify`` on the unit ``lensd install`` writes must print nothing at
  all (it exits 0 on warnings, so the exit status alone proves little);
- ``systemd-analyze security --offline=yes`` must score it 2.5 ("OK") or better;
- numpy, msgpack, structlog and the zenoh wheel must load and work (a zenoh session on
  loopback, a put, a get) under the seccomp filter systemd installs for
  ``MemoryDenyWriteExecute=yes``: no mmap both writable and executable, no mprotect or
  pkey_mprotect adding PROT_EXEC, no shmat with SHM_EXEC, each refused with EPERM. The
  child proves the filter is in force before it imports anything;
- where systemd runs a user manager, the same checks run in a real transient unit with
  the unit's sandbox (``systemd-run --user``); where PID 1 is not systemd (containers,
  CI), that test says so and skips, and the checks above still run.
"""
from __future__ import annotations

import io
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest
from helpers import free_port as _free_port

from lensd.cli import install as I

ROOT = Path(__file__).resolve().parents[1]
ANALYZE = shutil.which("systemd-analyze")
need_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed (.ci/run installs Debian's systemd package)")
MAX_EXPOSURE = 2.5


def _pid1() -> str:
    try:
        return Path("/proc/1/comm").read_text().strip()
    except OSError:
        return "unknown"


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("root")
    rc = I.cmd_install(type("A", (), {"root": str(root), "dry_run": False, "user": False})(), out=io.StringIO())
    assert rc == 0
    return root / "etc/systemd/system/lensd.service"


@need_analyze
def test_verify_prints_nothing(installed: Path) -> None:
    r = subprocess.run([ANALYZE, "verify", str(installed)], capture_output=True, text=True, timeout=60)
    assert (r.returncode, r.stdout, r.stderr) == (0, "", "")


@need_analyze
def test_verify_would_catch_a_broken_unit(installed: Path, tmp_path: Path) -> None:
    """The check above can fail: the same unit with a missing ExecStart binary is loud."""
    bad = tmp_path / "lensd.service"
    bad.write_text(re.sub(r"(?m)^ExecStart=\S+", "ExecStart=/nonexistent/lensd", installed.read_text()))
    r = subprocess.run([ANALYZE, "verify", str(bad)], capture_output=True, text=True, timeout=60)
    assert "/nonexistent/lensd" in r.stdout + r.stderr


def _exposure(unit: Path, *extra: str) -> float:
    r = subprocess.run([ANALYZE, *extra, "security", "--offline=yes", str(unit)], capture_output=True, text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", r.stdout)
    assert m, r.stdout + r.stderr
    return float(m.group(1))


@need_analyze
def test_security_exposure_is_ok(installed: Path, tmp_path: Path) -> None:
    score = _exposure(installed)
    assert score <= MAX_EXPOSURE, f"exposure {score} > {MAX_EXPOSURE}"
    # and a venv under /home (ProtectHome=tmpfs + read-only binds) scores the same way
    home = tmp_path / "lensd.service"
    home.write_text(I.render_unit(I.resource("unit"), ["/usr/bin/env"], I.Layout.system(), ["/home/nvidia/venv"]))
    assert _exposure(home) <= MAX_EXPOSURE
    # the score is a real measurement: without the sandbox the same unit is exposed
    bare = tmp_path / "bare.service"
    keep = ("[", "Description", "Type", "ExecStart", "User", "Group")
    bare.write_text("\n".join(line for line in installed.read_text().splitlines() if line.startswith(keep)) + "\n")
    assert _exposure(bare) > 5.0


@need_analyze
def test_user_unit_verifies(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    home = tmp_path / "home"
    (home / "run").mkdir(parents=True, mode=0o700)
    for var in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_STATE_HOME", "XDG_CACHE_HOME"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(home))
    assert I.cmd_install(type("A", (), {"root": "/", "dry_run": False, "user": True})(), out=io.StringIO()) == 0
    unit = home / ".config/systemd/user/lensd.service"
    env = dict(os.environ, HOME=str(home), XDG_RUNTIME_DIR=str(home / "run"))
    r = subprocess.run([ANALYZE, "--user", "verify", str(unit)], capture_output=True, text=True, timeout=60, env=env)
    assert (r.returncode, r.stdout, r.stderr) == (0, "", "")


# --- MemoryDenyWriteExecute ------------------------------------------------------------------

# What systemd's seccomp_memory_deny_write_execute() installs, written out as classic BPF.
SECCOMP_HARNESS = r'''
import ctypes, mmap, os, platform, struct, sys
ARCH = {"x86_64": (0xC000003E, {"mmap": 9, "mprotect": 10, "pkey_mprotect": 329, "shmat": 30}),
        "aarch64": (0xC00000B7, {"mmap": 222, "mprotect": 226, "pkey_mprotect": 288, "shmat": 196})}
audit_arch, nr = ARCH[platform.machine()]
LD, JEQ, JSET, AND, RET = 0x20, 0x15, 0x45, 0x54, 0x06
ALLOW, EPERM = 0x7FFF0000, 0x00050000 | 1
PROT_WRITE, PROT_EXEC, SHM_EXEC = 2, 4, 0o100000
ARG2 = 16 + 8 * 2  # low 32 bits of args[2] (little endian)
prog = []
def op(code, k=0, jt=0, jf=0): prog.append((code, jt, jf, k))
op(LD, 4); op(JEQ, audit_arch, 1, 0); op(RET, ALLOW)
op(LD, 0)
op(JEQ, nr["mmap"], 4, 0); op(JEQ, nr["mprotect"], 8, 0); op(JEQ, nr["pkey_mprotect"], 7, 0); op(JEQ, nr["shmat"], 10, 0)
op(RET, ALLOW)
op(LD, ARG2); op(AND, PROT_WRITE | PROT_EXEC); op(JEQ, PROT_WRITE | PROT_EXEC, 0, 1); op(RET, EPERM); op(RET, ALLOW)
op(LD, ARG2); op(JSET, PROT_EXEC, 0, 1); op(RET, EPERM); op(RET, ALLOW)
op(LD, ARG2); op(JSET, SHM_EXEC, 0, 1); op(RET, EPERM); op(RET, ALLOW)
buf = b"".join(struct.pack("HBBI", *p) for p in prog)
filt = ctypes.create_string_buffer(buf)
class Prog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_void_p)]
fprog = Prog(len(prog), ctypes.addressof(filt))
libc = ctypes.CDLL(None, use_errno=True)
assert libc.prctl(38, 1, 0, 0, 0) == 0, "PR_SET_NO_NEW_PRIVS"
if libc.prctl(22, 2, ctypes.byref(fprog), 0, 0) != 0:
    print("SECCOMP-UNAVAILABLE", os.strerror(ctypes.get_errno())); sys.exit(3)
# 1. the filter is in force: W+X mappings and adding PROT_EXEC are refused
try:
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
    print("FILTER-NOT-ENFORCED mmap"); sys.exit(4)
except PermissionError:
    pass
libc.mmap.restype = ctypes.c_void_p
libc.mmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_long]
page = libc.mmap(None, 4096, 3, 0x22, -1, 0)  # PROT_READ|WRITE, MAP_PRIVATE|ANONYMOUS
if libc.mprotect(ctypes.c_void_p(page), 4096, 5) == 0:  # READ|EXEC
    print("FILTER-NOT-ENFORCED mprotect"); sys.exit(4)
# 2. what the daemon loads, doing real work
'''

WORKLOAD = r'''
import numpy as np
a = np.random.default_rng(0).standard_normal((200, 200))
assert np.allclose(a @ np.linalg.inv(a), np.eye(200), atol=1e-6)
np.fft.rfft(a)
import msgpack, structlog, json
assert msgpack.unpackb(msgpack.packb({"a": [1, 2.5]})) == {"a": [1, 2.5]}
import zenoh
from lensd.core import chip
from lensd.io import mapfile
from lensd.bus import protocol
from lensd.bus.session import Bus
from lensd.config import ZenohConfig
ep = "tcp/127.0.0.1:%(port)d"
with Bus.open(ZenohConfig(listen=(ep,), scouting=False, gossip=False), "mdwe") as robot, \
     Bus.open(ZenohConfig(mode="client", listen=(), connect=(ep,), scouting=False, gossip=False)) as client:
    pub = robot.publisher(protocol.KEY_POWER, protocol.SCHEMA_POWER)
    pub.put(protocol.power_body(tracks={"io": 0.001}, source="model", period_s=1.0))
    replies = client.get("lensd/mdwe/power", timeout=2.0)
    assert [r.decode(protocol.SCHEMA_POWER)["tracks"] for r in replies] == [{"io": 0.001}], replies
print("WORKLOAD-OK", np.__version__, len(replies))
'''


def _workload(port: int) -> str:
    return WORKLOAD % {"port": port}


def test_numpy_and_zenoh_work_under_memory_deny_write_execute() -> None:
    if platform.machine() not in ("x86_64", "aarch64"):
        pytest.skip(f"the seccomp harness knows x86_64 and aarch64 syscall numbers, not {platform.machine()}")
    code = SECCOMP_HARNESS + _workload(_free_port())
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
    if r.returncode == 3 and "SECCOMP-UNAVAILABLE" in r.stdout:
        pytest.skip(f"seccomp filters cannot be installed here: {r.stdout.strip()}")
    assert r.returncode == 0 and "WORKLOAD-OK" in r.stdout, r.stdout + r.stderr


def test_the_harness_filter_really_bites() -> None:
    """The filter refuses what a JIT does (a W+X page): so the test above can fail."""
    if platform.machine() not in ("x86_64", "aarch64"):
        pytest.skip("see above")
    code = SECCOMP_HARNESS + textwrap.dedent('''
        import mmap
        mmap.mmap(-1, 4096, prot=mmap.PROT_WRITE | mmap.PROT_EXEC)
    ''')
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    if r.returncode == 3:
        pytest.skip("seccomp unavailable")
    assert r.returncode == 1 and "PermissionError" in r.stderr


# --- the installed unit, run by a real systemd -------------------------------------------------

# Settings whose namespace setup a systemd user manager started by this harness may be
# unable to do (seen in a sandboxed VM: 226/NAMESPACE when binding over /proc/sys,
# /proc/kmsg or /home; the notify socket hidden once /proc or /sys/fs/cgroup are
# remounted). Each is probed on its own first and dropped from the run only if it fails.
HARNESS_PROBED = ("ProtectHome=yes", "ProtectKernelTunables=yes", "ProtectKernelLogs=yes",
                  "ProtectControlGroups=yes", "ProtectProc=invisible")

HARNESS = r"""
set -u
rt=$1; shift
mount -t tmpfs tmpfs /run/systemd || { echo "MOUNT-FAILED"; exit 1; }  # private to this namespace
mkdir -p /run/systemd/system               # sd_booted(): the user manager refuses to run without it
export XDG_RUNTIME_DIR=$rt XDG_CONFIG_HOME=$rt/config
SYSTEMD_LOG_LEVEL=warning /lib/systemd/systemd --user >"$rt/manager.log" 2>&1 &
sd=$!
trap 'timeout 20 systemctl --user stop lensd >/dev/null 2>&1; kill $sd 2>/dev/null; wait $sd 2>/dev/null' EXIT
for i in $(seq 300); do systemctl --user is-system-running >/dev/null 2>&1 && break; sleep 0.05; done
echo "MANAGER $(systemctl --user is-system-running 2>&1)"
for opt in "$@"; do
  timeout 20 systemd-run --user --wait --quiet -p "$opt" /bin/sh -c "test -S $rt/systemd/notify" >/dev/null 2>&1
  echo "PROBE $? $opt"
done
"""

RUN = r"""
# every step bounded, so the EXIT trap (stop the unit, end the manager) always runs
timeout 20 systemctl --user daemon-reload
timeout 70 systemctl --user start lensd; echo "START $?"
echo "ACTIVE $(systemctl --user is-active lensd)"
timeout 30 "$PYTHON" -m lensd status "$ROBOT" --connect "$ENDPOINT" --json --timeout 5 > "$rt/status.json"; echo "STATUS $?"
timeout 20 systemctl --user reload lensd; echo "RELOAD $?"
sleep 0.5
echo "ACTIVE_AFTER_RELOAD $(systemctl --user is-active lensd)"
timeout 20 systemctl --user stop lensd; echo "STOP $?"
echo "SHOW $(systemctl --user show lensd -p Result -p ExecMainStatus -p NRestarts | tr '\n' ' ')"
"""


def _harness_missing() -> str | None:
    if os.geteuid() != 0:
        return "needs root (a private mount namespace for a systemd user manager)"
    for tool in ("unshare", "systemctl", "systemd-run"):
        if shutil.which(tool) is None:
            return f"{tool} is not installed"
    if not Path("/lib/systemd/systemd").exists():
        return "/lib/systemd/systemd is not installed"
    return None


def test_the_installed_unit_runs_under_a_real_systemd(installed: Path, tmp_path: Path) -> None:
    """Start the installed unit in a real systemd (a user manager in a private mount
    namespace: PID 1 here is not systemd), wait for READY=1 (Type=notify), ask the
    daemon for its status over zenoh, reload it (SIGHUP), stop it, and read the result.

    Differences from the unit as installed, all printed: no User=/Group=/
    SupplementaryGroups= (there is no lensd user on a test machine; the manager runs
    as root, so the empty CapabilityBoundingSet= is what keeps the daemon powerless),
    ExecStart is this interpreter with the test's config, a drop-in adds a read-only
    view of the test's files (PrivateTmp= hides /tmp), and any setting in
    HARNESS_PROBED that this manager cannot apply on its own is left out."""
    missing = _harness_missing()
    if missing:
        pytest.skip(f"cannot start a systemd manager here: {missing} (PID 1 is {_pid1()!r}; "
                    "verify, security and the MemoryDenyWriteExecute seccomp test still ran)")
    from lensd.io import mapfile, synth
    from lensd.io.eventfiles import write_events_npz
    from lensd.maps.demo import train_route_map

    data = Path(tempfile.mkdtemp(prefix="lensd-unit-", dir="/tmp"))
    rt = Path(tempfile.mkdtemp(prefix="lensd-sdtest-", dir="/run"))  # not under /tmp: PrivateTmp would hide it
    made_run_systemd = not Path("/run/systemd").exists()  # the mount point of the harness's tmpfs
    if made_run_systemd:
        Path("/run/systemd").mkdir()
    try:
        os.chmod(data, 0o755)
        pair = synth.generate_route(synth.RouteConfig(seed=3, duration_s=6.0))
        mapfile.save(train_route_map(pair, sequence_length=2), data / "a.lensmap")
        write_events_npz(data / "query.npz", pair.query.events)
        port = _free_port()
        (data / "lensd.toml").write_text(textwrap.dedent(f"""\
            robot_id = "unit"
            [device]
            backend = "sim"
            [device.sim]
            source = "events"
            path = "{data}/query.npz"
            speed = 10.0
            loop = true
            [map]
            file = "{data}/a.lensmap"
            [zenoh]
            listen = ["tcp/127.0.0.1:{port}"]
            """))
        unit_lines = installed.read_text().splitlines()
        probes = [o for o in HARNESS_PROBED if o in unit_lines]
        out = _harness(rt, HARNESS, probes)
        if "MOUNT-FAILED" in out or "MANAGER running" not in out and "MANAGER degraded" not in out:
            pytest.skip(f"a systemd user manager would not start here (PID 1 is {_pid1()!r}): {out.strip()[-300:]}")
        failing = {line.split(" ", 2)[2] for line in out.splitlines() if line.startswith("PROBE ") and line.split()[1] != "0"}
        dropped = ["User=", "Group=", "SupplementaryGroups="] + sorted(failing)
        text = []
        for line in unit_lines:
            if line.startswith(("User=", "Group=", "SupplementaryGroups=")) or line in failing:
                continue
            if line.startswith("ExecStart="):
                line = f"ExecStart={sys.executable} -m lensd run --config {data}/lensd.toml"
            text.append(line)
        udir = rt / "config/systemd/user"
        (udir / "lensd.service.d").mkdir(parents=True)
        (udir / "lensd.service").write_text("\n".join(text) + "\n")
        # PrivateTmp= hides /tmp: the test's files, and the checkout or interpreter when a
        # CI clone or a venv lives there, are bound back in read-only
        binds = [str(data)] + sorted({str(x) for x in (ROOT, Path(sys.prefix), Path(sys.base_prefix))
                                      if str(x).startswith("/tmp/")})
        (udir / "lensd.service.d/test.conf").write_text(
            f"[Service]\nEnvironment=PYTHONPATH={ROOT}\nBindReadOnlyPaths={' '.join(binds)}\n"
            f"StandardOutput=append:{rt}/out.log\nTimeoutStartSec=60\n")
        env = {"PYTHON": sys.executable, "ROBOT": "unit", "ENDPOINT": f"tcp/127.0.0.1:{port}",
               "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
        out = _harness(rt, HARNESS + RUN, [], env)
        log = (rt / "out.log").read_text() if (rt / "out.log").exists() else ""
        print(f"settings left out for this harness: {', '.join(dropped)}")
        detail = f"\n--- harness ---\n{out}\n--- daemon log ---\n{log[-3000:]}"
        assert "START 0" in out and "ACTIVE active" in out, detail
        assert "STATUS 0" in out, detail
        status = json.loads((rt / "status.json").read_text().splitlines()[0])
        assert status["state"] == "running" and status["robot_id"] == "unit", status
        assert "RELOAD 0" in out and "ACTIVE_AFTER_RELOAD active" in out, detail
        assert "configuration reloaded" in log, detail
        assert "STOP 0" in out and "Result=success" in out and "ExecMainStatus=0" in out and "NRestarts=0" in out, detail
        assert '"level": "error"' not in log, detail
    finally:
        shutil.rmtree(data, ignore_errors=True)
        shutil.rmtree(rt, ignore_errors=True)
        if made_run_systemd:
            Path("/run/systemd").rmdir()


def _harness(rt: Path, script: str, args: list[str], env: dict[str, str] | None = None) -> str:
    r = subprocess.run(["unshare", "--mount", "--propagation", "private", "bash", "-c", script, "harness", str(rt), *args],
                       capture_output=True, text=True, timeout=240, env=dict(os.environ, **(env or {})))
    return r.stdout + r.stderr
