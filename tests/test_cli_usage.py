"""The command line as a newcomer meets it: bad input gets one line and an exit code, never a
traceback; help says what each command does; progress only on a terminal; eval --json is
JSON; plots say where they went; watch behaves like a terminal tool; nothing a publisher
sends can drive the terminal."""
from __future__ import annotations

import io
import json
import queue
import sys
from pathlib import Path

import numpy as np
import pytest

from lensd import errors
from lensd.bus import protocol as P
from lensd.cli import common, run
from lensd.cli import main as cli
from lensd.cli import watch as W
from lensd.cli.main import main
from lensd.cli.text import printable
from lensd.io.frames import write_png_gray

R, Q = 16, 18
FAST = ["--features", "8", "--epochs-feat", "4", "--epochs-out", "8", "--quiet"]
EVIL = "\x1b]0;PWNED\x07\x1b[2J\x9b31m\u202e"


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("usage")
    rng = np.random.default_rng(1)
    ref = rng.integers(0, 256, (R, 7, 7))
    for name, n in (("ref", R), ("qry", Q)):
        (root / name).mkdir()
        for i in range(n):
            img = ref[i % R] if name == "ref" else np.clip(ref[i % R] + rng.normal(0, 20, (7, 7)), 0, 255)
            write_png_gray(root / name / f"images_{i:05d}.png", np.round(img).astype(np.uint8))
    gt = np.zeros((Q, R))
    gt[np.arange(Q), np.arange(Q) % R] = 1
    np.save(root / "gt.npy", gt)
    (root / "afile").write_text("not a directory\n")
    m = root / "tiny.lensmap"
    assert main(["train", "--reference", str(root / "ref"), "--out", str(m), *FAST]) == 0
    return {"root": root, "ref": root / "ref", "qry": root / "qry", "gt": root / "gt.npy", "map": m,
            "file": root / "afile"}


def _eval(d, *extra):
    return ["eval", "--map", str(d["map"]), "--query", str(d["qry"]), "--reference", str(d["ref"]),
            "--ground-truth", str(d["gt"]), *extra]


