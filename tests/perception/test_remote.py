"""Estimators served from another process: a real `boxgrasp serve` process on loopback and
the client estimator (`ws://HOST:PORT`) against it, its faults, and the server's answers to
bad messages."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import msgpack
import numpy as np
import pytest
from websockets.sync.client import connect
from websockets.sync.server import serve as ws_serve

from perception.detection import detection_from_mask
from perception.estimators.base import make_estimator
from perception.estimators.rgbd import RGBDEstimator
from perception.exceptions import InvalidInputError, RemoteEstimatorError
from perception.references import render_query, render_references
from perception.registration import build_record
from perception.remote.protocol import (
    PROTOCOL_VERSION,
    PackBuffer,
    ProtocolError,
    decode,
    encode,
    pack,
    recv_message,
    send_message,
    unpack,
)
from perception.types import Query
from scenes.procedural import TEST_SEEDS, make_object
from sim.object_view import ObjectViewRenderer
from tasks.cli import main

ROOT = Path(__file__).resolve().parents[2]

SLOW = textwrap.dedent(
    '''
    import time
    import numpy as np
    from perception.estimators import Estimator
    from perception.types import PoseEstimate

    class Slow(Estimator):
        """Answers the box centre 0.5 m ahead after delay_s seconds."""

        def __init__(self, delay_s: float = 0.0):
            self.delay_s = delay_s

        def estimate(self, query, record):
            time.sleep(self.delay_s)
            T = np.eye(4)
            T[2, 3] = 0.5
            return PoseEstimate(T, 0.25, timings_ms={"total": 1e3 * self.delay_s})
    '''
)


@pytest.fixture(scope="module")
def plugin_path(tmp_path_factory) -> str:
    folder = tmp_path_factory.mktemp("remote_plugins")
    (folder / "slow_33.py").write_text(SLOW)
    return str(folder)


@contextmanager
def served(name: str, *args: str, port: int = 0, path: str = ""):
    """`boxgrasp serve NAME` in its own process; yields (url, process)."""
    env = {**os.environ, "PYTHONPATH": f"{path}:{ROOT}" if path else str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "tasks.cli", "serve", name, "--port", str(port), *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        line = proc.stdout.readline()
        assert line.startswith("serving "), (line, proc.stderr.read() if proc.poll() else "")
        url = line.split(" on ", 1)[1].split()[0]
        yield url, proc
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
        proc.stderr.close()


@pytest.fixture(scope="module")
def scene():
    """An object registered in process (the remote views kept too) and two queries."""
    asset = make_object("lblock", TEST_SEEDS[2])
    rng = np.random.default_rng(0)
    views = render_references(asset, 5, rng)
    record = build_record(views, rng, name=asset.name)
    record = record.with_features("rgbd", RGBDEstimator().prepare(views, record))
    with ObjectViewRenderer(asset, 320, 240) as r:
        vs = [render_query(r, asset, np.random.default_rng([1, i])) for i in range(2)]
    queries = [Query(v.rgb, v.K, detection_from_mask(v.mask), v.depth) for v in vs]
    return views, record, queries


def _with_remote(remote, views, record):
    return record.with_features(remote.feature_key, remote.prepare(views, record))


@pytest.fixture(scope="module")
def slow(plugin_path):
    with served("slow_33:Slow", path=plugin_path) as (url, proc):
        yield url, proc


@pytest.mark.parametrize("transport", ["ws", "tcp"])
def test_rgbd_over_the_wire_gives_the_in_process_poses_bit_for_bit(scene, transport):
    views, record, queries = scene
    local = RGBDEstimator()
    with served("rgbd", "--transport", transport) as (url, _):
        assert url.startswith(f"{transport}://")
        remote = make_estimator(url)
        rec = _with_remote(remote, views, record)
        hello = remote.handshake()
        assert hello["name"] == "rgbd" and hello["can_track"] and hello["needs_depth"]
        for q in queries:
            a, b = local.estimate(q, record), remote.estimate(q, rec)
            assert a.ok and b.ok
            assert np.array_equal(a.T_cam_obj, b.T_cam_obj) and a.confidence == b.confidence
        assert "register" not in b.timings_ms  # registered once, with the first query
        a = local.track(queries[1], record, local.estimate(queries[0], record).T_cam_obj)
        b = remote.track(queries[1], rec, remote.estimate(queries[0], rec).T_cam_obj)
        assert np.array_equal(a.T_cam_obj, b.T_cam_obj)


@pytest.mark.parametrize("scheme", ["ws", "tcp"])
def test_a_server_that_is_not_there_is_one_error_at_once(scene, scheme):
    views, record, queries = scene
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # free once closed: nothing listens there
    remote = make_estimator(f"{scheme}://127.0.0.1:{port}", connect_timeout_s=2)
    t = time.perf_counter()
    with pytest.raises(RemoteEstimatorError, match=r"cannot connect to \w+://127\.0\.0\.1.*serve"):
        remote.estimate(queries[0], _with_remote(remote, views, record))
    assert time.perf_counter() - t < 2.0


def test_a_slow_server_times_out_and_is_used_again_after(scene, slow, plugin_path):
    views, record, queries = scene
    url, _ = slow
    quick = make_estimator(url, timeout_s=5)
    rec = _with_remote(quick, views, record)
    assert quick.estimate(queries[0], rec).ok  # registered, fast
    with served("slow_33:Slow", "--estimator-arg", "slow_33:Slow.delay_s=1.5",
                path=plugin_path) as (slow_url, _):  # fmt: skip
        impatient = make_estimator(slow_url, timeout_s=0.3)
        rec = _with_remote(impatient, views, record)
        with pytest.raises(RemoteEstimatorError, match=r"did not answer .* within 0.3 s"):
            impatient.estimate(queries[0], rec)
        impatient.timeout_s = 5.0
        est = impatient.estimate(queries[0], rec)  # a new connection, the server is free again
        assert est.ok and est.T_cam_obj[2, 3] == 0.5 and est.timings_ms["total"] >= 1400


@pytest.mark.parametrize("transport", ["ws", "tcp"])
def test_a_server_killed_mid_call_is_an_error_and_used_again_when_it_is_back(
    scene, plugin_path, transport
):
    views, record, queries = scene
    arg = ("--estimator-arg", "slow_33:Slow.delay_s=1.0", "--transport", transport)
    with served("slow_33:Slow", *arg, path=plugin_path) as (url, proc):
        remote = make_estimator(url, timeout_s=10)
        rec = _with_remote(remote, views, record)
        threading.Timer(0.5, proc.kill).start()
        with pytest.raises(RemoteEstimatorError, match="closed the connection.*stopped or crash"):
            remote.estimate(queries[0], rec)
        proc.wait()
        with pytest.raises(RemoteEstimatorError, match="cannot connect|closed the connection"):
            remote.estimate(queries[0], rec)  # down (a dying listener may accept, then reset)
    port = url.rsplit(":", 1)[1]
    with served("slow_33:Slow", "--transport", transport, port=int(port), path=plugin_path) as (
        url2,
        _,
    ):
        assert url2 == url
        est = remote.estimate(queries[0], rec)
        assert est.ok and "register" in est.timings_ms  # the new server got the object again


@contextmanager
def fake_server(answer):
    """A WebSocket server (no boxgrasp in it) whose connection handler is `answer(ws)`."""
    with ws_serve(answer, "127.0.0.1", 0, compression=None, max_size=None) as server:
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        try:
            yield f"ws://127.0.0.1:{server.socket.getsockname()[1]}"
        finally:
            server.shutdown()
            thread.join()


def _hello(version=PROTOCOL_VERSION) -> bytes:
    return pack({"type": "hello", "protocol": version, "name": "fake", "server_id": "x",
                 "needs_depth": False, "can_track": False, "settings": {}})  # fmt: skip


def _answers(*replies):
    """A handler sending the hello, then answering each request with the next reply (a
    function of the request)."""

    def handler(ws):
        ws.send(_hello())
        for reply in replies:
            request = unpack(ws.recv())
            ws.send(reply(request))
        time.sleep(0.5)

    return handler


@pytest.mark.parametrize(
    "handler, words",
    [
        (lambda ws: ws.send(b"\xc1\x00garbage"), "handshake with something that is not the"),
        (lambda ws: ws.send(_hello(version=99)), "speaks remote-estimator protocol 99"),
        (lambda ws: time.sleep(3), "did not answer the handshake within 1 s"),
        (_answers(lambda r: b"\x93\x01\x02"), "not the protocol"),
        (_answers(lambda r: pack({"type": "ok", "id": r["id"] + 7})), "with id"),
        (
            _answers(
                lambda r: pack({"type": "ok", "id": r["id"]}),
                lambda r: pack({"type": "result", "id": r["id"], "result": {"T_cam_obj": "up"}}),
            ),
            "malformed result: a success needs T_cam_obj",
        ),
        (
            _answers(
                lambda r: pack({"type": "ok", "id": r["id"]}),
                lambda r: pack(
                    {
                        "type": "result",
                        "id": r["id"],
                        "result": {"T_cam_obj": np.eye(4), "confidence": 7},
                    }
                ),
            ),
            "confidence must be a number in",
        ),  # fmt: skip
    ],
)
def test_a_peer_that_answers_garbage_or_another_version_is_a_clear_error(scene, handler, words):
    views, record, queries = scene
    with fake_server(handler) as url:
        remote = make_estimator(url, connect_timeout_s=1, timeout_s=2)
        with pytest.raises(RemoteEstimatorError, match=words):
            remote.estimate(queries[0], _with_remote(remote, views, record))


def test_bad_messages_never_crash_the_server(scene, slow):
    views, record, queries = scene
    url, proc = slow
    bad_array = {"__nd__": True, "dtype": "<f4", "shape": [2, 2], "data": b"abc"}
    sent = [
        (b"\xc1garbage", "bad_request"),
        ("a text frame", "bad_request"),
        (msgpack.packb({"no": "type"}), "bad_request"),
        (pack({"type": "dance", "id": 1}), "unsupported"),
        (pack({"type": "estimate", "id": 2, "key": 5, "query": {}}), "bad_request"),
        (pack({"type": "estimate", "id": 3, "key": "nobody", "query": {}}), "unknown_object"),
        (msgpack.packb({"type": "register", "id": 4, "key": "k",
                        "registration": {"views": [{"rgb": bad_array}]}}), "bad_request"),
        (pack({"type": "register", "id": 5, "key": "k", "registration": {"views": []}}),
         "bad_request"),
    ]  # fmt: skip
    with connect(url, compression=None) as ws:
        assert unpack(ws.recv())["type"] == "hello"
        for frame, code in sent:
            ws.send(frame)
            reply = unpack(ws.recv(timeout=5))
            assert reply["type"] == "error" and reply["code"] == code, (frame, reply)
    remote = make_estimator(url)
    assert remote.estimate(queries[0], _with_remote(remote, views, record)).ok
    assert proc.poll() is None


def test_the_pieces_of_a_message_are_the_bytes_pack_makes_and_large_arrays_are_not_copied():
    rng = np.random.default_rng(3)
    depth = rng.random((300, 400), dtype=np.float32)
    message = {"type": "estimate", "id": 7, "key": "k" * 37, "query": {
        "rgb": rng.integers(0, 255, (300, 400, 3), dtype=np.uint8), "depth": depth,
        "mask": rng.random((300, 400)) > 0.5, "K": np.eye(3), "score": 0.5, "none": None,
        "tuple": (1, 2.5, "x"), "small": np.arange(5, dtype=np.int16), "raw": b"\x01" * 70000,
    }}  # fmt: skip
    buffer = PackBuffer()
    for _ in range(2):  # the kept buffer, used again
        pieces = buffer.pack(message)
        assert b"".join(bytes(piece) for piece in pieces) == pack(message)
    views = [piece for piece in pieces if isinstance(piece, memoryview)]
    assert len(views) == 3 and any(np.shares_memory(np.asarray(v), depth) for v in views)


def test_arrays_travel_with_dtype_shape_and_bytes_and_nothing_else():
    a = {"x": np.arange(12, dtype=np.uint16).reshape(3, 4), "y": [np.float32(2.5), None]}
    back = decode(msgpack.unpackb(msgpack.packb(encode(a)), raw=False))
    assert back["x"].dtype == np.uint16 and np.array_equal(back["x"], a["x"])
    assert back["y"] == [2.5, None]
    with pytest.raises(ProtocolError, match="cannot travel"):
        encode(np.array([object()], dtype=object))
    with pytest.raises(ProtocolError, match="needs 16 bytes"):
        decode({"__nd__": True, "dtype": "<f4", "shape": [4], "data": b"123"})
    with pytest.raises(ProtocolError, match="malformed array"):
        decode({"__nd__": True, "dtype": "|O", "shape": [1], "data": b"12345678"})


@pytest.mark.parametrize("url", ["http://a:1", "ws://nohost", "ws://:80", 7, "ws://a:x", "tcp://b"])
def test_a_malformed_url_is_refused(url):
    with pytest.raises(InvalidInputError, match="ws://HOST:PORT or tcp://HOST:PORT"):
        make_estimator("ws://x:1").__class__(url)


def test_serve_refuses_an_unknown_estimator_and_a_taken_port(capsys):
    assert main(["serve", "nope33"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown estimator 'nope33'" in err[0]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        assert main(["serve", "oracle", "--port", str(s.getsockname()[1])]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot listen on 127.0.0.1" in err[0] and "--port" in err[0]


def test_the_protocol_module_runs_without_boxgrasp(scene, tmp_path):
    """protocol.py copied alone into a folder serves a plain object (numpy, msgpack and
    websockets only), as it would in another estimator's environment."""
    (tmp_path / "protocol.py").write_text((ROOT / "perception/remote/protocol.py").read_text())
    code = textwrap.dedent(
        """
        import sys, threading
        import numpy as np
        import protocol
        assert not [m for m in sys.modules if m.split(".")[0] in
                    ("perception", "tasks", "sim", "scenes", "geometry")]

        class Mine(protocol.ServedEstimator):
            name = "mine"
            def register(self, key, registration):
                self.n = len(registration["views"])
            def estimate(self, key, query):
                T = np.eye(4)
                T[2, 3] = self.n
                return {"T_cam_obj": T, "confidence": 1.0, "failure": None, "timings_ms": {}}

        server = protocol.make_server(Mine(), "127.0.0.1", 0)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        print(server.socket.getsockname()[1], flush=True)
        sys.stdin.read()
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code], cwd=tmp_path, stdin=subprocess.PIPE,
        stdout=subprocess.PIPE, text=True, env={"PYTHONPATH": str(tmp_path)},
    )  # fmt: skip
    try:
        port = int(proc.stdout.readline())
        views, record, queries = scene
        remote = make_estimator(f"ws://127.0.0.1:{port}")
        est = remote.estimate(queries[0], _with_remote(remote, views, record))
        assert est.ok and est.T_cam_obj[2, 3] == 5
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
        proc.stdin.close()


def test_the_tcp_transport_answers_bad_messages_and_a_bad_length_and_goes_on(scene, plugin_path):
    views, record, queries = scene
    with served("slow_33:Slow", "--transport", "tcp", path=plugin_path) as (url, proc):
        port = int(url.rsplit(":", 1)[1])
        with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
            assert unpack(recv_message(sock))["type"] == "hello"
            send_message(sock, b"\xc1garbage")
            assert unpack(recv_message(sock))["code"] == "bad_request"
            sock.sendall((2**62).to_bytes(8, "big"))  # a length no message has
            reply = unpack(recv_message(sock))
            assert reply["code"] == "bad_request" and "over the limit" in reply["message"]
            assert sock.recv(1) == b""  # and the server hung up
        remote = make_estimator(url)
        assert remote.estimate(queries[0], _with_remote(remote, views, record)).ok
        assert proc.poll() is None


def test_a_connection_closed_between_calls_is_opened_again_without_an_error(scene):
    """A server that hangs up after each answer (as one whose keepalive gave up on an idle
    client would): the next call finds the close before it sends and connects again."""
    views, record, queries = scene
    connections = []
    T = np.eye(4)
    T[2, 3] = 0.5

    def reply(r):
        if r["type"] == "register":
            return pack({"type": "ok", "id": r["id"]})
        res = {"T_cam_obj": T, "confidence": 1.0, "failure": None, "timings_ms": {}}
        return pack({"type": "result", "id": r["id"], "result": res})

    def handler(ws):
        connections.append(ws)
        ws.send(_hello())
        for _ in range(2 if len(connections) == 1 else 1):  # register and estimate, then one
            ws.send(reply(unpack(ws.recv())))

    with fake_server(handler) as url:
        remote = make_estimator(url, timeout_s=5)
        rec = _with_remote(remote, views, record)
        assert remote.estimate(queries[0], rec).ok
        time.sleep(0.3)  # the server has closed by now
        est = remote.estimate(queries[1], rec)  # same server_id: no new registration
        assert est.ok and est.T_cam_obj[2, 3] == 0.5 and "register" not in est.timings_ms
    assert len(connections) == 2


def test_the_server_answers_fragments_and_pings_and_outlives_a_peer_that_is_not_websocket(
    scene, slow
):
    views, record, queries = scene
    url, proc = slow
    port = int(url.rsplit(":", 1)[1])
    for junk in (b"\x00\xffnot http\r\n\r\n", b"GET / HTTP/1.1\r\nHost: x\r\n\r\n"):
        with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
            sock.sendall(junk)
            answer = sock.recv(4096)
            assert answer == b"" or answer.startswith(b"HTTP/1.1 4")  # refused, hung up
    with connect(url, compression=None) as ws:
        assert unpack(ws.recv())["type"] == "hello"
        assert ws.ping().wait(5)
        frame = pack({"type": "dance", "id": 9})
        ws.send([frame[:3], frame[3:]])  # one message in two frames
        reply = unpack(ws.recv(timeout=5))
        assert reply["id"] == 9 and reply["code"] == "unsupported"
    remote = make_estimator(url)
    assert remote.estimate(queries[0], _with_remote(remote, views, record)).ok
    assert proc.poll() is None


def test_a_server_process_keeps_freed_memory_so_a_fresh_query_buffer_faults_no_pages():
    """What `make_server` asks of glibc: a 2.4 MB buffer freed and allocated again reuses its
    pages (each fault costs ~5 us; a query's copies fault ~600 pages each otherwise)."""
    code = textwrap.dedent(
        """
        import resource, sys
        sys.path.insert(0, sys.argv[1])
        from perception.remote.protocol import keep_freed_memory

        def faults(payload):
            bytes(bytearray(payload))  # once, to map what is kept
            f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            for _ in range(5):
                bytes(bytearray(payload))
            return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0

        payload = bytes(2_458_013)
        before = faults(payload)
        took = keep_freed_memory()
        print(before, took, faults(payload))
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(ROOT)], capture_output=True, text=True, check=True
    ).stdout.split()
    before, took, after = int(out[0]), out[1] == "True", int(out[2])
    if not took:
        pytest.skip("not glibc: keep_freed_memory changes nothing here")
    assert after < 50, f"{after} page faults in 5 copies after keep_freed_memory, {before} before"
