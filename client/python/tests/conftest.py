"""Fixtures of the Python client's tests: a real metaadapt-server process
on 127.0.0.1 (port 0) with a SQLite file in a temporary folder
(metaadapt.testing.ServerProcess), and a loopback proxy that can cut every
connection through it (CuttingProxy).

The server binary: $METAADAPT_SERVER, else build/release/server/metaadapt-server
of the repository (deploy/test.sh builds it first).
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Iterator

import pytest

import metaadapt
from metaadapt.testing import CuttingProxy, ServerProcess

REPO = pathlib.Path(__file__).resolve().parents[3]
os.environ.setdefault("METAADAPT_SERVER", str(REPO / "build/release/server/metaadapt-server"))


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    with ServerProcess(tmp_path_factory.mktemp("server")) as s:
        yield s


@pytest.fixture(scope="module")
def client(server: ServerProcess) -> Iterator[metaadapt.Client]:
    with metaadapt.Client(server.target) as c:
        yield c


@pytest.fixture
def proxy(server: ServerProcess) -> Iterator[CuttingProxy]:
    p = CuttingProxy(server.port)
    yield p
    p.close()