# (argv builder, exit code, a word the one line must contain)
BAD_INPUT = {
    "train --features 0": (lambda d: ["train", "--reference", str(d["ref"]), "--out", str(d["root"] / "x.lensmap"), "--features", "0"], 2, "--features"),
    "train --features abc": (lambda d: ["train", "--reference", str(d["ref"]), "--out", str(d["root"] / "x.lensmap"), "--features", "abc"], 2, "abc"),
    "train --epochs-feat -1": (lambda d: ["train", "--reference", str(d["ref"]), "--out", str(d["root"] / "x.lensmap"), "--epochs-feat", "-1"], 2, "--epochs-feat"),
    "train --out into a missing dir": (lambda d: ["train", "--reference", str(d["ref"]), "--out", str(d["root"] / "no" / "dir" / "x.lensmap")], 2, "does not exist"),
    "train --out a directory": (lambda d: ["train", "--reference", str(d["ref"]), "--out", str(d["root"])], 2, "is a directory"),
    "train a missing reference": (lambda d: ["train", "--reference", str(d["root"] / "none"), "--out", str(d["root"] / "x.lensmap")], 65, "none"),
    "eval --tolerance -1": (lambda d: _eval(d, "--tolerance", "-1"), 2, "--tolerance"),
    "eval --sequence-length longer than the queries": (lambda d: _eval(d, "--sequence-length", "1000"), 2, f"{Q} queries"),
    "eval --sequence-length -2": (lambda d: _eval(d, "--sequence-length", "-2"), 2, "--sequence-length"),
    "eval --plots on a file": (lambda d: _eval(d, "--plots", str(d["file"])), 2, "not a directory"),
    "eval --plots under a file": (lambda d: _eval(d, "--plots", str(d["file"] / "plots")), 2, "does not exist"),
    "eval --save-similarity in a missing dir": (lambda d: _eval(d, "--save-similarity", str(d["root"] / "no" / "sim")), 2, "does not exist"),
    "eval --save-similarity a directory": (lambda d: _eval(d, "--save-similarity", str(d["root"])), 2, "prefix"),
    "eval a missing map": (lambda d: ["eval", "--map", str(d["root"] / "nope.lensmap"), "--query", str(d["qry"]), "--ground-truth", str(d["gt"])], 65, "nope.lensmap"),
    "demo-data on a file": (lambda d: ["demo-data", str(d["file"])], 2, "not a directory"),
    "demo-data --seconds -5": (lambda d: ["demo-data", str(d["root"] / "demo"), "--seconds", "-5"], 2, "--seconds"),
    "demo-data --seconds 0": (lambda d: ["demo-data", str(d["root"] / "demo"), "--seconds", "0"], 2, "--seconds"),
    "demo-data --seconds nan": (lambda d: ["demo-data", str(d["root"] / "demo"), "--seconds", "nan"], 2, "--seconds"),
    "demo-data --seed -1": (lambda d: ["demo-data", str(d["root"] / "demo"), "--seed", "-1"], 2, "--seed"),
    "map import --sequence-length -3": (lambda d: ["map", "import", str(d["file"]), "--sequence-length", "-3"], 2, "--sequence-length"),
    "map import a non-.pth": (lambda d: ["map", "import", str(d["file"]), "--out", str(d["root"] / "imp.lensmap")], 65, "afile"),
    "map info a missing file": (lambda d: ["map", "info", str(d["root"] / "nope.lensmap")], 65, "nope.lensmap"),
    "watch --count 0": (lambda d: ["watch", "--count", "0"], 2, "--count"),
    "run --set an unknown key": (lambda d: ["run", "--set", "matcher.topk=3"], 78, "did you mean 'matcher.top_k'"),
    "run --set a bad value": (lambda d: ["run", "--set", "matcher.top_k=0"], 78, "matcher.top_k"),
    "run --set without =": (lambda d: ["run", "--set", "nonsense"], 2, "KEY=VALUE"),
    "run --set and --robot-id": (lambda d: ["run", "--set", "robot_id=a", "--robot-id", "b"], 2, "--robot-id"),
    "run --map-dir on a file": (lambda d: ["run", "--map-dir", str(d["file"])], 2, "not a directory"),
    "run --map-dir missing": (lambda d: ["run", "--map-dir", str(d["root"] / "nomaps")], 2, "does not exist"),
    "run --speed 0": (lambda d: ["run", "--speed", "0"], 2, "--speed"),
    "run --config missing": (lambda d: ["run", "--config", str(d["root"] / "none.toml")], 78, "none.toml"),
    "map push a missing file": (lambda d: ["map", "push", str(d["root"] / "nope.lensmap"), "r1"], 65, "nope.lensmap"),
    "map push a non-map": (lambda d: ["map", "push", str(d["file"]), "r1"], 65, "afile"),
    "status --timeout -1": (lambda d: ["status", "r1", "--timeout", "-1"], 2, "--timeout"),
    "an unknown command": (lambda d: ["bogus"], 2, "bogus"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUT))
def test_bad_input_is_one_line_and_an_exit_code(data, capsys, case):
    build, code, needle = BAD_INPUT[case]
    assert main(build(data)) == code
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err + cap.out
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1, cap.err
    assert lines[0].startswith("lensd") and needle in lines[0], lines[0]


def test_a_bug_is_one_line_and_exit_70_with_the_traceback_only_on_request(capsys, monkeypatch):
    def broken(_args):
        raise KeyError("oops")

    monkeypatch.delenv("LENSD_DEBUG", raising=False)
    assert common.run_command(broken, None) == errors.EX_SOFTWARE
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "KeyError" in err and "Traceback" not in err
    monkeypatch.setenv("LENSD_DEBUG", "1")
    assert common.run_command(broken, None) == errors.EX_SOFTWARE
    assert "Traceback" in capsys.readouterr().err


@pytest.mark.parametrize("exc", [errors.UsageError("u"), errors.DataError("d"), errors.OutputError("o"),
                                 errors.missing_package("x", "y", "tools"), errors.LensdError("l")])
def test_every_lensd_error_exits_with_its_own_code(capsys, exc):
    def raises(_args):
        raise exc

    assert common.run_command(raises, None) == exc.exit_code
    assert capsys.readouterr().err.strip() == f"lensd: {exc}"


def test_error_lines_escape_control_characters(capsys):
    def raises(_args):
        raise errors.DataError(f"bad name {EVIL}")

    common.run_command(raises, None)
    err = capsys.readouterr().err
    assert "\x1b" not in err and "\x07" not in err and "\x9b" not in err and "\\x1b" in err


# --- help ------------------------------------------------------------------------------------


def _commands():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, p in sub.choices.items():
        nested = [a for a in p._actions if a.__class__.__name__ == "_SubParsersAction"]
        if nested:
            for sname, sp in nested[0].choices.items():
                yield f"{name} {sname}", sp
        yield name, p


