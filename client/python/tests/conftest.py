"""A real `locus-server`, started from the built binary for the tests.

The binary is `$LOCUS_SERVER_BIN`, else `target/debug/locus-server` of this
repository (`cargo build -p locus-server -p locus-client` builds it and the
`locus` CLI, `$LOCUS_CLI_BIN`).
"""

from __future__ import annotations

import os
import re
import subprocess
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

import locus

REPO = Path(__file__).resolve().parents[3]
SERVER_BIN = Path(os.environ.get("LOCUS_SERVER_BIN", REPO / "target" / "debug" / "locus-server"))
CLI_BIN = Path(os.environ.get("LOCUS_CLI_BIN", REPO / "target" / "debug" / "locus"))
START_TIMEOUT_S = 30.0


@dataclass
class Server:
    process: subprocess.Popen[str]
    addr: str
    logs: list[str]

    @property
    def url(self) -> str:
        return f"http://{self.addr}"


def _start(data_dir: Path, *extra: str) -> Server:
    if not SERVER_BIN.exists():
        pytest.fail(f"{SERVER_BIN} is missing: run `cargo build -p locus-server -p locus-client` first")
    args = [str(SERVER_BIN), "--listen", "127.0.0.1:0", "--log-format", "json", "--data-dir", str(data_dir), *extra]
    process = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    assert process.stderr is not None
    stderr = process.stderr
    found: list[str] = []
    logs: list[str] = []
    ready = threading.Event()

    def drain() -> None:
        # Reads every line (so the child never blocks on a full pipe) and
        # signals the "serving" one, which names the bound address.
        for line in stderr:
            logs.append(line)
            if not ready.is_set() and "locus-server serving" in line:
                m = re.search(r'"addr":"([^"]+)"', line)
                if m:
                    found.append(m.group(1))
                    ready.set()
        ready.set()

    threading.Thread(target=drain, daemon=True).start()
    if not ready.wait(START_TIMEOUT_S) or not found or not found[0]:
        process.kill()
        pytest.fail(f"locus-server did not report serving within {START_TIMEOUT_S} s: {''.join(logs)[-2000:]}")
    return Server(process, found[0], logs)


def _stop(server: Server) -> None:
    server.process.terminate()
    try:
        server.process.wait(timeout=20)
    except subprocess.TimeoutExpired:
        server.process.kill()
        server.process.wait()


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    s = _start(tmp_path_factory.mktemp("store"))
    yield s
    _stop(s)


@pytest.fixture
def fresh_server(tmp_path: Path) -> Iterator[Server]:
    """A server of its own, on an empty store (for a whole program such as
    the example, which expects to start from nothing)."""
    s = _start(tmp_path / "store")
    yield s
    _stop(s)


@pytest.fixture(scope="session")
def auth_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """Tokens on writes and reads."""
    s = _start(tmp_path_factory.mktemp("store-auth"), "--auth-tokens", "s3cret", "--auth-reads")
    yield s
    _stop(s)


@pytest.fixture
def client(server: Server) -> Iterator[locus.Locus]:
    with locus.Locus(server.url, timeout=60) as c:
        yield c
