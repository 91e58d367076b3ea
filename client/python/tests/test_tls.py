"""TLS and tokens from Python: a real server with certificates made at test
time by openssl (a test CA and a server certificate for 127.0.0.1), and a
bearer token made on its database; the Client and the Recorder connect with
TlsOptions and the token, and what lacks either is refused with the right
exception."""

from __future__ import annotations

import pathlib
import shutil
import subprocess

import numpy as np
import pytest

import metaadapt
from metaadapt import errors
from metaadapt.testing import ServerProcess


def openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)


def make_certificates(folder: pathlib.Path, ca: str) -> None:
    """EC P-256 (quick to make), as tests/integration/test_certs.h does."""
    openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-days", "2",
            "-subj", f"/CN=metaadapt-test-{ca}", "-keyout", str(folder / f"{ca}.key"), "-out", str(folder / f"{ca}.pem"))


def make_server_certificate(folder: pathlib.Path) -> None:
    (folder / "server.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth\n")
    openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-subj", "/CN=localhost",
            "-keyout", str(folder / "server.key"), "-out", str(folder / "server.csr"))
    openssl("x509", "-req", "-days", "2", "-in", str(folder / "server.csr"), "-CA", str(folder / "ca.pem"),
            "-CAkey", str(folder / "ca.key"), "-CAcreateserial", "-extfile", str(folder / "server.ext"),
            "-out", str(folder / "server.pem"))


@pytest.fixture(scope="module")
def tls_server(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.fail("openssl (Debian: openssl) is needed")
    folder = tmp_path_factory.mktemp("tls")
    make_certificates(folder, "ca")
    make_certificates(folder, "other-ca")
    make_server_certificate(folder)
    server = ServerProcess(folder, f"--tls_cert={folder}/server.pem", f"--tls_key={folder}/server.key",
                           insecure=False)
    token = server.create_token()
    assert token.startswith("mta_"), token
    server.start()
    yield server, folder, token
    server.stop()


def test_tls_with_a_token_records_and_reads_back(tls_server):
    server, folder, token = tls_server
    tls = metaadapt.TlsOptions.from_files(ca_path=str(folder / "ca.pem"))
    with metaadapt.Client(server.target, tls=tls, token=token) as client:
        client.create_task("tls-task", split="train")
        with client.recorder() as rec:
            ep = rec.start_episode("tls-task")
            for i in range(10):
                rec.add_step(ep, np.full((8, 8, 3), i, np.uint8), expert_action=i % 5)
            rec.end_episode(ep)
        assert [s.index for s in client.read_steps(ep)] == list(range(10))


def test_without_a_token_the_call_is_unauthenticated(tls_server):
    server, folder, _ = tls_server
    tls = metaadapt.TlsOptions.from_files(ca_path=str(folder / "ca.pem"))
    with pytest.raises(errors.Unauthenticated):
        metaadapt.Client(server.target, tls=tls, timeout=5)


def test_a_server_the_client_does_not_trust_is_unavailable(tls_server):
    server, folder, token = tls_server
    other = metaadapt.TlsOptions.from_files(ca_path=str(folder / "other-ca.pem"))
    with pytest.raises(errors.Unavailable):
        metaadapt.Client(server.target, tls=other, token=token, timeout=5)
    with pytest.raises(errors.Unavailable):  # plaintext to a TLS port
        metaadapt.Client(server.target, token=token, timeout=5)


def test_tls_files_that_cannot_be_read_are_named(tmp_path):
    with pytest.raises(errors.InvalidArgument, match="ca_path"):
        metaadapt.TlsOptions.from_files(ca_path=str(tmp_path / "missing.pem"))
    with pytest.raises(errors.InvalidArgument, match="key"):
        metaadapt.TlsOptions.from_files(cert_path=str(tmp_path / "c.pem"))
