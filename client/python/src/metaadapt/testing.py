"""A metaadapt-server process and a connection-cutting proxy, for tests of
code that uses metaadapt (the package's own tests and benchmarks use them).

    from metaadapt.testing import ServerProcess
    with ServerProcess(folder) as server:        # 127.0.0.1, port 0
        client = metaadapt.Client(server.target)

The server binary: the `binary` argument, else $METAADAPT_SERVER, else
metaadapt-server on PATH.

Thread safety: a ServerProcess belongs to one thread; a CuttingProxy's cut()
may be called from any thread.
"""

from __future__ import annotations

import os
import pathlib
import shutil
import socket
import subprocess
import threading
import time

__all__ = ["ServerProcess", "CuttingProxy", "server_binary"]


def server_binary() -> pathlib.Path:
    """$METAADAPT_SERVER, else metaadapt-server on PATH."""
    path = os.environ.get("METAADAPT_SERVER") or shutil.which("metaadapt-server")
    if not path or not os.access(path, os.X_OK):
        raise FileNotFoundError("no metaadapt-server: set METAADAPT_SERVER or put it on PATH")
    return pathlib.Path(path)


class ServerProcess:
    """A metaadapt-server on 127.0.0.1 with its SQLite file in `folder`.
    start() waits for the port it bound (port 0 the first time; the same
    port after a restart, so clients reconnect). Plaintext (--insecure,
    loopback only) unless `insecure` is False, when `flags` must give
    --tls_cert and --tls_key."""

    def __init__(self, folder: str | os.PathLike[str], *flags: str, binary: str | None = None,
                 start_timeout: float = 30.0, insecure: bool = True) -> None:
        self.folder = pathlib.Path(folder)
        self.flags = (*flags, "--insecure") if insecure else flags
        self.binary = pathlib.Path(binary) if binary else server_binary()
        self.start_timeout = start_timeout
        self.process: subprocess.Popen[bytes] | None = None
        self.port = 0

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def start(self) -> None:
        port_file = self.folder / "port"
        port_file.unlink(missing_ok=True)
        with open(self.folder / "server.log", "ab") as log:
            self.process = subprocess.Popen(
                [str(self.binary), f"--db={self.folder}/db.sqlite", f"--listen=127.0.0.1:{self.port}",
                 f"--port_file={port_file}", "--job_threads=1", *self.flags],
                stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + self.start_timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"metaadapt-server exited ({self.process.returncode}): "
                                   f"{(self.folder / 'server.log').read_text()[-2000:]}")
            if port_file.exists() and port_file.read_text().strip():
                self.port = int(port_file.read_text().strip())
                return
            time.sleep(0.02)
        self.process.kill()
        raise RuntimeError(f"metaadapt-server did not write its port within {self.start_timeout:g} s")

    @property
    def database(self) -> pathlib.Path:
        return self.folder / "db.sqlite"

    def create_token(self, role: str = "admin", name: str = "test") -> str:
        """A bearer token made on the database (`metaadapt-server token
        create`), before start() or after stop(): the server holds the file."""
        result = subprocess.run([str(self.binary), "token", "create", f"--role={role}", f"--name={name}",
                                 f"--db={self.database}"], capture_output=True, text=True, timeout=30)
        if result.returncode != 0:
            raise RuntimeError(f"token create failed: {result.stderr.strip()}")
        return result.stdout.strip()

    def stop(self, timeout: float = 20.0) -> None:
        """SIGTERM (a clean shutdown), SIGKILL after timeout."""
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.process = None

    def __enter__(self) -> "ServerProcess":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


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
