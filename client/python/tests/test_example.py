"""examples/python/controller.py, run as an integrator runs it, against a
fresh server: it must find the part, record the pick and learn the cell."""

from __future__ import annotations

import subprocess
import sys

from conftest import REPO, Server

EXAMPLE = REPO / "examples" / "python" / "controller.py"


def test_the_controller_example_finds_the_part_and_records_the_pick(fresh_server: Server) -> None:
    r = subprocess.run(
        [sys.executable, str(EXAMPLE), "--server", fresh_server.url, "--check"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    # --check exits 1, saying why, unless the part was found within 1 cm,
    # the pick was recorded and a belt and a fixture were learned.
    assert r.returncode == 0, f"exit {r.returncode}\n{r.stdout}\n{r.stderr}"
    assert "path constraint" in r.stdout and ", 1 detection" in r.stdout, r.stdout
    assert "pick succeeded: recorded as event" in r.stdout, r.stdout
    assert "demo-box/belt-0: belt, source" in r.stdout and "12 slots, 12 occupied" in r.stdout, r.stdout
