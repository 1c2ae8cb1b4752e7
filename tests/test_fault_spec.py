"""`--fault` specs: what a good one means, and the one line a bad one gets (exit 2, before anything starts)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from companion.errors import UserError
from sim_bridge.sil.faults import parse_fault, parse_faults


def test_specs_parse_into_kind_time_duration_drone_and_keys() -> None:
    f = parse_fault("motor@20:drone=3,motor=1", 5)
    assert (f.kind, f.at_s, f.duration_s, f.drone, f.params) == ("motor", 20.0, None, 3, {"motor": 1.0})
    g = parse_fault("gust@10+5:speed=6,from_deg=90,turbulence=moderate", 5)
    assert (g.drone, g.end_s, g.targets(3)) == (None, 15.0, [0, 1, 2])
    assert g.params == {"speed": 6.0, "from_deg": 90.0, "turbulence": "moderate"}
    bus = parse_fault("bus@5+20:delay_ms=200,loss=0.3", 5)
    assert bus.companion_window() == {"kind": "bus", "at_s": 5.0, "duration_s": 20.0, "delay_ms": 200.0, "loss": 0.3}
    assert parse_fault("liar@8+10:drone=2,offset=3", 5).companion_window()["offset_m"] == 3.0


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("kill@12", "--fault kill@12: kill needs a duration: kill@T+DURATION, e.g. kill@10+5"),
        ("gps@15+10:drone=7", "--fault gps@15+10:drone=7: drone=7 must be a drone id 0 to 4"),
        ("gust@1+2:sped=3", "--fault gust@1+2:sped=3: 'sped=3' is not a key of gust (allowed: drone, from_deg, speed, turbulence)"),
        ("partition@3+2", "--fault partition@3+2: partition needs drone=..."),
        ("motor@1:drone=1,motor=1.5", "--fault motor@1:drone=1,motor=1.5: motor=1.5 must be a whole number"),
        ("bus@1+2:loss=2", "--fault bus@1+2:loss=2: loss=2 must be a fraction 0 to 1"),
    ],
)  # fmt: skip
def test_a_bad_spec_names_the_part_and_what_is_allowed(spec: str, message: str) -> None:
    with pytest.raises(UserError) as err:
        parse_fault(spec, 5)
    assert str(err.value) == message


def test_a_companion_is_not_killed_again_while_it_is_down() -> None:
    with pytest.raises(UserError, match=r"drone 2 is still down from kill@10\+5:drone=2; start it after 15 s"):
        parse_faults(["kill@10+5:drone=2", "kill@12+3:drone=2"], 5)


def test_swarm_sil_run_refuses_a_bad_fault_with_one_line_and_exit_2() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "sim_bridge.sil.cli", "run", "--fault", "quake@3"], capture_output=True, text=True
    )
    assert proc.returncode == 2
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("error: --fault quake@3: unknown kind 'quake'; expected KIND@T[+DURATION][:key=value,...]")
    assert "kill, partition, mavlink, gps, motor, gust, liar, bus" in line
