"""Fixtures of the Python client's tests: a real metaadapt-server process
on 127.0.0.1 (port 0, the bound port read from --port_file) with a SQLite
file in a temporary folder, and a loopback TCP proxy that can cut every
connection through it.

The server binary: $METAADAPT_SERVER, else build/release/server/metaadapt-server
of the repository (deploy/test.sh builds it first).
"""

from __future__ import annotations

import os
import pathlib
import socket
import subprocess
import threading
import time
from collections.abc import Iterator

import pytest

REPO = pathlib.Path(__file__).resolve().parents[3]


def server_binary() -> pathlib.Path:
    path = pathlib.Path(os.environ.get("METAADAPT_SERVER", REPO / "build/release/server/metaadapt-server"))
    if not os.access(path, os.X_OK):
        pytest.fail(f"no metaadapt-server at {path}: build it (deploy/build.sh release) or set METAADAPT_SERVER")
    return path


class Server:
    """A metaadapt-server process; start() waits for its port file."""

    def __init__(self, folder: pathlib.Path, *flags: str) -> None:
        self.folder = folder
        self.flags = flags
        self.process: subprocess.Popen[bytes] | None = None
        self.port = 0

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def start(self) -> None:
        port_file = self.folder / "port"
        port_file.unlink(missing_ok=True)
        log = open(self.folder / "server.log", "ab")
        listen = f"127.0.0.1:{self.port}"  # 0 the first time; the same port after a restart
        self.process = subprocess.Popen(
            [str(server_binary()), f"--db={self.folder}/db.sqlite", f"--listen={listen}",
             f"--port_file={port_file}", "--insecure", "--job_threads=1", *self.flags],
            stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"metaadapt-server exited ({self.process.returncode}): "
                                   f"{(self.folder / 'server.log').read_text()[-2000:]}")
            if port_file.exists() and port_file.read_text().strip():
                self.port = int(port_file.read_text().strip())
                return
            time.sleep(0.02)
        self.process.kill()
        raise RuntimeError("metaadapt-server did not write its port within 30 s")

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.process = None


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    s = Server(tmp_path_factory.mktemp("server"))
    s.start()
    yield s
    s.stop()


@pytest.fixture(scope="module")
def client(server: Server) -> Iterator["metaadapt.Client"]:  # noqa: F821
    import metaadapt

    c = metaadapt.Client(server.target)
    yield c
    c.close()


class CuttingProxy:
    """A TCP proxy on 127.0.0.1 in front of the server. cut() closes every
    connection through it at once, as a dropped link does; new connections
    are accepted again right after."""

    def __init__(self, upstream_port: int) -> None:
        self._upstream = ("127.0.0.1", upstream_port)
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._lock = threading.Lock()
        self._sockets: list[socket.socket] = []
        self.cuts = 0
        self.connections = 0
        self._closed = False
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def _accept(self) -> None:
        while True:
            try:
                downstream, _ = self._listener.accept()
            except OSError:
                return  # closed
            try:
                upstream = socket.create_connection(self._upstream, timeout=5)
            except OSError:
                downstream.close()
                continue
            with self._lock:
                self._sockets += [downstream, upstream]
                self.connections += 1
            for a, b in ((downstream, upstream), (upstream, downstream)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def cut(self) -> None:
        with self._lock:
            sockets, self._sockets = self._sockets, []
            self.cuts += 1
        for s in sockets:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()

    def close(self) -> None:
        self._listener.close()
        self.cut()


@pytest.fixture
def proxy(server: Server) -> Iterator[CuttingProxy]:
    p = CuttingProxy(server.port)
    yield p
    p.close()
