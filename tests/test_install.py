"""``lensd install`` / ``uninstall`` into a temporary root: files, idempotence, dry run,
an edited configuration, maps kept; the udev rule parsed key by key."""
from __future__ import annotations

import argparse
import io
import re
import shutil
import stat
import tempfile
from pathlib import Path

import pytest

from lensd.cli import install as I
from lensd.config import load_config

ROOT = Path(__file__).resolve().parents[1]
VENV_LENSD = ["/opt/lensd/bin/lensd"]


def _args(**kw) -> argparse.Namespace:
    base = {"root": "/", "dry_run": False, "user": False, "purge": False}
    base.update(kw)
    return argparse.Namespace(**base)


def _run(fn, **kw) -> tuple[int, str]:
    out = io.StringIO()
    rc = fn(_args(**kw), out=out)
    return rc, out.getvalue()


def _snapshot(root: Path) -> dict[str, tuple[int, bytes | None]]:
    snap: dict[str, tuple[int, bytes | None]] = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        snap[str(p.relative_to(root))] = (st.st_mode, p.read_bytes() if p.is_file() else None)
    return snap


@pytest.fixture
def root(tmp_path: Path) -> Path:
    r = tmp_path / "root"
    r.mkdir()
    return r


def test_install_writes_everything_then_a_second_run_changes_nothing(root: Path) -> None:
    rc, text = _run(I.cmd_install, root=str(root))
    assert rc == 0, text
    unit = root / "etc/systemd/system/lensd.service"
    for rel in ("etc/systemd/system/lensd.service", "etc/lensd/lensd.toml", "etc/udev/rules.d/60-lensd-speck.rules",
                "etc/sysusers.d/lensd.conf", "usr/local/share/doc/lensd/protocol.md"):
        assert (root / rel).is_file(), rel
    for rel in ("var/lib/lensd/maps", "var/cache/lensd"):
        assert (root / rel).is_dir(), rel
    # the unit runs the lensd that ran the installer, with the installed config
    cmd = " ".join(I.lensd_command())
    assert f"ExecStart={cmd} run --config /etc/lensd/lensd.toml" in unit.read_text()
    assert "Documentation=file:///usr/local/share/doc/lensd/protocol.md" in unit.read_text()
    # the shipped config is installed as it is, and it is a valid configuration
    assert (root / "etc/lensd/lensd.toml").read_text() == (ROOT / "config/lensd.toml").read_text()
    load_config(root / "etc/lensd/lensd.toml")
    # nothing may run against the host's systemd under --root, and it says why
    assert "skipped      systemctl daemon-reload  (installing under --root" in text
    assert "next (on the target system): systemctl enable --now lensd" in text
    before = _snapshot(root)

    rc, text2 = _run(I.cmd_install, root=str(root))
    assert rc == 0
    assert _snapshot(root) == before
    assert "nothing to do: everything is already installed" in text2
    assert "wrote" not in text2 and "created" not in text2
    assert text2.count("unchanged") == 4


def test_dry_run_touches_nothing_and_names_every_file_and_command(root: Path) -> None:
    rc, text = _run(I.cmd_install, root=str(root), dry_run=True)
    assert rc == 0
    assert list(root.iterdir()) == []
    for path in ("/etc/systemd/system/lensd.service", "/etc/lensd/lensd.toml", "/etc/udev/rules.d/60-lensd-speck.rules",
                 "/etc/sysusers.d/lensd.conf", "/var/lib/lensd/maps", "systemctl daemon-reload", "udevadm control --reload",
                 "systemd-sysusers"):
        assert path in text, path
    assert "would write" in text and "wrote " not in text
    # and after an install, a dry run of the uninstall touches nothing either
    _run(I.cmd_install, root=str(root))
    before = _snapshot(root)
    rc, text = _run(I.cmd_uninstall, root=str(root), dry_run=True, purge=True)
    assert rc == 0 and _snapshot(root) == before
    assert "would remove /etc/systemd/system/lensd.service" in text.replace("  ", " ").replace("  ", " ")


