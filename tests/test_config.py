"""Configuration: defaults, the shipped example, strict checking, overrides."""
from __future__ import annotations

from pathlib import Path

import pytest

from lensd import config as C
from lensd.config import Config, ConfigError, load_config

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "config" / "lensd.toml"


def test_no_file_gives_defaults_with_a_hostname_robot_id(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(C.socket, "gethostname", lambda: "Robot 7.lab.example")
    cfg = load_config(None)
    assert cfg.robot_id == "Robot-7"
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)
    assert cfg.zenoh.scouting is False and cfg.zenoh.mode == "peer" and cfg.zenoh.key_prefix == "lensd"
    assert cfg.matcher.top_k == 5 and cfg.matcher.bin_s == 1.0
    assert cfg.map.dir == "/var/lib/lensd/maps" and cfg.map.demo_if_empty and not cfg.map.allow_remote_load
    assert cfg.track.enabled is False
    assert cfg.zenoh.status_period_s == 5.0 and cfg.power.period_s == 1.0
    assert C.EX_CONFIG == 78


@pytest.mark.parametrize(
    ("host", "rid"),
    [("r1", "r1"), ("my.robot.local", "my"), ("***", "lensd"), ("all", "lensd-all"), ("a b/c", "a-b-c"), ("x" * 80, "x" * 64)],
)
def test_hostname_sanitising(host: str, rid: str) -> None:
    assert C.sanitise_robot_id(host) == rid
    assert C.robot_id_problem(rid) is None


def test_the_example_file_equals_the_defaults() -> None:
    from_file = load_config(EXAMPLE).as_dict()
    defaults = load_config(None).as_dict()
    for key in C.example_keys():
        node_f, node_d = from_file, defaults
        *path, leaf = key.split(".")
        for p in path:
            node_f, node_d = node_f[p], node_d[p]
        node_f.pop(leaf), node_d.pop(leaf)
    assert from_file == defaults


def test_the_example_file_mentions_every_key() -> None:
    text = EXAMPLE.read_text()
    for key in C.all_keys():
        leaf = key.rsplit(".", 1)[-1]
        assert f"{leaf} =" in text, key
    for section in ("[device]", "[device.sim]", "[device.speck]", "[map]", "[matcher]", "[track]", "[zenoh]", "[log]", "[power]"):
        assert section in text


def test_file_values_and_overrides(tmp_path: Path) -> None:
    f = tmp_path / "l.toml"
    f.write_text(
        'robot_id = "r2"\n[matcher]\ntop_k = 3\nbin_s = 2\n[zenoh]\nlisten = ["tcp/[::1]:7500", "tcp/robot.lan:7447"]\n'
        '[device.sim]\nsource = "events"\npath = "/data/run.npz"\n'
    )
    cfg = load_config(f, {"robot_id": "r3", "device.sim.speed": 10.0, "zenoh.connect": ["udp/10.0.0.1:7447"]})
    assert cfg.robot_id == "r3"  # the command line wins
    assert cfg.matcher.top_k == 3 and cfg.matcher.bin_s == 2.0 and isinstance(cfg.matcher.bin_s, float)
    assert cfg.zenoh.listen == ("tcp/[::1]:7500", "tcp/robot.lan:7447")
    assert cfg.zenoh.connect == ("udp/10.0.0.1:7447",)
    assert cfg.device.sim.speed == 10.0 and cfg.device.sim.path == "/data/run.npz"
    with pytest.raises(AttributeError):
        cfg.matcher.top_k = 4  # type: ignore[misc]
    again = C.with_overrides(cfg, {"matcher.top_k": 9})
    assert again.matcher.top_k == 9 and again.robot_id == "r3"


@pytest.mark.parametrize(
    ("overrides", "key", "phrase"),
    [
        ({"matcher.top_k": 0}, "matcher.top_k", "config key 'matcher.top_k' = 0: must be an integer from 1 to 50"),
        ({"matcher.top_k": 51}, "matcher.top_k", "from 1 to 50"),
        ({"matcher.top_k": True}, "matcher.top_k", "= true: must be an integer"),
        ({"matcher.top_k": 2.5}, "matcher.top_k", "must be an integer"),
        ({"matcher.min_spikes": -1}, "matcher.min_spikes", "must be an integer >= 0"),
        ({"matcher.bin_s": 0}, "matcher.bin_s", "must be a number > 0"),
        ({"device.sim.speed": float("nan")}, "device.sim.speed", "must be a number > 0"),
        ({"device.sim.loop": 1}, "device.sim.loop", "must be a boolean"),
        ({"device.backend": "spek"}, "device.backend", 'did you mean "speck"?'),
        ({"zenoh.mode": "pear"}, "zenoh.mode", 'must be one of "peer", "client", "router"'),
        ({"log.level": "verbose"}, "log.level", "must be one of"),
        ({"zenoh.listen": "tcp/127.0.0.1:7447"}, "zenoh.listen", "must be a list of strings"),
        ({"zenoh.listen": ["tcp/127.0.0.1:0"]}, "zenoh.listen", "port 0"),
        ({"zenoh.listen": ["tcp/127.0.0.1:70000"]}, "zenoh.listen", "port 70000"),
        ({"zenoh.connect": ["http/127.0.0.1:80"]}, "zenoh.connect", "is not an endpoint"),
        ({"zenoh.connect": ["127.0.0.1:7447"]}, "zenoh.connect", "is not an endpoint"),
        ({"zenoh.key_prefix": "lensd/*"}, "zenoh.key_prefix", "no wildcards"),
        ({"zenoh.key_prefix": "/lensd"}, "zenoh.key_prefix", "no leading"),
        ({"robot_id": "r/1"}, "robot_id", "zenoh key chunk"),
        ({"robot_id": "r 1"}, "robot_id", "zenoh key chunk"),
        ({"robot_id": "r$"}, "robot_id", "zenoh key chunk"),
        ({"robot_id": ""}, "robot_id", "zenoh key chunk"),
        ({"robot_id": "all"}, "robot_id", "reserved"),
        ({"device.sim.source": "frames"}, "device.sim.path", 'required when device.sim.source = "frames"'),
        ({"zenoh.mode": "client"}, "zenoh.connect", "a client needs at least one endpoint"),
        ({"zenoh": 3}, "zenoh", "must be a table"),
    ],
)
def test_bad_values_name_key_value_and_what_is_allowed(overrides: dict, key: str, phrase: str) -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(None, overrides)
    err = ei.value
    assert err.key == key
    assert phrase in str(err)
    assert err.allowed
    assert isinstance(err, ValueError)


