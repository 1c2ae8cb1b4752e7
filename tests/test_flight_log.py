"""The flight log as its readers see it while the daemon is still writing, or after a kill cut a line."""

from __future__ import annotations

from pathlib import Path

from companion.daemon.flight_log import FlightLog
from companion.flight_records import read_flight_log


def test_a_reader_sees_only_whole_lines_while_the_daemon_writes(tmp_path: Path) -> None:
    log = FlightLog(tmp_path, 3)
    log.write("phase", phase="mission")
    log.write("tick", kappa=0.5)
    with log.path.open("a", encoding="utf-8") as f:
        f.write('{"t": 1.0, "kind": "tick", "diag": {"neigh')  # the line being written
    assert [r["kind"] for r in read_flight_log(log.path)] == ["phase", "tick"]
    log.close()


def test_a_line_cut_by_a_kill_is_skipped_and_the_restarted_daemons_lines_kept(tmp_path: Path) -> None:
    path = tmp_path / "drone-0-flight.jsonl"
    path.write_text('{"t": 1.0, "kind": "start"}\n{"t": 2.0, "kind": "ti\n', encoding="utf-8")
    log = FlightLog(tmp_path, 0)  # the restarted daemon appends
    log.write("start")
    log.close()
    assert [r["t"] for r in read_flight_log(path)][:1] == [1.0] and len(read_flight_log(path)) == 2
    assert read_flight_log(tmp_path / "missing.jsonl") == []