def test_an_edited_config_survives_install_and_uninstall(root: Path) -> None:
    _run(I.cmd_install, root=str(root))
    cfg = root / "etc/lensd/lensd.toml"
    edited = cfg.read_text().replace("# robot_id = \"r1\"", "robot_id = \"rover-7\"")
    assert edited != cfg.read_text()
    cfg.write_text(edited)
    rc, text = _run(I.cmd_install, root=str(root))
    assert rc == 0 and cfg.read_text() == edited
    assert "kept         /etc/lensd/lensd.toml  (exists; never overwritten (it differs from the shipped default" in text
    rc, text = _run(I.cmd_uninstall, root=str(root))
    assert rc == 0 and cfg.read_text() == edited


def test_uninstall_keeps_maps_and_config_and_purge_removes_them(root: Path) -> None:
    _run(I.cmd_install, root=str(root))
    m = root / "var/lib/lensd/maps/route.lensmap"
    m.write_bytes(b"not really a map")
    rc, text = _run(I.cmd_uninstall, root=str(root))
    assert rc == 0, text
    assert not (root / "etc/systemd/system/lensd.service").exists()
    assert not (root / "etc/udev/rules.d/60-lensd-speck.rules").exists()
    assert not (root / "etc/sysusers.d/lensd.conf").exists()
    assert not (root / "usr/local/share/doc/lensd").exists()
    assert m.read_bytes() == b"not really a map"
    assert (root / "etc/lensd/lensd.toml").is_file()
    assert "maps kept (--purge removes it)" in text
    rc, text = _run(I.cmd_uninstall, root=str(root))
    assert "nothing to do" in text
    # a certificate the admin put beside the config is not ours to delete
    (root / "etc/lensd/robot.key").write_text("secret")
    rc, text = _run(I.cmd_uninstall, root=str(root), purge=True)
    assert rc == 0
    assert not m.exists() and not (root / "var/lib/lensd").exists() and not (root / "var/cache/lensd").exists()
    assert not (root / "etc/lensd/lensd.toml").exists()
    assert (root / "etc/lensd/robot.key").read_text() == "secret"
    assert "not empty: left as is" in text


def test_commands_run_only_where_systemd_runs_and_only_on_change(root: Path) -> None:
    ran: list[list[str]] = []

    def which(name: str) -> str:
        return "/usr/bin/" + name

    steps = I.plan_install("/", command=VENV_LENSD, systemd=True, which=which)
    runs = [s.argv for s in steps if s.kind == "run" and s.state == "run"]
    # planned against the real /, with systemd said to be running: all four commands
    assert ["systemctl", "daemon-reload"] in runs and ["udevadm", "control", "--reload"] in runs
    assert ["systemd-sysusers", "/etc/sysusers.d/lensd.conf"] in runs
    no_systemd = I.plan_install("/", command=VENV_LENSD, systemd=False, which=which)
    assert all(s.state == "skip" and "PID 1 is not systemd" in s.note for s in no_systemd if s.kind == "run")
    # carrying a plan out under a root, with a recorder as the runner
    steps = I.plan_install(str(root), command=VENV_LENSD, systemd=True, which=which)
    assert I.apply(steps, str(root), run=lambda argv: ran.append(argv) or 0) == []
    assert ran == []  # --root never runs commands


def test_a_venv_under_home_gets_a_read_only_view_not_protecthome_yes() -> None:
    layout = I.Layout.system()
    text = I.render_unit(I.resource("unit"), ["/home/nvidia/venv/bin/lensd"], layout, ["/home/nvidia/venv"])
    assert "ProtectHome=tmpfs" in text and "BindReadOnlyPaths=/home/nvidia/venv" in text
    assert "ProtectHome=yes" not in text
    text = I.render_unit(I.resource("unit"), VENV_LENSD, layout, [])
    assert "ProtectHome=yes" in text and "BindReadOnlyPaths" not in text
    assert "ExecStart=/opt/lensd/bin/lensd run --config /etc/lensd/lensd.toml" in text


