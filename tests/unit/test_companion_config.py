"""The daemon config: defaults, validation, and one-line errors naming file, key and value."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.config import ConfigError, load_config, parse_config

MINIMAL = """
[vehicle]
id = "uav1"
team = "alpha"

[mavlink]
url = "udpin://0.0.0.0:14601"
system_id = 1
"""

FULL = """
[vehicle]
id = "uav2"
team = "alpha"
altitude_m = 120

[mavlink]
url = "serial:///dev/ttyAMA0:921600"
system_id = 2
component_id = 192
connect_timeout_s = 10

[zenoh]
listen = ["tcp/0.0.0.0:7447"]
connect = ["tcp/192.168.1.10:7447", "tcp/192.168.1.11:7447"]
lease_s = 2.0

[runtime]
speedup = 10
log_level = "DEBUG"
state_dir = "/tmp/ecops-uav2"

[timing]
recommit_ticks = 20
standard_waypoints = 30
"""


def test_minimal_config_gets_defaults() -> None:
    cfg = parse_config(MINIMAL, "uav1.toml", env={})
    assert cfg.vehicle.id == "uav1" and cfg.vehicle.team == "alpha"
    assert cfg.mavlink.component_id == 191
    assert cfg.zenoh.lease_s == 3.0 and cfg.zenoh.listen == ()
    assert cfg.runtime.speedup == 1.0 and cfg.runtime.log_level == "info"
    assert cfg.runtime.state_dir == Path("/var/lib/ecops-companion")
    assert cfg.timing.recommit_ticks == 40 and cfg.timing.coordination_hz == 10.0


def test_state_dir_defaults_to_systemd_state_directory() -> None:
    cfg = parse_config(MINIMAL, "x.toml", env={"STATE_DIRECTORY": "/var/lib/ecops/uav1"})
    assert cfg.runtime.state_dir == Path("/var/lib/ecops/uav1")


def test_full_config() -> None:
    cfg = parse_config(FULL, "uav2.toml", env={})
    assert cfg.mavlink.url == "serial:///dev/ttyAMA0:921600"
    assert cfg.mavlink.component_id == 192
    assert cfg.mavlink.connect_timeout_s == 10.0
    assert cfg.zenoh.connect == ("tcp/192.168.1.10:7447", "tcp/192.168.1.11:7447")
    assert cfg.runtime.speedup == 10.0 and cfg.runtime.log_level == "debug"
    assert cfg.vehicle.altitude_m == 120.0
    assert cfg.vehicle.set_rtl_altitude is True  # default: the daemon sets it to the layer
    assert cfg.timing.standard_waypoints == 30


def test_rtl_altitude_can_be_left_alone() -> None:
    text = MINIMAL.replace('team = "alpha"', 'team = "alpha"\nset_rtl_altitude = false')
    assert parse_config(text, "x.toml", env={}).vehicle.set_rtl_altitude is False


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (("url = \"udpin://0.0.0.0:14601\"", "url = \"udp://:14601\""), "mavlink.url = 'udp://:14601'"),
        (("system_id = 1", "system_id = 0"), "mavlink.system_id = 0: must be in 1..255"),
        (("system_id = 1", "system_id = 1\ncomponent_id = 1"), "mavlink.component_id = 1"),
        (("system_id = 1", "system_id = true"), "mavlink.system_id = True: expected an integer"),
        (("team = \"alpha\"", "team = \"al pha\""), "vehicle.team = 'al pha'"),
        (("team = \"alpha\"", "team = \"alpha\"\ncolour = 1"), "vehicle.colour: unknown key"),
        (("team = \"alpha\"\n", ""), "vehicle.team: required key is missing"),
        (("team = \"alpha\"", "team = \"alpha\"\nset_rtl_altitude = 1"),
         "vehicle.set_rtl_altitude = 1: expected true or false"),
        (("team = \"alpha\"", "team = \"alpha\"\nset_rtl_altitude = \"no\""),
         "vehicle.set_rtl_altitude = 'no': expected true or false"),
        (("system_id = 1", "system_id = 1\n[zenoh]\nlease_s = 0.1"), "zenoh.lease_s = 0.1"),
        (("system_id = 1", "system_id = 1\n[zenoh]\nlisten = ['7447']"), "zenoh.listen = '7447'"),
        (("system_id = 1", "system_id = 1\n[runtime]\nspeedup = -1"), "runtime.speedup = -1"),
        (("system_id = 1", "system_id = 1\n[runtime]\nlog_level = 'loud'"), "runtime.log_level"),
        (("system_id = 1", "system_id = 1\n[timings]\nx = 1"), "timings: unknown key"),
        (("[mavlink]", "[mavlink]\nurl2 = 1"), "mavlink.url2: unknown key"),
        (("system_id = 1", "system_id = 1\n[timing]\nrecommit_ticks = 0"), "timing.recommit_ticks"),
        (("url = \"udpin://0.0.0.0:14601\"",
          "url = \"serial:///dev/ttyAMA0:12345\""), "unsupported baud rate"),
        # Full matches: `^...$` with re.match took a trailing newline (issue 13).
        (("team = \"alpha\"", "team = \"adv\\n\""), "vehicle.team = 'adv\\n'"),
        (("id = \"uav1\"", "id = \"uav1\\n\""), "vehicle.id = 'uav1\\n'"),
        (("url = \"udpin://0.0.0.0:14601\"", "url = \"udpin://0.0.0.0:14601\\n\""),
         "mavlink.url"),
        (("url = \"udpin://0.0.0.0:14601\"", "url = \"udpin://0.0.0.0:\u0661\u0664\""),
         "mavlink.url"),
        (("url = \"udpin://0.0.0.0:14601\"", "url = \"udpin://no_such%host:14601\""),
         "not a host name"),
        (("url = \"udpin://0.0.0.0:14601\"", "url = \"udpout://999.0.0.1:14601\""),
         "not an IPv4 address"),
        (("system_id = 1", "system_id = 1\n[security]\nkey_credential = \"k\\n\""),
         "security.key_credential"),
        # zenoh endpoints: what zenoh refuses only when the session opens (issue 13).
        (("system_id = 1", "system_id = 1\n[zenoh]\nlisten = ['tcp/nonsense']"),
         "zenoh.listen = 'tcp/nonsense': expected tcp/HOST:PORT"),
        (("system_id = 1", "system_id = 1\n[zenoh]\nlisten = ['tcp/127.0.0.1:99999']"),
         "zenoh.listen = 'tcp/127.0.0.1:99999': port must be in 0..65535"),
        (("system_id = 1", "system_id = 1\n[zenoh]\nconnect = ['tcp/127.0.0.1:0']"),
         "zenoh.connect = 'tcp/127.0.0.1:0': port must be in 1..65535"),
        (("system_id = 1", "system_id = 1\n[zenoh]\nconnect = ['tcp/nonsense']"),
         "zenoh.connect = 'tcp/nonsense'"),
        (("system_id = 1", "system_id = 1\n[zenoh]\nlisten = ['tcp/999.1.1.1:7447']"),
         "not an IPv4 address"),
        (("system_id = 1", "system_id = 1\n[zenoh]\nlisten = ['tcp/:7447']"), "zenoh.listen"),
        (("system_id = 1", "system_id = 1\n[zenoh]\nlisten = ['tcp/[::zz]:7447']"),
         "not an IPv6 address"),
        (("system_id = 1", "system_id = 1\n[zenoh]\nlisten = ['tcp/0.0.0.0:7447\\n']"),
         "zenoh.listen"),
        (("system_id = 1", "system_id = 1\n[zenoh]\nlisten = ['serial//dev/ttyS0']"),
         "unknown zenoh protocol 'serial'"),
        (("system_id = 1", "system_id = 1\n[zenoh]\nlisten = ['tls/0.0.0.0:7447']"),
         "needs zenoh.tls_root_ca"),
        (("system_id = 1", "system_id = 1\n[zenoh]\nlisten = ['unixsock-stream/rel/path']"),
         "ABSOLUTE_PATH"),
    ],
)
def test_bad_values_name_file_key_and_value(edit: tuple[str, str], needle: str) -> None:
    text = MINIMAL.replace(*edit)
    assert text != MINIMAL
    with pytest.raises(ConfigError) as info:
        parse_config(text, "uav1.toml", env={})
    message = str(info.value)
    assert message.startswith("uav1.toml: ")
    assert needle in message
    assert "\n" not in message


def test_not_toml_is_one_line() -> None:
    with pytest.raises(ConfigError, match=r"^x\.toml: not valid TOML"):
        parse_config("[vehicle\nid=", "x.toml")


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "nope.toml")


def test_scenario_path_relative_to_config(tmp_path: Path) -> None:
    (tmp_path / "mission.toml").write_text("name='x'\n")
    cfg_file = tmp_path / "uav1.toml"
    team = 'team = "alpha"'
    cfg_file.write_text(MINIMAL.replace(team, team + '\nscenario = "mission.toml"'))
    cfg = load_config(cfg_file, env={})
    assert cfg.vehicle.scenario == tmp_path / "mission.toml"
    cfg_file.write_text(MINIMAL.replace(team, team + '\nscenario = "gone.toml"'))
    with pytest.raises(ConfigError, match=r"vehicle\.scenario = 'gone\.toml': no such file"):
        load_config(cfg_file, env={})


@pytest.mark.parametrize("endpoint", [
    "tcp/0.0.0.0:7447", "tcp/127.0.0.1:0", "tcp/localhost:7447", "tcp/[::1]:7447",
    "tcp/[::]:0", "udp/10.0.0.2:7447", "ws/127.0.0.1:8000", "tcp/uav2.local:7447",
    "tcp/0.0.0.0:7447?iface=eth0", "tcp/127.0.0.1:7447#so_sndbuf=65000;so_rcvbuf=65000",
    "unixsock-stream//run/ecops/z.sock",
])
def test_good_listen_endpoints_pass(endpoint: str) -> None:
    cfg = parse_config(MINIMAL + f"\n[zenoh]\nlisten = ['{endpoint}']\n", "x.toml", env={})
    assert cfg.zenoh.listen == (endpoint,)