@pytest.mark.parametrize("name", [n for n, _ in _commands()])
def test_every_command_has_a_description_helped_options_and_the_exit_codes(name):
    p = dict(_commands())[name]
    text = p.format_help()
    assert p.description, name
    for code in errors.EXIT_CODES:
        assert f"\n  {code:<4d}" in text, (name, code)
    for action in p._actions:
        if action.option_strings and action.dest != "help":
            assert action.help, (name, action.option_strings)


def test_lensd_alone_prints_the_help_not_required_cmd(capsys):
    assert main([]) == 2
    cap = capsys.readouterr()
    assert "usage: lensd" in cap.out and "commands:" in cap.out and "exit status:" in cap.out
    assert "required" not in cap.out + cap.err


def test_defaults_and_units_are_in_the_help():
    text = dict(_commands())["eval"].format_help()
    assert "--tolerance PLACES" in text and "(default: 3)" in text
    text = dict(_commands())["demo-data"].format_help()
    assert "seconds" in text and "(default: 90.0)" in text


# --- progress ----------------------------------------------------------------------------------


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_only_on_a_terminal_and_not_under_systemd(monkeypatch):
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    pipe = io.StringIO()
    p = common.Progress(stream=pipe)
    p(5, 10, "route"), p.stage(1, 2, "x"), p.done()
    assert pipe.getvalue() == ""
    tty = _Tty()
    p = common.Progress(stream=tty)
    p(10, 10, "route")
    p.stage(2, 4, "loading")
    assert "route" in tty.getvalue() and "10/10" in tty.getvalue() and "[2/4] loading" in tty.getvalue()
    monkeypatch.setenv("JOURNAL_STREAM", "8:1234")
    journal = _Tty()
    common.Progress(stream=journal)(1, 2, "route")
    assert journal.getvalue() == ""


def test_route_generation_reports_progress_up_to_its_total():
    from lensd.io import synth

    calls = []
    synth.generate_route(synth.RouteConfig(seed=3, duration_s=4.0), progress=lambda d, t, w: calls.append((d, t, w)))
    assert calls and {w for *_, w in calls} == {"route"}
    done = [d for d, _, _ in calls]
    assert done == sorted(done) and done[-1] == calls[-1][1] and len(set(t for _, t, _ in calls)) == 1


# --- eval ----------------------------------------------------------------------------------------


def test_eval_json_is_the_only_thing_on_stdout(data, capsys):
    assert main(_eval(data, "--sequence-length", "3", "--json")) == 0
    cap = capsys.readouterr()
    obj = json.loads(cap.out)  # the whole of stdout
    assert obj["sequence_length"] == 3 and "lens" in obj and "sad" in obj
    assert "R@1" in cap.err  # the table went to stderr


