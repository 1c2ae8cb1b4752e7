"""The field configuration: the shipped configs pass `check-config`; every mistake is one line naming the key."""

from __future__ import annotations

import copy
import subprocess
import sys
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from companion.daemon.config import load_config, load_virtual_obstacles
from companion.scenario import DEFAULT_SCENARIO, load_scenario

ROOT = Path(__file__).resolve().parent.parent
FIELD = ROOT / "configs" / "field"
FIELD_CONFIGS = sorted(FIELD.glob("drone-*.toml"))
ENU_WALLS = FIELD / "obstacles" / "thesis-passage-1-enu.toml"
GEODETIC_WALLS = FIELD / "obstacles" / "thesis-passage-1-geodetic.toml"


def check_config(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "companion.daemon.main", "check-config", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_five_field_configs_shipped() -> None:
    assert [p.name for p in FIELD_CONFIGS] == [f"drone-{i}.toml" for i in range(5)]
    assert (FIELD / "swarm-companion@.service").is_file()


@pytest.mark.parametrize("path", FIELD_CONFIGS, ids=[p.name for p in FIELD_CONFIGS])
def test_shipped_field_config_passes_check_config(path: Path, tmp_path: Path) -> None:
    proc = check_config(path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    resolved = tomllib.loads(proc.stdout)  # the output is TOML with every default filled in ...
    assert resolved["drone_id"] == int(path.stem.split("-")[1])
    assert resolved["safety"]["controller_fail_hold_s"] == 1.0 and resolved["log"]["tlog"] is True
    again = tmp_path / "resolved.toml"  # ... and is itself a valid config meaning the same
    again.write_text(proc.stdout)
    assert load_config(again).model_dump() == load_config(path).model_dump()


def test_zenoh_file_and_range_pass_check_config(tmp_path: Path) -> None:
    """The shipped access-control file is a valid zenoh.config_file; both keys survive the resolved output."""
    d = setk(setk(good(), "zenoh.config_file", str(FIELD / "zenoh-acl.json5")), "zenoh.neighbour_range_m", 50.0)
    path = tmp_path / "drone.toml"
    path.write_text(tomli_w.dumps(d))
    proc = check_config(path)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    resolved = tomllib.loads(proc.stdout)["zenoh"]
    assert resolved["config_file"] == str(FIELD / "zenoh-acl.json5") and resolved["neighbour_range_m"] == 50.0
    assert load_config(path).zenoh.neighbour_range_m == 50.0


def test_field_configs_are_one_swarm() -> None:
    cfgs = [load_config(p) for p in FIELD_CONFIGS]
    assert {c.swarm.id for c in cfgs} == {"field-a"} and {c.swarm.size for c in cfgs} == {5}
    assert len({c.origin for c in cfgs}) == 1 and len({c.mission for c in cfgs}) == 1
    # each drone connects to the four others' listen ports
    for c in cfgs:
        assert len(c.zenoh.connect) == 4 and f"tcp/192.168.10.{11 + c.drone_id}:7447" not in c.zenoh.connect


def test_virtual_obstacles_enu_and_geodetic_agree() -> None:
    cfg = load_config(FIELD / "drone-0.toml")
    enu = load_virtual_obstacles(cfg)
    geo = load_virtual_obstacles(
        cfg.model_copy(update={"obstacles": cfg.obstacles.model_copy(update={"virtual_file": GEODETIC_WALLS})})
    )
    walls = load_scenario(DEFAULT_SCENARIO).polygons()  # the shipped file is the default scenario's passage
    assert len(enu) == len(geo) == len(walls) == 2
    for e, g, w in zip(enu, geo, walls, strict=True):
        np.testing.assert_array_equal(e, w)
        assert np.max(np.linalg.norm(e - g, axis=1)) < 0.01


def test_virtual_obstacles_json_and_none(tmp_path: Path) -> None:
    cfg = load_config(FIELD / "drone-0.toml")
    f = tmp_path / "walls.json"
    f.write_text('{"frame": "enu", "obstacles": [{"polygon": [[0, 0], [1, 0], [1, 1]]}]}')
    polys = load_virtual_obstacles(
        cfg.model_copy(update={"obstacles": cfg.obstacles.model_copy(update={"virtual_file": f})})
    )
    np.testing.assert_array_equal(polys[0], [[0, 0], [1, 0], [1, 1]])
    no_file = cfg.model_copy(update={"obstacles": cfg.obstacles.model_copy(update={"virtual_file": None})})
    assert load_virtual_obstacles(no_file) == []


def test_serial_device_config_passes(tmp_path: Path) -> None:
    d = good()
    d["autopilot"] = {"url": "/dev/null", "baud": 921600}  # a character device every Linux has
    path = tmp_path / "serial.toml"
    path.write_text(tomli_w.dumps(d))
    proc = check_config(path)
    assert proc.returncode == 0, proc.stderr
    assert tomllib.loads(proc.stdout)["autopilot"]["baud"] == 921600


# --- the table of mistakes -------------------------------------------------------------------


def good() -> dict:
    d = tomllib.loads((FIELD / "drone-0.toml").read_text())
    d["obstacles"]["virtual_file"] = str(ENU_WALLS)  # the copies live in tmp_path
    return d


def setk(d: dict, dotted: str, value: object) -> dict:
    *parents, last = dotted.split(".")
    node = d
    for p in parents:
        node = node.setdefault(p, {})
    node[last] = value
    return d


def delk(d: dict, dotted: str) -> dict:
    *parents, last = dotted.split(".")
    node = d
    for p in parents:
        node = node[p]
    del node[last]
    return d


def with_walls(d: dict, tmp: Path, text: str) -> dict:
    (tmp / "walls.toml").write_text(text)
    return setk(d, "obstacles.virtual_file", str(tmp / "walls.toml"))


def with_zenoh_file(d: dict, tmp: Path, text: str, name: str = "zenoh.json5") -> dict:
    (tmp / name).write_text(text)
    return setk(d, "zenoh.config_file", name)  # relative: to the config file, which is in tmp too


def tls(d: dict, tmp: Path, missing: str | None = None, keys=("root_ca", "cert", "key")) -> dict:
    files = {}
    for k in keys:
        files[k] = str(tmp / f"{k}.pem")
        if k != missing:
            (tmp / f"{k}.pem").write_text("-----BEGIN CERTIFICATE-----\n")
    d["zenoh"]["listen"] = ["tls/0.0.0.0:7447"]
    d["zenoh"]["connect"] = [e.replace("tcp/", "tls/") for e in d["zenoh"]["connect"]]
    d["zenoh"]["tls"] = files
    return d


def with_file(d: dict, path: Path, text: str) -> dict:
    path.write_text(text)
    return d


def regular_file(d: dict, tmp: Path) -> dict:
    (tmp / "ttyFAKE").write_text("")
    return setk(setk(d, "autopilot.url", str(tmp / "ttyFAKE")), "autopilot.baud", 921600)


# (what is wrong, how the good config is changed, the key path the line must name, other words it must contain)
MISTAKES = [
    ("wrong type: number", lambda d, t: setk(d, "controller.rate_hz", "fast"), "controller.rate_hz", ["number"]),
    ("wrong type: bool", lambda d, t: setk(d, "zenoh.multicast_scouting", "maybe"), "zenoh.multicast_scouting", []),
    ("wrong type: list", lambda d, t: setk(d, "zenoh.connect", "tcp/192.168.10.12:7447"), "zenoh.connect", ["list"]),
    ("wrong type: section", lambda d, t: setk(d, "safety", "strict"), "safety", []),
    ("unknown key", lambda d, t: setk(d, "safety.max_sped_mps", 3.0), "safety.max_sped_mps",
     ["unknown key", "did you mean 'max_speed_mps'", "allowed:"]),
    ("unknown section", lambda d, t: setk(d, "obstacle.autopilot", True), "obstacle", ["did you mean 'obstacles'"]),
    ("missing key", lambda d, t: delk(d, "mission.speed"), "mission.speed", ["missing"]),
    ("missing section", lambda d, t: delk(d, "swarm"), "swarm", ["missing"]),
    ("missing drone_id", lambda d, t: delk(d, "drone_id"), "drone_id", ["missing"]),
    ("bad URL form", lambda d, t: setk(d, "autopilot.url", "udp:0.0.0.0:14540"), "autopilot.url",
     ["udpin:HOST:PORT", "udpout:HOST:PORT", "tcp:HOST:PORT", "serial"]),
    ("bad URL port", lambda d, t: setk(d, "autopilot.url", "udpin:0.0.0.0:99999"), "autopilot.url", ["99999"]),
    ("baud inside the URL", lambda d, t: setk(d, "autopilot.url", "/dev/ttyAMA0,921600"), "autopilot.url",
     ["autopilot.baud"]),
    ("unreachable serial device",
     lambda d, t: setk(setk(d, "autopilot.url", "/dev/ttyNOPE-swarm-test"), "autopilot.baud", 921600),
     "autopilot.url", ["/dev/ttyNOPE-swarm-test", "does not exist"]),
    ("serial path not a device", regular_file, "autopilot.url", ["not a serial device"]),
    ("bad baud", lambda d, t: setk(setk(d, "autopilot.url", "/dev/null"), "autopilot.baud", 12345), "autopilot.baud",
     ["standard baud", "921600"]),
    ("serial without baud", lambda d, t: setk(d, "autopilot.url", "/dev/null"), "autopilot.baud", ["required"]),
    ("baud without serial", lambda d, t: setk(d, "autopilot.baud", 57600), "autopilot.baud", ["only used"]),
    ("bad dialect", lambda d, t: setk(d, "autopilot.dialect", "betaflight"), "autopilot.dialect", ["'ardupilot'"]),
    ("signing key missing", lambda d, t: setk(d, "autopilot.signing_key", "nowhere.key"), "autopilot.signing_key",
     ["cannot read", "nowhere.key"]),
    ("signing key short", lambda d, t: with_file(setk(d, "autopilot.signing_key", "short.key"), t / "short.key",
                                                 "00ff" * 8 + "\n"),
     "autopilot.signing_key", ["holds 32 hex digits: a key is 64 hex digits", "secrets.token_hex(32)"]),
    ("signing with mavsdk", lambda d, t: setk(setk(d, "autopilot.signing_key", "any.key"), "autopilot.backend", "mavsdk"),
     "autopilot.signing_key", ["mavsdk backend cannot sign", "backend = 'pymavlink'"]),
    ("client mode without connect",
     lambda d, t: setk(setk(setk(d, "zenoh.mode", "client"), "zenoh.connect", []), "zenoh.listen", []),
     "zenoh.connect", ["client mode"]),
    ("bad Zenoh locator", lambda d, t: setk(d, "zenoh.connect", ["tcp/192.168.10.12:7447", "192.168.10.13:7447"]),
     "zenoh.connect.1", ["tcp, udp, tls or quic"]),
    ("bad Zenoh protocol", lambda d, t: setk(d, "zenoh.listen", ["ws/0.0.0.0:7447"]), "zenoh.listen.0", ["PROTO"]),
    ("bad NIC name",
     lambda d, t: setk(setk(d, "zenoh.multicast_scouting", True), "zenoh.multicast_interface", "wlan 0"),
     "zenoh.multicast_interface", ["wlan0"]),
    ("missing TLS file", lambda d, t: tls(d, t, missing="cert"), "zenoh.tls.cert", ["file not found", "cert.pem"]),
    ("TLS cert without key", lambda d, t: tls(d, t, keys=("root_ca", "cert")), "zenoh.tls.key", ["mutual TLS"]),
    ("zenoh file missing", lambda d, t: setk(d, "zenoh.config_file", "nowhere.json5"), "zenoh.config_file",
     ["file not found", "nowhere.json5"]),
    ("zenoh file not JSON5", lambda d, t: with_zenoh_file(d, t, "{ mode: 'peer', listen: { endpoints: [ }\n"),
     "zenoh.config_file", ["zenoh cannot use", "zenoh.json5", "line 1, column 40"]),
    ("zenoh ACL policy without its rule",
     lambda d, t: with_zenoh_file(d, t, '{ access_control: { enabled: true, subjects: [{ id: "s" }], rules: [{ id: "r",'
                                        ' permission: "allow", messages: ["put"], key_exprs: ["swarm/**"] }],'
                                        ' policies: [{ rules: ["nope"], subjects: ["s"] }] } }'),
     "zenoh.config_file", ["Rule 'nope'"]),
    ("zenoh file in TOML", lambda d, t: with_zenoh_file(d, t, "mode = 'peer'\n", "zenoh.toml"), "zenoh.config_file",
     [".json5", "not TOML"]),
    ("neighbour range 0", lambda d, t: setk(d, "zenoh.neighbour_range_m", 0), "zenoh.neighbour_range_m", ["0"]),
    ("tls endpoint without TLS files", lambda d, t: setk(d, "zenoh.listen", ["tls/0.0.0.0:7447"]), "zenoh.tls",
     ["root_ca"]),
    ("geofence excludes the start", lambda d, t: setk(d, "safety.geofence", [[5, 5], [10, 5], [10, 10], [5, 10]]),
     "safety.geofence", ["excludes the swarm origin"]),
    ("geofence of 2 vertices", lambda d, t: setk(d, "safety.geofence", [[5, 5], [10, 5]]), "safety.geofence",
     ["at least 3"]),
    ("min > max altitude", lambda d, t: setk(d, "safety.min_altitude_m", 30.0), "safety.min_altitude_m",
     ["safety.max_altitude_m"]),
    ("mission above max altitude", lambda d, t: setk(d, "mission.altitude", 25.0), "mission.altitude",
     ["safety.max_altitude_m"]),
    ("max speed below mission speed", lambda d, t: setk(d, "safety.max_speed_mps", 0.5), "safety.max_speed_mps",
     ["mission.speed"]),
    ("separation below 2 r", lambda d, t: setk(d, "safety.min_separation_m", 0.3), "safety.min_separation_m",
     ["vehicle.radius"]),
    ("bad low-battery action", lambda d, t: setk(d, "safety.on_low_battery", "panic"), "safety.on_low_battery",
     ["'rtl'"]),
    ("rate above 50 Hz", lambda d, t: setk(d, "controller.rate_hz", 60.0), "controller.rate_hz", ["50"]),
    ("no slot for drone", lambda d, t: setk(d, "drone_id", 7), "drone_id", ["size 5"]),
    ("slot given twice", lambda d, t: setk(d, "formation.slots", [0, 1, 1, 3, 4]), "formation.slots",
     ["each slot 0..4 once"]),
    ("slots for 4 drones", lambda d, t: setk(d, "formation.slots", [0, 1, 2, 3]), "formation.slots",
     ["4 entries for swarm.size = 5"]),
    ("virtual file missing", lambda d, t: setk(d, "obstacles.virtual_file", str(t / "nowhere.toml")),
     "obstacles.virtual_file", ["file not found", "nowhere.toml"]),
    ("virtual polygon of 2 vertices",
     lambda d, t: with_walls(d, t, 'frame = "enu"\n[[obstacles]]\npolygon = [[0, 0], [1, 1]]\n'),
     "obstacles.0.polygon", ["walls.toml", "at least 3"]),
    ("virtual polygon not finite",
     lambda d, t: with_walls(d, t, 'frame = "enu"\n[[obstacles]]\npolygon = [[0, 0], [1, nan], [1, 1]]\n'),
     "obstacles.0.polygon", ["finite"]),
    ("virtual file without frame",
     lambda d, t: with_walls(d, t, '[[obstacles]]\npolygon = [[0, 0], [1, 0], [1, 1]]\n'),
     "frame", ["missing"]),
    ("geodetic polygon far away",
     lambda d, t: with_walls(d, t, 'frame = "geodetic"\n[[obstacles]]\npolygon = [[8.5, 47.3], [8.6, 47.3], [8.6, 47.4]]\n'),
     "obstacles.0.polygon.0", ["km from the swarm origin"]),
]  # fmt: skip


@pytest.fixture(scope="module")
def mistake_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, subprocess.CompletedProcess]]:
    """Every bad config through the real CLI, a few at a time (each run is a fresh interpreter)."""
    jobs = {}
    for what, change, _, _ in MISTAKES:
        tmp = tmp_path_factory.mktemp("bad")
        path = tmp / "drone.toml"
        changed = change(copy.deepcopy(good()), tmp)
        path.write_text(tomli_w.dumps(changed))
        jobs[what] = path
    with ThreadPoolExecutor(max_workers=4) as pool:
        done = dict(zip(jobs, pool.map(check_config, jobs.values()), strict=True))
    return {what: (jobs[what], done[what]) for what in jobs}


@pytest.mark.parametrize("what,change,key,needles", MISTAKES, ids=[m[0] for m in MISTAKES])
def test_bad_field_config_one_line(mistake_runs, what: str, change, key: str, needles: list[str]) -> None:
    path, proc = mistake_runs[what]
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    line = lines[0]
    assert proc.stdout == ""
    in_obstacle_file = key.startswith(("obstacles.0", "frame"))
    assert line.startswith(f"error: {path.parent / 'walls.toml' if in_obstacle_file else path}: {key}"), line
    for needle in needles:
        assert needle in line, line


def test_daemon_start_refuses_unreachable_serial(tmp_path: Path) -> None:
    d = setk(setk(good(), "autopilot.url", "/dev/ttyNOPE-swarm-test"), "autopilot.baud", 921600)
    path = tmp_path / "drone.toml"
    path.write_text(tomli_w.dumps(d))
    proc = subprocess.run(
        [sys.executable, "-m", "companion.daemon.main", "--config", str(path), "--duration", "1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert (
        proc.stderr.strip()
        == f"error: {path}: autopilot.url: serial device /dev/ttyNOPE-swarm-test does not exist (is the autopilot connected? see ls /dev/serial/by-id/)"
    )
