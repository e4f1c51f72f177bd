"""ZeroMQ CURVE keys and the rule of when the learner needs them (PROTOCOL.md §13).

Key files are ZeroMQ's own certificate format, as ``zmq.auth.create_certificates`` writes them:
``NAME.key`` holds a public key, ``NAME.key_secret`` the public and the secret key.
``python -m learner_proc keygen DIR`` makes a server pair, a client pair and the learner's
allow-list of client public keys.
"""

from __future__ import annotations

import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth


class CurveError(ValueError):
    """A key file or folder is unusable, or an endpoint needs keys it was not given."""


def is_local_endpoint(endpoint: str) -> bool:
    """Whether only this machine can reach ``endpoint``: ``ipc://`` (as private as its folder),
    ``inproc://``, or ``tcp://`` on a loopback address (``127.0.0.0/8``, ``::1``,
    ``localhost``). ``tcp://*``, interface names, host names and other addresses are not."""
    scheme, _, rest = endpoint.partition("://")
    if scheme in ("ipc", "inproc"):
        return True
    if scheme != "tcp":
        return False
    host = rest.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def load_key(path: str | os.PathLike, secret: bool) -> tuple[bytes, bytes | None]:
    """``(public, secret)`` from a certificate file; ``secret`` says the secret key is needed.

    Raises :class:`CurveError` naming the file when it is missing, not a certificate, or lacks
    the secret key asked for.
    """
    path = Path(path)
    if not path.is_file():
        raise CurveError(f"{path}: no such key file")
    try:
        public, secret_key = zmq.auth.load_certificate(path)
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise CurveError(f"{path}: not a ZeroMQ certificate ({exc})") from exc
    if len(public or b"") != 40 or (secret and len(secret_key or b"") != 40):
        what = "secret key" if public and len(public) == 40 else "public key"
        raise CurveError(f"{path}: holds no valid CURVE {what}"
                         + (" (give the .key_secret file)" if secret else ""))
    return public, secret_key


def allowed_clients(folder: str | os.PathLike) -> list[Path]:
    """The ``*.key`` files of the allow-list ``folder``, each checked; at least one."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CurveError(f"{folder}: no such allow-list folder")
    keys = sorted(folder.glob("*.key"))
    for key in keys:
        load_key(key, secret=False)
    if not keys:
        raise CurveError(f"{folder}: holds no client public keys (*.key)")
    return keys


@dataclass(frozen=True)
class ClientKeys:
    """What a tracker needs to reach a CURVE learner: the learner's public key and its own
    key pair (whose public half is in the learner's allow-list)."""

    server_public: bytes
    public: bytes
    secret: bytes

    @classmethod
    def load(cls, server_key: str | os.PathLike, client_secret: str | os.PathLike,
             ) -> ClientKeys:
        server_public, _ = load_key(server_key, secret=False)
        public, secret = load_key(client_secret, secret=True)
        return cls(server_public, public, secret)  # type: ignore[arg-type]

    def apply(self, sock: zmq.Socket) -> None:
        """Make ``sock`` a CURVE client of the learner; call it before ``connect``."""
        sock.curve_serverkey = self.server_public
        sock.curve_publickey = self.public
        sock.curve_secretkey = self.secret