def test_runtime_paths_and_the_unreachable_home_warning() -> None:
    paths = I.runtime_paths(["/home/x/venv/bin/lensd"])
    assert all(any(p == h or p.startswith(h + "/") for h in I.HOME_DIRS) for p in paths)
    assert "/home/x/venv" in paths
    base = Path(tempfile.mkdtemp(dir="/tmp"))  # /tmp is o+x; pytest's tmp_path parent is 0700
    try:
        base.chmod(0o755)
        closed = base / "closed"
        (closed / "venv").mkdir(parents=True)
        closed.chmod(0o750)
        assert I.unreachable_by_others(str(closed / "venv")) == f"{closed} (mode 0750)"
        closed.chmod(0o755)
        assert I.unreachable_by_others(str(closed / "venv")) is None
    finally:
        shutil.rmtree(base)


def test_user_install_keeps_to_the_home_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    home = tmp_path / "home"
    home.mkdir()
    for var in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_STATE_HOME", "XDG_CACHE_HOME"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(home))
    rc, text = _run(I.cmd_install, user=True)
    assert rc == 0, text
    unit = (home / ".config/systemd/user/lensd.service").read_text()
    assert "WantedBy=default.target" in unit
    for key in ("User=", "PrivateDevices=", "DeviceAllow=", "SupplementaryGroups=", "network-online"):
        assert key not in unit, key
    assert "MemoryDenyWriteExecute=yes" in unit
    cfg = load_config(home / ".config/lensd/lensd.toml")
    assert cfg.map.dir == str(home / ".local/state/lensd/maps")
    assert (home / ".local/state/lensd/maps").is_dir()
    assert "udev" not in text  # a user cannot install udev rules
    rc, text = _run(I.cmd_install, user=True)
    assert "nothing to do" in text