def test_eval_plots_are_written_and_named(data, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    out = tmp_path / "plots"
    assert main(_eval(data, "--sequence-length", "3", "--plots", str(out))) == 0
    said = capsys.readouterr().out
    names = ("similarity_lens.png", "similarity_sad.png", "pr_curve.png", "recall_at_n.png")
    for n in names:
        assert (out / n).stat().st_size > 1000
        assert str(out / n) in said


def test_eval_plots_without_matplotlib_fail_with_the_install_command(data, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # "not installed": import raises ImportError
    assert main(_eval(data, "--plots", str(tmp_path / "p"))) == errors.EX_UNAVAILABLE
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pip install 'lensd[tools]'" in err
    assert not (tmp_path / "p").exists()


# --- watch and status ------------------------------------------------------------------------------


def _place(robot="r1", name="corridor-3", map_id="9f2c01ab9f2c01ab", **kw):
    body = dict(bin=1, bin_start_us=0, bin_end_us=1_000_000, status="ok", place=42, name=name, position=(1.0, 2.0),
                score=0.9, margin=0.1, top_k=[(42, 0.9)], warmup=False, bins_seen=9, sequence_length=4, spikes=30,
                map_id=map_id, closed_mono=1.0, input_events=10, latency_ms=0.5)
    body.update(kw)
    return P.stamp(P.place_body(**body), schema=P.SCHEMA_PLACE, robot_id=robot, seq=0)


@pytest.mark.parametrize("id_len", [24, 40, 64])  # 64: the longest robot id allowed
def test_ids_are_never_cut_at_120_columns_names_are(id_len):
    s = W.WatchState()
    long_robot = "robot-" + "x" * (id_len - 6)
    s.on_message(f"lensd/{long_robot}/place", _place(long_robot, name="n" * 80), now=1.0)
    lines = W.render_table(s, now=2.0, width=120)
    row = next(line for line in lines if line.startswith("robot-"))
    assert long_robot in row and "9f2c01ab9f2c01ab" in row
    assert max(len(line) for line in lines) <= 120 and "n" * 80 not in row and "~" in row
    header = lines[0].split()
    assert {"ROBOT", "STATE", "PLACE", "SCORE", "MAP"} <= set(header)
    if id_len <= 40:
        assert "MARGIN" in header and "AGE" in header


def test_control_characters_never_reach_the_terminal():
    s = W.WatchState()
    s.on_message("lensd/r1/place", _place(name=EVIL, map_id=EVIL), now=1.0)
    status = {"schema": P.SCHEMA_STATUS, "robot_id": EVIL, "state": EVIL, "version": EVIL,
              "device": {"backend": "sim", "name": EVIL, "detail": EVIL}, "map": {"map_id": EVIL, "source": EVIL},
              "counters": {EVIL: 1}, "last_error": EVIL}  # as a hostile publisher could send it
    text = "\n".join(W.render_table(s, now=2.0) + W.render_status(status))
    for ch in ("\x1b", "\x07", "\x9b", "\u202e"):
        assert ch not in text
    assert "\\x1b]0;PWNED\\x07" in text


class _Sample:
    def __init__(self, key, msg):
        self.key, self._msg, self.kind = key, msg, "put"

    def decode(self):
        return self._msg


def test_first_frame_shows_what_the_initial_query_found():
    events: queue.Queue = queue.Queue()
    events.put(("reply", _Sample("lensd/r1/place", _place())))
    out = io.StringIO()
    W.watch_loop(events, W.WatchState(), as_json=False, count=None, duration=0.05, title="t", out=out, err=io.StringIO())
    first = out.getvalue().split("\n\n")[0]
    assert "r1" in first and "(no robot seen yet)" not in first and "\x1b" not in first


def test_screen_uses_the_alternate_screen_and_restores_it():
    tty = _Tty()
    screen = W.Screen(tty, tty=True)
    screen.draw(["frame 1"])
    screen.draw(["frame 2"])
    screen.close()
    text = tty.getvalue()
    assert text.startswith(W.Screen.ENTER) and text.count(W.Screen.ENTER) == 1
    assert W.Screen.LEAVE in text and text.endswith("frame 2\n")  # the last frame, once, on the normal screen
    pipe = io.StringIO()
    W.Screen(pipe).draw(["a"])
    assert pipe.getvalue() == "a\n\n"


def test_printable():
    assert printable("plain é 東") == "plain é 東"
    assert printable("a\tb\nc") == "a b c"
    assert printable("a\nb", keep_newlines=True) == "a\nb"
    assert printable("\x1b[31m\x7f\x9b") == "\\x1b[31m\\x7f\\x9b"


# --- run: configuration from the command line, the environment; one daemon per robot id ---------


def test_run_set_overrides_reach_the_configuration(tmp_path):
    from lensd.config import load_config

    args = cli.build_parser().parse_args(["run", "--set", "matcher.top_k=3", "--set", "robot_id=r7", "--speed", "2",
                                          "--set", 'zenoh.listen=["tcp/127.0.0.1:7600"]'])
    cfg = load_config(run._config_path(args), run._run_overrides(args))
    assert (cfg.matcher.top_k, cfg.robot_id, cfg.device.sim.speed, cfg.zenoh.listen) == (3, "r7", 2.0, ("tcp/127.0.0.1:7600",))


def test_no_scouting_overrides_a_file_that_turns_scouting_on(tmp_path):
    from lensd.config import load_config

    f = tmp_path / "scout.toml"
    f.write_text("[zenoh]\nscouting = true\n")
    for argv, want in ((["run", "--config", str(f)], True), (["run", "--config", str(f), "--no-scouting"], False)):
        args = cli.build_parser().parse_args(argv)
        assert load_config(run._config_path(args), run._run_overrides(args)).zenoh.scouting is want


def test_run_honours_lensd_config_and_config_wins_over_it(tmp_path, monkeypatch):
    from lensd.config import load_config

    env_file, arg_file = tmp_path / "env.toml", tmp_path / "arg.toml"
    env_file.write_text('robot_id = "fromenv"\n')
    arg_file.write_text('robot_id = "fromarg"\n')
    monkeypatch.setenv("LENSD_CONFIG", str(env_file))
    args = cli.build_parser().parse_args(["run"])
    assert load_config(run._config_path(args), run._run_overrides(args)).robot_id == "fromenv"
    args = cli.build_parser().parse_args(["run", "--config", str(arg_file)])
    assert load_config(run._config_path(args), {}).robot_id == "fromarg"
    monkeypatch.setenv("LENSD_CONFIG", str(tmp_path / "missing.toml"))
    assert main(["run"]) == errors.EX_CONFIG  # asked for, and not there: refused, not ignored


def test_a_second_daemon_under_a_taken_robot_id_refuses(tmp_path):
    import socket

    from lensd.bus.session import Bus
    from lensd.config import ConfigError, ZenohConfig, load_config
    from lensd.daemon.service import Daemon

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    first = Bus.open(ZenohConfig(listen=(ep,), scouting=False, gossip=False), "twin")
    try:
        first.liveliness_token()
        opened = []
        cfg = load_config(None, {"robot_id": "twin", "zenoh.listen": [], "zenoh.connect": [ep]})
        d = Daemon(cfg, device_factory=lambda c: opened.append(c) or pytest.fail("must not open a device"))
        with pytest.raises(ConfigError, match="already on the bus"):
            d.run()
        assert not opened
        other = Daemon(load_config(None, {"robot_id": "other", "zenoh.listen": [], "zenoh.connect": [ep]}),
                       device_factory=lambda c: (_ for _ in ()).throw(errors.UnavailableError("no device here")))
        with pytest.raises(errors.UnavailableError):  # a free id gets past the check, to the device
            other.run()
    finally:
        first.close()


def test_run_with_a_missing_source_path_is_one_error_line_before_any_build(tmp_path):
    import os
    import socket
    import subprocess

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, LENSD_CACHE_DIR=str(tmp_path / "cache"), PYTHONPATH=str(Path(cli.__file__).parents[2]))
    r = subprocess.run([sys.executable, "-m", "lensd", "run", "--listen", f"tcp/127.0.0.1:{port}", "--source", "events",
                        "--source-path", str(tmp_path / "none.npz")], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == errors.EX_DATAERR
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("lensd: ") and "none.npz" in r.stderr.strip().splitlines()[-1]
    assert "building the demo route" not in r.stderr and not (tmp_path / "cache").exists()


def test_the_readme_lists_every_exit_status():
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    for code, text in errors.EXIT_CODES.items():
        assert f"| {code} | {text} |" in readme, code


@pytest.mark.parametrize("how", ["SIGTERM", "SIGINT"])
def test_watch_on_a_terminal_restores_it_on_sigterm_and_ctrl_c(tmp_path, how):
    """In a real pseudo-terminal: the alternate screen is entered, and left again (cursor
    back on) when the watch is stopped by a signal; exit 0, no traceback."""
    import os
    import pty
    import select
    import signal as sig
    import socket
    import subprocess
    import time

    from lensd.bus.session import Bus
    from lensd.config import ZenohConfig

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    robot = Bus.open(ZenohConfig(listen=(ep,), scouting=False, gossip=False), "r1")
    master, slave = pty.openpty()
    try:
        robot.liveliness_token()
        env = dict(os.environ, PYTHONPATH=str(Path(cli.__file__).parents[2]), TERM="xterm")
        p = subprocess.Popen([sys.executable, "-m", "lensd", "watch", "--connect", ep], stdin=slave, stdout=slave,
                             stderr=slave, env=env, close_fds=True)
        os.close(slave)
        seen = b""

        def read_for(seconds, until=None):
            nonlocal seen
            end = time.monotonic() + seconds
            while time.monotonic() < end and not (until and until in seen):
                r, _, _ = select.select([master], [], [], 0.1)
                if r:
                    try:
                        seen += os.read(master, 65536)
                    except OSError:  # the child closed the terminal
                        return

        read_for(20, b"r1")
        assert W.Screen.ENTER.encode() in seen and b"r1" in seen, seen[-500:]
        p.send_signal(sig.SIGTERM if how == "SIGTERM" else sig.SIGINT)
        assert p.wait(timeout=10) == 0
        read_for(1)
        tail = seen[seen.rindex(W.Screen.ENTER.encode()):]
        assert W.Screen.LEAVE.encode() in tail and b"Traceback" not in seen
    finally:
        os.close(master)
        robot.close()
