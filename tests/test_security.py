"""CURVE (PROTOCOL.md §13): who gets in, and when the learner refuses to bind.

A real :class:`LearnerServer` serves on ``tcp://127.0.0.1`` with CURVE in a thread (random
weights), its ZAP handler admitting the keys in ``keygen``'s allow-list. A client with an
allowed key gets its welcome and weights; one with a key not in the list, or without CURVE,
gets nothing at all within the timeout, and the learner opens no session for it.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
import zmq

from learner_proc.learner import OnlineLearner
from learner_proc.security import keygen, server_keys, start_authenticator
from learner_proc.server import LearnerServer
from shared import protocol as P
from shared.archs import arch_spec
from shared.curve import ClientKeys, CurveError, is_local_endpoint, load_key
from shared.models import build_model, model_state
from tracker_proc.link import LearnerLink

ROOT = Path(__file__).resolve().parent.parent
SPEC = arch_spec("alexnet3")
HELLO = P.Hello(stream="cam", model="alexnet3", patch_size=SPEC.patch_size)
REPLY_MS = 20_000
NOTHING_MS = 3_000  # how long "gets nothing" is waited for


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("keys")
    keygen(d / "ok", ["cam"])
    keygen(d / "other", ["intruder"])  # a valid key pair the learner does not list
    return d


@pytest.fixture
def curve_server(keys):
    torch.manual_seed(0)
    ctx = zmq.Context()
    log: list[str] = []
    auth = start_authenticator(ctx, keys / "ok" / "allowed", log.append)
    server = LearnerServer(OnlineLearner("alexnet3", model_state(build_model("alexnet3"))),
                           "tcp://127.0.0.1:0", log=log.append, context=ctx,
                           curve=server_keys(keys / "ok" / "server.key_secret"))
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    yield server, ctx
    server.stop()
    thread.join(10)
    auth.stop()
    ctx.destroy(linger=0)


def client(ctx: zmq.Context, endpoint: str, curve: ClientKeys | None) -> zmq.Socket:
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    if curve:
        curve.apply(sock)
    sock.connect(endpoint)
    return sock


def test_an_allowed_key_gets_welcome_and_weights(curve_server, keys):
    server, ctx = curve_server
    sock = client(ctx, server.endpoint, ClientKeys.load(keys / "ok" / "server.key",
                                                        keys / "ok" / "cam.key_secret"))
    sock.send_multipart(P.encode(HELLO))
    assert sock.poll(REPLY_MS)
    assert isinstance(P.decode(sock.recv_multipart()), P.Welcome)
    sock.send_multipart(P.encode(P.GetWeights(stream="cam")))
    assert sock.poll(REPLY_MS)
    weights = P.decode(sock.recv_multipart())
    assert isinstance(weights, P.Weights) and weights.digest == server.weights_digest()
    sock.close()


@pytest.mark.parametrize("who", ["unlisted key", "no CURVE", "wrong server key"])
def test_a_client_without_an_allowed_key_gets_nothing(curve_server, keys, who):
    server, ctx = curve_server
    curve = {
        "unlisted key": ClientKeys.load(keys / "ok" / "server.key",
                                        keys / "other" / "intruder.key_secret"),
        "no CURVE": None,
        # its own allowed key pair, but it believes another server's public key
        "wrong server key": ClientKeys.load(keys / "other" / "server.key",
                                            keys / "ok" / "cam.key_secret"),
    }[who]
    sock = client(ctx, server.endpoint, curve)
    sock.send_multipart(P.encode(HELLO))
    sock.send_multipart(P.encode(P.GetWeights(stream="cam")))
    assert not sock.poll(NOTHING_MS)  # no welcome, no weights, no error
    assert not server.sessions and server.errors == 0  # it never reached the protocol
    sock.close()


def test_the_tracker_link_uses_its_keys_on_both_connections(curve_server, keys):
    """LearnerLink with the keys: welcome, and its idle heartbeat connection stays up (a
    pulse without keys would fail its handshake and the link would call the learner lost)."""
    server, ctx = curve_server
    curve = ClientKeys.load(keys / "ok" / "server.key", keys / "ok" / "cam.key_secret")
    link = LearnerLink(server.endpoint, HELLO, context=ctx, timeout=20, curve=curve)
    try:
        assert isinstance(link.connect(), P.Welcome)
        link.start_sequence("s")
        patches = np.zeros((0, SPEC.patch_size, SPEC.patch_size, 3), np.uint8)
        for f in range(1, 4):
            assert link.send_frame(f, np.zeros((0, 4)), patches)
            link.weights_due(f)
        assert link.end_sequence(3) is not None and not link.stats.lost
    finally:
        link.close()
    bad = LearnerLink(server.endpoint, HELLO, context=ctx, timeout=20, mode="async")
    try:
        bad.connect()  # no keys: refused; the link notices and goes offline
        assert "refused this tracker's ZMTP handshake" in bad.stats.lost \
            or "connection to the learner closed" in bad.stats.lost, bad.stats.lost
    finally:
        bad.close()


@pytest.mark.parametrize("endpoint,local", [
    ("ipc:///tmp/x.sock", True), ("inproc://x", True), ("tcp://127.0.0.1:5555", True),
    ("tcp://127.3.4.5:1", True), ("tcp://localhost:5555", True), ("tcp://[::1]:5555", True),
    ("tcp://0.0.0.0:5555", False), ("tcp://*:5555", False), ("tcp://192.168.1.2:5555", False),
    ("tcp://eth0:5555", False), ("tcp://example.org:5555", False), ("ws://127.0.0.1:1", False),
])
def test_which_endpoints_are_local(endpoint, local):
    assert is_local_endpoint(endpoint) is local


def learner_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "learner_proc", *args], cwd=ROOT,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True,
                          text=True, timeout=120)


def test_binding_a_network_address_without_keys_is_refused():
    proc = learner_cli("--endpoint", "tcp://0.0.0.0:0")
    assert proc.returncode == 2
    assert "refusing to bind tcp://0.0.0.0:0 without CURVE" in proc.stderr
    assert "python -m learner_proc keygen DIR" in proc.stderr and "--insecure" in proc.stderr


def test_insecure_binds_with_a_warning(tmp_path):
    # --weights that do not exist: the learner stops (exit 2) right after the warning and
    # before it binds, so nothing listens on the network during the test.
    proc = learner_cli("--endpoint", "tcp://0.0.0.0:0", "--insecure", "--weights",
                       str(tmp_path / "none.npz"))
    assert "WARNING: --insecure: tcp://0.0.0.0:0 takes any client, unencrypted" in proc.stderr
    assert "refusing" not in proc.stderr and proc.returncode == 2


def test_keygen_writes_the_documented_files(tmp_path):
    proc = learner_cli("keygen", str(tmp_path / "k"), "--client", "cam1", "--client", "cam2")
    assert proc.returncode == 0, proc.stderr
    k = tmp_path / "k"
    names = sorted(str(p.relative_to(k)) for p in k.rglob("*") if p.is_file())
    assert names == ["allowed/cam1.key", "allowed/cam2.key", "cam1.key_secret",
                     "cam2.key_secret", "server.key", "server.key_secret"]
    for secret in ("server.key_secret", "cam1.key_secret"):
        assert (k / secret).stat().st_mode & 0o077 == 0
        assert load_key(k / secret, secret=True)[1]
    assert load_key(k / "allowed" / "cam1.key", secret=False)[0] == \
        load_key(k / "cam1.key_secret", secret=True)[0]
    again = learner_cli("keygen", str(k))
    assert again.returncode == 2 and "never overwrites" in again.stderr
    with pytest.raises(CurveError, match="holds no valid CURVE secret key"):
        load_key(k / "server.key", secret=True)