def test_unknown_keys_are_errors_with_a_suggestion(tmp_path: Path) -> None:
    f = tmp_path / "l.toml"
    f.write_text("[matcher]\ntopk = 3\n")
    with pytest.raises(ConfigError, match=r"'matcher.topk' is unknown \(did you mean 'matcher.top_k'\?\)") as ei:
        load_config(f)
    assert ei.value.key == "matcher.topk" and ei.value.origin == str(f)
    with pytest.raises(ConfigError, match="did you mean 'map'"):
        load_config(None, {"maps.dir": "/x"})
    with pytest.raises(ConfigError, match="'bogus' is unknown"):
        load_config(None, {"bogus": 1})


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[matcher]\ntop_k = 3\nbin_s = = 1\n")
    with pytest.raises(ConfigError, match=r"not valid TOML.*line 3"):
        load_config(bad)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text("[matcher]\ntop_k = 0\n")
    with pytest.raises(ConfigError, match=f"in {wrong}"):
        load_config(wrong)


def test_parse_override() -> None:
    assert C.parse_override("matcher.top_k=3") == ("matcher.top_k", 3)
    assert C.parse_override("device.sim.loop=true") == ("device.sim.loop", True)
    assert C.parse_override('zenoh.listen=["tcp/127.0.0.1:7500"]') == ("zenoh.listen", ["tcp/127.0.0.1:7500"])
    assert C.parse_override("robot_id=r1") == ("robot_id", "r1")
    assert C.parse_override('robot_id="r1"') == ("robot_id", "r1")
    with pytest.raises(ConfigError):
        C.parse_override("no-equals")


def test_default_config_path(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("LENSD_CONFIG", str(tmp_path / "x.toml"))
    assert C.default_config_path() == tmp_path / "x.toml"
    monkeypatch.delenv("LENSD_CONFIG")
    monkeypatch.setattr(C, "DEFAULT_CONFIG_PATH", tmp_path / "absent.toml")
    assert C.default_config_path() is None


def test_config_constructor_defaults_are_valid() -> None:
    assert Config().zenoh.listen == (C.DEFAULT_LISTEN,)
    assert set(C.all_keys()) >= {"robot_id", "device.sim.power_trace", "zenoh.status_period_s", "power.period_s"}


@pytest.mark.parametrize(
    "text, reason",
    [
        ("a = " + "[" * 50_000 + "]" * 50_000, "nested too deeply"),
        ("x = " + "{a = " * 3000 + "1" + "}" * 3000, "nested too deeply"),
        (".".join(["a"] * 20_000) + " = 1", "a key of more than"),
        ("[device.sim]\nseed = " + "9" * 5000, "unreadable value"),
        ("[device.sim]\nspeed = " + "9" * 400, "within the float range"),
        ("robot_id = '" + "x" * 500_000 + "'", "robot_id"),
        ("x" * 100_000 + " = 1", "is unknown"),
        ("[log]\nlevel = '" + "q" * 500_000 + "'", "must be one of"),
        ("[zenoh]\nlisten = [" + ",".join(["'tcp/1.2.3.4:1'"] * 70_000) + "]", "over 1048576 bytes"),
    ],
)
def test_hostile_files_are_config_errors_with_short_messages(tmp_path, text, reason):
    p = tmp_path / "hostile.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=reason) as e:
        load_config(p)
    assert e.value.exit_code == 78
    assert len(str(e.value)) <= C.MAX_MESSAGE and len(str(e.value)) < 400


@pytest.mark.parametrize("arg", ["robot_id=" + "[" * 10_000, "device.sim.seed=" + "9" * 5000, "device.sim.speed=" + "9" * 400])
def test_hostile_overrides_are_config_errors(arg):
    with pytest.raises(ConfigError) as e:
        load_config(None, dict([C.parse_override(arg)]))
    assert len(str(e.value)) < 400


def test_show_value_is_capped_for_any_value():
    deep: object = 1
    for _ in range(5000):
        deep = [deep]
    for v in (deep, "x" * 10**6, 10**4000, {"k" * 1000: list(range(10**5))}):
        assert len(C.show_value(v)) <= C.MAX_SHOWN


def test_a_string_value_that_is_not_utf8_is_refused() -> None:
    """issue 19: a command line of non-UTF-8 bytes decodes to lone surrogates (os.fsdecode)."""
    with pytest.raises(ConfigError, match="UTF-8") as e:
        load_config(None, {"device.sim.path": "/tmp/m\udcff.npz"})
    assert e.value.key == "device.sim.path"
    with pytest.raises(ConfigError, match="UTF-8"):
        load_config(None, {"zenoh.access.map_loaders": ["a\ud800"]})
