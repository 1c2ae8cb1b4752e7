"""README's table of malformed configurations is what the loaders print today, one line naming the key each."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from sim_bridge.bench.bad_input_table import MISTAKES, error_line, table
from sim_bridge.bench.fuzz import check_one_line

README = Path(__file__).resolve().parent.parent / "README.md"
BLOCK = re.compile(r"<!-- bad-input-table: swarm-companion bench bad-input -->\n(.*?)<!-- /bad-input-table -->", re.S)


def test_readme_table_is_what_the_loaders_print() -> None:
    found = BLOCK.search(README.read_text())
    assert found, "README has no bad-input table block"
    assert found.group(1) == table(), "README's Bad input table is stale: paste `swarm-companion bench bad-input`"


def test_every_mistake_gives_one_line_naming_file_and_key(tmp_path: Path) -> None:
    assert len(MISTAKES) >= 15
    for m in MISTAKES:
        line = error_line(m, tmp_path)
        assert line.startswith(f"error: {m.file.name}: "), (m.what, line)
        check_one_line(line.removeprefix("error: "))  # raises on more lines or no key named


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=60)


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    "what,command",
    [
        ("bad URL", ["-m", "companion.daemon.main", "check-config"]),
        ("scenario: negative seed", ["-m", "sim_bridge.sil.cli", "run"]),
    ],
)
def test_the_command_prints_the_tables_line_and_exits_2(tmp_path: Path, what: str, command: list[str]) -> None:
    m = next(m for m in MISTAKES if m.what == what)
    expected = error_line(m, tmp_path)  # also leaves the damaged file in tmp_path
    proc = cli(*command, str(tmp_path / m.file.name), *(["--out", str(tmp_path / "out")] if "run" in command else []))
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.replace(f"{tmp_path}/", "") == expected + "\n"
