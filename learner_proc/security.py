"""CURVE for the learner: key generation, the allow-list authenticator, the binding rule.

The learner binds a local endpoint (``ipc://``, ``inproc://``, loopback ``tcp://``) in the
clear. Any other endpoint needs CURVE (``--curve-secret`` and ``--curve-allow``): traffic is
encrypted, and a ZAP handler admits only connections whose client public key is in the
allow-list folder; the others get no ZMTP session at all, so not one message. ``--insecure``
is the only way to bind a network address without keys.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

from shared.curve import CurveError, allowed_clients, is_local_endpoint, load_key

ALLOWED = "allowed"  # keygen's allow-list subfolder


def keygen(folder: str | os.PathLike, clients: list[str]) -> list[Path]:
    """Write a server key pair, one key pair per client name and the allow-list folder.

    ``folder/server.key`` (public: give it to every tracker), ``folder/server.key_secret``
    (stays with the learner), ``folder/NAME.key_secret`` (give it to that tracker) and
    ``folder/allowed/NAME.key`` (the allow-list). Secret files are made readable by their
    owner only. Existing files are never overwritten. Returns the files written.
    """
    folder = Path(folder)
    names = ["server", *clients]
    if len(set(names)) != len(names) or any(not n or "/" in n for n in names):
        raise CurveError(f"client names must be distinct, non-empty, not 'server': {clients}")
    taken = [folder / f"{n}{s}" for n in names for s in (".key", ".key_secret")
             if (folder / f"{n}{s}").exists()]
    if taken:
        raise CurveError(f"{taken[0]}: exists; keygen never overwrites keys")
    (folder / ALLOWED).mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for name in names:
        public, secret = (Path(p) for p in zmq.auth.create_certificates(folder, name))
        os.chmod(secret, 0o600)
        written += [public, secret]
        if name != "server":
            shutil.copy(public, folder / ALLOWED / public.name)
            written.append(folder / ALLOWED / public.name)
            public.unlink()  # the learner's copy in allowed/ is the one that counts
            written.remove(public)
    return written


def check_binding(endpoint: str, curve_secret: str | None, curve_allow: str | None,
                  insecure: bool) -> None:
    """Refuse (:class:`CurveError`) a network endpoint without CURVE unless ``insecure``, and
    contradictory or half-given key options."""
    if (curve_secret is None) != (curve_allow is None):
        raise CurveError("--curve-secret and --curve-allow go together")
    if curve_secret and insecure:
        raise CurveError("--insecure contradicts --curve-secret: choose one")
    if curve_secret or insecure or is_local_endpoint(endpoint):
        return
    raise CurveError(
        f"refusing to bind {endpoint} without CURVE: anyone who can reach it could stream "
        "frames to the learner and read its weights. Make keys with `python -m learner_proc "
        "keygen DIR` and pass --curve-secret DIR/server.key_secret --curve-allow DIR/allowed "
        "(trackers: --curve-server-key DIR/server.key --curve-client-secret "
        "DIR/client.key_secret), bind a loopback or ipc:// endpoint, or pass --insecure on a "
        "network you trust")


def start_authenticator(context: zmq.Context, allow: str | os.PathLike,
                        log: Callable[[str], None]) -> ThreadAuthenticator:
    """Start the ZAP handler of ``context``, admitting CURVE clients whose public key is in
    ``allow`` (read once, now: restart the learner to change the list)."""
    keys = allowed_clients(allow)
    auth = ThreadAuthenticator(context)
    auth.start()
    auth.configure_curve(domain="*", location=str(allow))
    log(f"CURVE: {len(keys)} client keys allowed from {allow}")
    return auth


def server_keys(curve_secret: str | os.PathLike) -> tuple[bytes, bytes]:
    """``(public, secret)`` of the learner from its ``server.key_secret``."""
    public, secret = load_key(curve_secret, secret=True)
    assert secret is not None
    return public, secret
