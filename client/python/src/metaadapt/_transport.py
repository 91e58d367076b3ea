"""The connection under Client and Recorder: one gRPC channel to a server,
its stubs, the token sent with every call, and status codes turned into
metaadapt.errors exceptions.

Client (the calls of the services) and Recorder (the Record stream) both
stand on a Transport, so neither imports the other: a Client gives its
Recorders its Transport, and a Recorder made from a target makes its own.

Thread safety: a Transport may be shared by threads (gRPC channels and stubs
are thread safe).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from typing import Any

import grpc

from metaadapt import errors
from metaadapt.v1 import demonstration_pb2 as dpb
from metaadapt.v1 import demonstration_pb2_grpc as dgrpc
from metaadapt.v1 import model_pb2_grpc as mgrpc
from metaadapt.v1 import training_pb2_grpc as tgrpc

__all__ = ["TlsOptions", "Transport"]

# gRPC's own framing on top of a message (channel.h: ServerChannelArguments).
_FRAMING_BYTES = 64 * 1024


@dataclasses.dataclass(frozen=True)
class TlsOptions:
    """TLS to the server: the CA bundle that signed its certificate and, for
    mutual TLS, the client's certificate chain and key (PEM bytes)."""

    root_certificates: bytes | None = None
    certificate_chain: bytes | None = None
    private_key: bytes | None = None

    @classmethod
    def from_files(cls, ca_path: str | None = None, cert_path: str | None = None,
                   key_path: str | None = None) -> "TlsOptions":
        """From PEM files (the C++ tools' --tls_ca, --tls_cert, --tls_key)."""
        if (cert_path is None) != (key_path is None):
            raise errors.InvalidArgument("tls: a certificate needs its key (cert_path and key_path)")

        def read(path: str | None, name: str) -> bytes | None:
            if path is None:
                return None
            try:
                with open(path, "rb") as f:
                    return f.read()
            except OSError as e:
                raise errors.InvalidArgument(f"{name}: cannot read {path}: {e.strerror}") from e

        return cls(read(ca_path, "ca_path"), read(cert_path, "cert_path"), read(key_path, "key_path"))


class Transport:
    """One channel to a metaadapt server.

    Args:
        target: "host:port".
        tls: TLS options (None: plaintext, as on loopback).
        token: a bearer token ("mta_..."), sent on every call as
            "authorization: Bearer <token>".
        timeout: seconds the first call (GetServerInfo, which sizes the
            channel's message limits) may take, connecting included; also
            the default deadline of unary calls.
        max_message_bytes: the channel's send and receive limit; None asks
            the server (its --max_message_bytes), so that every frame it took
            can be read back.
        keepalive_seconds, keepalive_timeout_seconds: HTTP/2 pings while a
            call is open, and how long one may go unanswered before the
            connection is given up (0 turns them off).
    """

    def __init__(self, target: str, *, tls: TlsOptions | None = None, token: str | None = None,
                 timeout: float = 10.0, max_message_bytes: int | None = None,
                 keepalive_seconds: float = 20.0, keepalive_timeout_seconds: float = 10.0) -> None:
        if not target:
            raise errors.InvalidArgument("target: empty")
        self.target = target
        self.tls = tls
        self.timeout = timeout
        self.metadata: tuple[tuple[str, str], ...] = (
            (("authorization", f"Bearer {token}"),) if token else ())
        self._keepalive = (keepalive_seconds, keepalive_timeout_seconds)
        if max_message_bytes is None:
            probe = self._make_channel(4 * 1024 * 1024)
            try:
                info = self.call(dgrpc.DemonstrationServiceStub(probe).GetServerInfo,
                                 dpb.GetServerInfoRequest(), timeout=timeout)
            finally:
                probe.close()
            max_message_bytes = info.max_message_bytes or 16 * 1024 * 1024
        self.max_message_bytes = max_message_bytes
        self.channel = self._make_channel(max_message_bytes + _FRAMING_BYTES)
        self.demonstrations = dgrpc.DemonstrationServiceStub(self.channel)
        self.training = tgrpc.TrainingServiceStub(self.channel)
        self.models = mgrpc.ModelServiceStub(self.channel)

    def _make_channel(self, limit: int) -> grpc.Channel:
        keepalive, keepalive_timeout = self._keepalive
        options: list[tuple[str, Any]] = [
            ("grpc.max_receive_message_length", limit),
            ("grpc.max_send_message_length", limit),
        ]
        if keepalive > 0:
            options += [("grpc.keepalive_time_ms", int(keepalive * 1000)),
                        ("grpc.keepalive_timeout_ms", int(keepalive_timeout * 1000)),
                        ("grpc.keepalive_permit_without_calls", 0),
                        ("grpc.http2.max_pings_without_data", 0)]
        if self.tls is None:
            return grpc.insecure_channel(self.target, options=options)
        credentials = grpc.ssl_channel_credentials(self.tls.root_certificates, self.tls.private_key,
                                                   self.tls.certificate_chain)
        return grpc.secure_channel(self.target, credentials, options=options)

    def call(self, method: Callable[..., Any], request: Any, timeout: float | None = None) -> Any:
        """A unary call; a failed one raises its metaadapt.errors exception."""
        try:
            return method(request, timeout=self.timeout if timeout is None else timeout,
                          metadata=self.metadata)
        except grpc.RpcError as e:
            raise errors.from_rpc_error(e) from None

    def stream(self, method: Callable[..., Any], request: Any, timeout: float | None = None) -> Iterator[Any]:
        """A server stream's messages; an iterator dropped early cancels its call."""
        call = method(request, timeout=timeout, metadata=self.metadata)
        try:
            yield from call
        except grpc.RpcError as e:
            raise errors.from_rpc_error(e) from None
        finally:
            call.cancel()

    def close(self) -> None:
        """Closes the channel; calls in flight are cancelled."""
        self.channel.close()