def test_install_refuses_an_unwritable_target_with_one_line(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (root / "etc").write_text("a file where /etc should be a directory")  # fails for root too
    rc = I.cmd_install(_args(root=str(root)), out=io.StringIO())
    err = capsys.readouterr().err
    assert rc == 73  # EX_CANTCREAT
    assert err.startswith("lensd install: cannot write ") and err.count("\n") == 1 and "Traceback" not in err


# --- the udev rule ---------------------------------------------------------------------------

MATCH_OPS = ("==", "!=")
ASSIGN_OPS = ("=", "+=", "-=", ":=")
# udev(7): keys, and whether each may match, assign, or both; {attr} where it takes one.
UDEV_KEYS = {
    "ACTION": "m", "DEVPATH": "m", "KERNEL": "m", "KERNELS": "m", "NAME": "ma", "SYMLINK": "ma",
    "SUBSYSTEM": "m", "SUBSYSTEMS": "m", "DRIVER": "m", "DRIVERS": "m", "ATTR": "ma", "ATTRS": "m",
    "SYSCTL": "ma", "ENV": "ma", "CONST": "m", "TAG": "ma", "TAGS": "m", "TEST": "m", "PROGRAM": "m",
    "RESULT": "m", "OWNER": "a", "GROUP": "a", "MODE": "a", "SECLABEL": "a", "RUN": "a", "LABEL": "a",
    "GOTO": "a", "IMPORT": "m", "OPTIONS": "a",
}
_PAIR = re.compile(r'\s*(?P<key>[A-Z]+)(\{(?P<attr>[^}]+)\})?\s*(?P<op>==|!=|\+=|-=|:=|=)\s*"(?P<value>[^"]*)"\s*(,|$)')


def parse_udev_rules(text: str) -> list[list[tuple[str, str | None, str, str]]]:
    """Each rule line as (key, attr, op, value) tuples; raises on anything malformed."""
    rules = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        pos, pairs = 0, []
        while pos < len(line):
            m = _PAIR.match(line, pos)
            assert m, f"line {n}: cannot parse from column {pos}: {line[pos:]!r}"
            pairs.append((m["key"], m["attr"], m["op"], m["value"]))
            pos = m.end()
        rules.append(pairs)
    return rules


def test_udev_rule_is_narrow_and_every_key_is_known() -> None:
    text = (ROOT / "systemd/60-lensd-speck.rules").read_text()
    rules = parse_udev_rules(text)
    assert rules
    labels, gotos = set(), set()
    device_rules = []
    for pairs in rules:
        for key, attr, op, value in pairs:
            assert key in UDEV_KEYS, key
            allowed = UDEV_KEYS[key]
            assert (op in MATCH_OPS and "m" in allowed) or (op in ASSIGN_OPS and "a" in allowed), (key, op)
            if key in ("ATTR", "ATTRS", "ENV"):
                assert attr, key
            if key == "MODE":
                assert re.fullmatch(r"0[0-7]{3}", value) and not int(value, 8) & 0o007, f"MODE={value} gives others access"
            if key == "LABEL":
                labels.add(value)
            if key == "GOTO":
                gotos.add(value)
        vendors = [v for k, a, o, v in pairs if k == "ATTR" and a == "idVendor" and o == "=="]
        if vendors:
            device_rules.append((vendors[0], pairs))
    assert gotos <= labels
    assert 'MODE="0666"' not in text
    assert {v for v, _ in device_rules} == {"337d", "04b4"}
    for vendor, pairs in device_rules:
        assigned = {(k, o, v) for k, a, o, v in pairs if o in ASSIGN_OPS}
        assert ("GROUP", "=", "plugdev") in assigned and ("MODE", "=", "0660") in assigned
        assert ("TAG", "+=", "uaccess") in assigned
        if vendor == "04b4":  # Cypress: only the FX3 boot loader, never the whole vendor
            assert ("ATTR", "idProduct", "==", "00f3") in [(k, a, o, v) for k, a, o, v in pairs]
    # the Cypress line carries its reason
    assert re.search(r"#.*04b4.*boot loader", text, re.S)


def test_the_udev_parser_rejects_what_udev_would() -> None:
    with pytest.raises(AssertionError):
        parse_udev_rules('ATTR{idVendor}=="337d", MODE=0660')  # unquoted value
    rules = parse_udev_rules('ATTR{idVendor}=="337d", WHATEVER="x"')
    assert rules[0][1][0] not in UDEV_KEYS


def test_shipped_files_are_packaged() -> None:
    share = ROOT / "lensd" / "share"
    for name, (packaged, in_tree) in I._RESOURCES.items():
        assert (share / packaged).resolve() == (ROOT / in_tree).resolve(), name
        assert I.resource(name) == (ROOT / in_tree).read_text()
    assert 'share/*' in (ROOT / "pyproject.toml").read_text()
    assert stat.S_ISLNK((share / "lensd.toml").lstat().st_mode)


def test_settings_newer_than_the_target_systemd_are_left_out() -> None:
    layout = I.Layout.system()
    old = I.render_unit(I.resource("unit"), VENV_LENSD, layout, [], systemd=245)  # JetPack 5
    assert not [line for line in old.splitlines() if line.startswith("ProtectProc")]
    assert "# ProtectProc= needs systemd 247; this one is 245: left out" in old
    new = I.render_unit(I.resource("unit"), VENV_LENSD, layout, [], systemd=249)  # JetPack 6
    assert "ProtectProc=invisible" in new.splitlines()
    assert I.systemd_version(lambda argv: "systemd 245 (245.4-4ubuntu3.24)\n+PAM +AUDIT\n") == 245
    assert I.systemd_version(lambda argv: "") is None


# --- issue 19 ---------------------------------------------------------------------------------

def _exec_start(unit: str) -> str:
    return next(ln for ln in unit.splitlines() if ln.startswith("ExecStart="))


def test_execstart_escapes_percent_and_dollar_so_systemd_runs_that_very_lensd(tmp_path: Path) -> None:
    """issue 19: a venv at ``.../v e%n$v/bin`` gave a unit that ran something else."""
    venv = tmp_path / "v e%n$v" / "bin"
    venv.mkdir(parents=True)
    exe = venv / "lensd"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    arg = str(tmp_path / "a$HOME%h\"q'x")
    unit = I.render_unit(I.resource("unit"), [str(exe), arg], I.Layout.system())
    line = _exec_start(unit)
    assert "%%n" in line and '\\"q' in line and "$$HOME%%h" in line, line
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed: the unit's quoting was checked by text only")
    import subprocess

    probe = tmp_path / "probe.service"
    probe.write_text("[Service]\n" + line + "\n")
    r = subprocess.run(["systemd-analyze", "verify", str(probe)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "not executable" not in r.stderr, r.stderr


def test_uninstall_purge_removes_a_symlinked_state_dir_as_a_link_and_keeps_its_target(root: Path) -> None:
    """issue 19: --purge with /var/lib/lensd a symbolic link exited 73 (rmtree on a link)."""
    elsewhere = root.parent / "data-lensd"
    (elsewhere / "maps").mkdir(parents=True)
    (elsewhere / "maps" / "keep.lensmap").write_bytes(b"x")
    (root / "var/lib").mkdir(parents=True)
    (root / "var/lib/lensd").symlink_to(elsewhere)
    steps = I.plan_uninstall(str(root), purge=True, systemd=False)
    link = next(s for s in steps if s.target == "/var/lib/lensd")
    assert link.kind == "remove" and "symbolic link" in link.note
    I.apply(steps, str(root))
    assert not (root / "var/lib/lensd").is_symlink() and (elsewhere / "maps" / "keep.lensmap").exists()


def test_install_under_root_refuses_a_symlink_that_leads_out_of_the_root(root: Path) -> None:
    """issue 19: with <root>/etc/lensd -> /somewhere, lensd.toml was written outside the root."""
    outside = root.parent / "outside"
    outside.mkdir()
    (root / "etc").mkdir(parents=True, exist_ok=True)
    (root / "etc/lensd").symlink_to(outside)
    with pytest.raises(I.InstallError, match="symbolic link that leads out of the root") as e:
        I.plan_install(str(root), command=["/opt/lensd/bin/lensd"], systemd=False)
    assert e.value.exit_code == 73 and str(root / "etc/lensd") in str(e.value)
    assert list(outside.iterdir()) == []
    inside = root / "srv-lensd"
    inside.mkdir()
    (root / "etc/lensd").unlink()
    (root / "etc/lensd").symlink_to(inside)  # a relative-in-host link that stays inside: fine
    I.apply(I.plan_install(str(root), command=["/opt/lensd/bin/lensd"], systemd=False), str(root))
    assert (inside / "lensd.toml").exists()


def test_discovery_the_udev_rule_and_udevadm_trigger_use_one_list_of_ids() -> None:
    """issue 19: discovery looked for 337d, 04b4 (every Cypress device) and 152a; the rule
    granted 337d and 04b4:00f3."""
    from lensd.core.usbids import DEFAULT_ID_TEXTS, DEVKIT_USB_IDS, matches, udev_rule_ids

    rule = (ROOT / "systemd/60-lensd-speck.rules").read_text()
    assert udev_rule_ids(rule) == set(DEVKIT_USB_IDS)
    assert load_config(None).device.speck.vendor_ids == DEFAULT_ID_TEXTS
    assert matches(DEVKIT_USB_IDS, "04b4", "00f3") and not matches(DEVKIT_USB_IDS, "04b4", "0003")
    assert not matches(DEVKIT_USB_IDS, "152a", "0001") and matches(DEVKIT_USB_IDS, "337d", "5bc9")
    runs = [s.argv for s in I.plan_install("/", command=["/opt/lensd/bin/lensd"], systemd=True, which=lambda c: c)
            if s.kind == "run" and s.argv[:2] == ["udevadm", "trigger"]]
    assert runs == [["udevadm", "trigger", "--subsystem-match=usb", "--attr-match=idVendor=337d"],
                    ["udevadm", "trigger", "--subsystem-match=usb", "--attr-match=idVendor=04b4", "--attr-match=idProduct=00f3"]]
