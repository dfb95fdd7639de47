"""`RemoteEstimator`: an estimator served from another process, as an Estimator here.

`make_estimator("ws://127.0.0.1:8765")` (or `--estimator ws://HOST:PORT`) builds one; it
connects on first use, not when built. Registration (`prepare`) only keeps the reference
views in the record's features (under `feature_key`), so that a record carries what any
server needs: the first estimate of an object on a server sends its registration ("register",
once per object and server, again after the server restarted), then each query travels
alone. docs/remote_estimator.md specifies the protocol (`perception.remote.protocol`).

Every way the remote call can fail (no server, a timeout, a connection closed mid-call, an
answer that is not the protocol, another protocol version, the served estimator raising) is
a `RemoteEstimatorError` naming the server and what happened; the evaluation records it as
the estimate's failure and goes on. After a transport fault the connection is dropped and
the next call connects again, so a server that comes back is used again.
"""

from __future__ import annotations

import collections
import hashlib
import math
import secrets
import select
import socket
import struct
import time
import weakref
from urllib.parse import urlsplit

import numpy as np

from perception.estimators.base import Estimator, check_query
from perception.exceptions import InvalidInputError, RemoteEstimatorError
from perception.record import ObjectRecord
from perception.remote.protocol import (
    MAX_MESSAGE_BYTES,
    PROTOCOL_VERSION,
    RECV_BUFSIZE,
    PackBuffer,
    ProtocolError,
    recv_message,
    send_message,
    unpack,
)
from perception.types import PoseEstimate, Query, ReferenceView

__all__ = ["RemoteEstimator"]

SCHEMES = ("ws", "wss", "tcp")  # WebSocket (TLS), or the "tcp" transport of protocol.py
_VIEW_FIELDS = ("rgb", "depth", "mask", "K", "T_cam_obj")
_RECORD_FIELDS = ("crops", "K_crops", "T_cam_obj", "masks", "depths")


class RemoteEstimator(Estimator):
    """The estimator served at `url` ("ws://HOST:PORT", e.g. by `boxgrasp serve`).

    timeout_s: seconds an estimate or track may take, transfer included (30);
    register_timeout_s: seconds a registration may take (60); connect_timeout_s: seconds to
    connect and get the server's handshake (5). InvalidInputError for a malformed url or
    timeout; nothing is contacted until the first estimate (or `handshake()`).

    An estimate's timings_ms holds the served estimator's stages and: "server_total" (its
    "total"), "server_handler" (the server's time from the query's arrival to the reply),
    "remote_encode", "remote_send", "remote_wait", "remote_decode" (this side's stages of
    the call), "register" (where the call registered the object first), "total" (ms).
    """

    def __init__(
        self,
        url: str,
        timeout_s: float = 30.0,
        register_timeout_s: float = 60.0,
        connect_timeout_s: float = 5.0,
    ) -> None:
        parts = urlsplit(url) if isinstance(url, str) else None
        try:
            port = parts.port if parts is not None else None
        except ValueError:
            port = None
        if parts is None or parts.scheme not in SCHEMES or not parts.hostname or not port:
            raise InvalidInputError(
                f"a remote estimator needs a url ws://HOST:PORT or tcp://HOST:PORT (as "
                f"`boxgrasp serve` prints), got {url!r}"
            )
        for key, value in (
            ("timeout_s", timeout_s),
            ("register_timeout_s", register_timeout_s),
            ("connect_timeout_s", connect_timeout_s),
        ):
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise InvalidInputError(f"{url} {key} must be seconds > 0, got {value!r}")
        self.name = url
        self.url = url
        self.timeout_s = float(timeout_s)
        self.register_timeout_s = float(register_timeout_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self._reset()

    def _reset(self) -> None:
        self._ws = None
        self._hello: dict | None = None
        self._registered: set[tuple[str, str]] = set()  # (server_id, key)
        self._keys: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        self._next_id = 0
        self._waited_ms = 0.0
        self.last_register_ms = float("nan")  # the server's time in the last registration
        self.last_stages_ms: dict[str, float] = {}  # the last request's stages, client side

    def __getstate__(self) -> dict:  # a connection does not travel to another process
        return {k: v for k, v in vars(self).items() if not k.startswith("_")}

    def __setstate__(self, state: dict) -> None:
        vars(self).update(state)
        self._reset()

    @property
    def feature_key(self) -> str:
        """record.features key of the reference views kept for this server (no "/")."""
        return "remote_" + hashlib.sha1(self.url.encode()).hexdigest()[:12]

    def prepare(self, views: list[ReferenceView], record: ObjectRecord) -> dict[str, np.ndarray]:
        """The reference views as arrays "{i}_rgb", "{i}_depth", "{i}_mask", "{i}_K",
        "{i}_T_cam_obj" (no network: the server gets them with the first estimate)."""
        out: dict[str, np.ndarray] = {}
        for i, v in enumerate(views):
            for f in _VIEW_FIELDS:
                out[f"{i}_{f}"] = np.asarray(getattr(v, f))
        return out

    def handshake(self) -> dict:
        """The server's handshake (name, protocol, capabilities, settings), connecting if
        needed; RemoteEstimatorError when it cannot be had."""
        self._connection()
        assert self._hello is not None
        return dict(self._hello)

    def register(self, record: ObjectRecord) -> float:
        """Send `record`'s registration now (estimate does it on first use): the round trip
        in milliseconds; the server's own share is then `last_register_ms`."""
        self._connection()
        return self._register(self._key(record), record)

    def close(self) -> None:
        """Close the connection (the next call connects again)."""
        ws, self._ws, self._hello = self._ws, None, None
        if ws is not None:
            try:
                ws.close()
            except Exception:  # noqa: BLE001 (closing a broken connection)
                pass

    def estimate(self, query: Query, record: ObjectRecord) -> PoseEstimate:
        """The served estimator's estimate of the query (see the module docstring)."""
        check_query(query, record)
        return self._call("estimate", query, record, None)

    def track(self, query: Query, record: ObjectRecord, T_prev: np.ndarray) -> PoseEstimate:
        """The served estimator's track from T_prev [4, 4] where it tracks; else estimate."""
        check_query(query, record)
        return self._call("track", query, record, np.asarray(T_prev, dtype=np.float64))

    # -- the calls ---------------------------------------------------------------------------

    def _call(
        self, kind: str, query: Query, record: ObjectRecord, T_prev: np.ndarray | None
    ) -> PoseEstimate:
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        self._connection()
        assert self._hello is not None
        if kind == "track" and not self._hello.get("can_track"):
            kind, T_prev = "estimate", None
        message = {"type": kind, "query": _query(query)}
        if T_prev is not None:
            message["T_prev"] = T_prev
        reply = self._ask(message, record, "result", timings)
        timings.update(self.last_stages_ms)
        est = self._estimate(reply.get("result"))
        timings = {**est.timings_ms, **timings}
        timings["server_total"] = float(est.timings_ms.get("total", 0.0))
        ms = reply.get("ms")
        if isinstance(ms, (int, float)):
            timings["server_handler"] = float(ms)  # + decoding the query, building a Query
        timings["total"] = 1e3 * (time.perf_counter() - t0)
        return PoseEstimate(est.T_cam_obj, est.confidence, est.corners_uv, timings, est.failure)

    def _ask(self, message: dict, record: ObjectRecord, expected: str, timings: dict) -> dict:
        """The checked reply (of type `expected`) to `message` about `record`'s object,
        registering it first with a server that does not have it (its time in
        timings["register"]); RemoteEstimatorError for every fault."""
        self._connection()
        assert self._hello is not None
        key = self._key(record)
        message = {**message, "key": key}
        for attempt in range(2):  # a server that lost the object (LRU) gets it again, once
            if (self._hello["server_id"], key) not in self._registered:
                timings["register"] = self._register(key, record)
            reply = self._request(message, self.timeout_s)
            if reply["type"] == "error" and reply.get("code") == "unknown_object":
                self._registered.discard((self._hello["server_id"], key))
                if attempt == 0:
                    continue
            break
        self._check_reply(reply, expected, message["type"])
        return reply

    def _connection(self):  # noqa: ANN202
        if self._ws is not None:
            if self._ws.idle_ok():
                return self._ws
            self.close()  # closed while idle (no request lost): connect again
        try:
            link = _TcpLink(self) if self.url.startswith("tcp://") else _WsLink(self)
        except Exception as exc:  # refused, unreachable, timed out, not a WebSocket server
            raise RemoteEstimatorError(
                f"cannot connect to {self.url} ({type(exc).__name__}: {exc}); is an estimator "
                "served there (`boxgrasp serve NAME --port P`)?"
            ) from exc
        ws = link
        self._ws = ws
        try:
            hello = self._receive(self.connect_timeout_s, "the handshake")
        except RemoteEstimatorError:
            self.close()
            raise
        version = hello.get("protocol")
        if hello.get("type") != "hello" or not isinstance(hello.get("server_id"), str):
            self.close()
            raise RemoteEstimatorError(
                f"{self.url} did not open with the handshake of the boxgrasp remote-estimator "
                f"protocol (got a {hello.get('type')!r} message)"
            )
        if version != PROTOCOL_VERSION:
            self.close()
            raise RemoteEstimatorError(
                f"{self.url} speaks remote-estimator protocol {version!r}, this boxgrasp speaks "
                f"{PROTOCOL_VERSION}; serve it with a matching boxgrasp (or protocol.py)"
            )
        self._hello = hello
        return ws

    def _receive(self, timeout_s: float, what: str) -> dict:
        assert self._ws is not None
        t = time.perf_counter()
        try:
            frame = self._ws.recv(timeout=timeout_s)
            self._waited_ms = 1e3 * (time.perf_counter() - t)
        except TimeoutError as exc:
            self.close()
            raise RemoteEstimatorError(
                f"{self.url} did not answer {what} within {timeout_s:g} s (a timeout: raise "
                f"it with --estimator-arg {self.url}.timeout_s=S)"
            ) from exc
        except _Closed as exc:
            self.close()
            raise RemoteEstimatorError(
                f"{self.url} closed the connection during {what} ({exc}); the server stopped "
                "or crashed"
            ) from exc
        except ProtocolError as exc:  # a tcp length no message has
            self.close()
            raise RemoteEstimatorError(
                f"{self.url} answered {what} with something that is not the protocol: {exc}"
            ) from exc
        try:
            return unpack(frame)
        except ProtocolError as exc:
            self.close()
            raise RemoteEstimatorError(
                f"{self.url} answered {what} with something that is not the protocol: {exc}"
            ) from exc

    def _request(self, message: dict, timeout_s: float) -> dict:
        assert self._ws is not None
        self._next_id += 1
        message = {**message, "id": self._next_id}
        what = f"the {message['type']} request"
        t0 = time.perf_counter()
        try:
            payload = self._ws.packer.pack(message)
            t1 = time.perf_counter()
            self._ws.send(payload)
        except _Closed as exc:
            self.close()
            raise RemoteEstimatorError(
                f"{self.url} closed the connection before {what} ({exc}); the server stopped "
                "or crashed"
            ) from exc
        t2 = time.perf_counter()
        reply = self._receive(timeout_s, what)
        self.last_stages_ms = {
            "remote_encode": 1e3 * (t1 - t0),  # msgpack into the kept buffer
            "remote_send": 1e3 * (t2 - t1),  # framing (ws: masking) and the write
            "remote_wait": self._waited_ms,  # until the whole reply is here
            "remote_decode": 1e3 * (time.perf_counter() - t2) - self._waited_ms,
        }
        if reply.get("id") != self._next_id:
            self.close()
            raise RemoteEstimatorError(
                f"{self.url} answered {what} (id {self._next_id}) with id {reply.get('id')!r}"
            )
        return reply

    def _check_reply(self, reply: dict, expected: str, kind: str) -> None:
        if reply["type"] == "error":
            code, text = reply.get("code"), reply.get("message")
            if code != "estimator_error":
                self.close()
            raise RemoteEstimatorError(f"{self.url} refused the {kind} request ({code}: {text})")
        if reply["type"] != expected:
            self.close()
            raise RemoteEstimatorError(
                f"{self.url} answered a {kind} request with a {reply['type']!r} message, not "
                f"{expected!r}"
            )

    def _register(self, key: str, record: ObjectRecord) -> float:
        """Send the registration of `record` as `key`; the round trip in ms (the server's
        own share in `self.last_register_ms`)."""
        t = time.perf_counter()
        reply = self._request(
            {"type": "register", "key": key, "registration": self._registration(record)},
            self.register_timeout_s,
        )
        self._check_reply(reply, "ok", "register")
        ms = reply.get("ms")
        self.last_register_ms = float(ms) if isinstance(ms, (int, float)) else float("nan")
        assert self._hello is not None
        self._registered.add((self._hello["server_id"], key))
        return 1e3 * (time.perf_counter() - t)

    def _views(self, record: ObjectRecord) -> list[dict]:
        """The reference views kept by `prepare`; without them, the record's crops (views
        too, with the crop intrinsics)."""
        feats = record.features.get(self.feature_key)
        if feats:
            n = len({k.split("_", 1)[0] for k in feats})
            return [{f: feats[f"{i}_{f}"] for f in _VIEW_FIELDS} for i in range(n)]
        return [
            {"rgb": c, "depth": d, "mask": m, "K": K, "T_cam_obj": T}
            for c, d, m, K, T in zip(
                record.crops, record.depths, record.masks, record.K_crops, record.T_cam_obj,
                strict=True,
            )
        ]  # fmt: skip

    def _registration(self, record: ObjectRecord) -> dict:
        reg = {
            "name": record.name,
            # The symmetries the registration inferred (`perception.symmetry.Symmetry`).
            "symmetry_turns": np.asarray(record.symmetry.turns, dtype=np.float64),
            "symmetry_looks_same": np.asarray(record.symmetry.looks_same, dtype=bool),
            "box_min": np.asarray(record.box.min, dtype=np.float64),
            "box_max": np.asarray(record.box.max, dtype=np.float64),
            "views": self._views(record),
            "record": {f: getattr(record, f) for f in _RECORD_FIELDS},
        }
        model = record.features.get("rgbd")
        if model is not None and "points" in model:
            reg["model_points"] = np.asarray(model["points"], dtype=np.float32)
        return reg

    def _key(self, record: ObjectRecord) -> str:
        """A digest of what the registration sends (cached per record object)."""
        key = self._keys.get(record)
        if key is None:
            h = hashlib.sha1()
            h.update(record.name.encode())
            h.update(np.asarray(record.box.min, np.float64).tobytes())
            h.update(np.asarray(record.box.max, np.float64).tobytes())
            for view in self._views(record):
                for f in _VIEW_FIELDS:
                    a = np.ascontiguousarray(view[f])
                    h.update(f"{f}{a.dtype.str}{a.shape}".encode())
                    h.update(a.tobytes())
            for f in _RECORD_FIELDS:
                h.update(np.ascontiguousarray(getattr(record, f)).tobytes())
            key = h.hexdigest()
            self._keys[record] = key
        return key

    def _estimate(self, result: object) -> PoseEstimate:
        """The PoseEstimate of a result map; RemoteEstimatorError for a malformed one."""

        def bad(why: str) -> RemoteEstimatorError:
            self.close()
            return RemoteEstimatorError(f"{self.url} answered a malformed result: {why}")

        if not isinstance(result, dict):
            raise bad(f"a {type(result).__name__}, not a map")
        failure = result.get("failure")
        T = result.get("T_cam_obj")
        conf = result.get("confidence", 0.0)
        corners = result.get("corners_uv")
        timings = result.get("timings_ms", {})
        if failure is not None and not isinstance(failure, str):
            raise bad(f"failure must be None or a string, got {type(failure).__name__}")
        if failure is None and not (
            isinstance(T, np.ndarray) and T.shape == (4, 4) and T.dtype.kind == "f"
            and np.isfinite(T).all()
        ):  # fmt: skip
            raise bad("a success needs T_cam_obj, a finite [4, 4] float array")
        if isinstance(conf, bool) or not isinstance(conf, (int, float)) or not 0 <= conf <= 1:
            raise bad(f"confidence must be a number in [0, 1], got {conf!r}")
        if corners is not None and not (
            isinstance(corners, np.ndarray) and corners.shape == (8, 2)
        ):
            raise bad("corners_uv must be None or an [8, 2] array")
        if not isinstance(timings, dict) or not all(
            isinstance(k, str) and isinstance(v, (int, float)) for k, v in timings.items()
        ):
            raise bad("timings_ms must map stage names to milliseconds")
        if failure is not None:
            return PoseEstimate.failed(failure, {k: float(v) for k, v in timings.items()})
        return PoseEstimate(
            T.astype(np.float64), float(conf),
            None if corners is None else corners.astype(np.float64),
            {k: float(v) for k, v in timings.items()},
        )  # fmt: skip


class _Closed(Exception):
    """The connection is gone (the peer closed or reset it)."""


class _Link:
    """What both transports share: a socket closed with the link (an estimator dropped
    without `close()` leaves no socket behind)."""

    sock: socket.socket

    def __del__(self) -> None:
        sock = getattr(self, "sock", None)
        if sock is not None:
            sock.close()


class _WsLink(_Link):
    """A WebSocket connection driven in the caller's thread: websockets' Sans-I/O client
    protocol for the handshake and what the server sends, and the client's own framing of
    what it sends (one masked binary frame per message, built in a buffer kept from message
    to message and written in one `sendall`).

    No thread reads in the background (websockets' sync client has one, and a wake-up of it
    per reply), so pings and a close that arrive between two calls are read by `idle_ok`
    before the next request.
    """

    _HEAD = 16  # room before the payload for the frame's header (<= 14 bytes): body aligned

    def __init__(self, owner: RemoteEstimator) -> None:
        from websockets.client import ClientProtocol
        from websockets.protocol import State
        from websockets.uri import parse_uri

        uri = parse_uri(owner.url)
        deadline = time.monotonic() + owner.connect_timeout_s
        sock = socket.create_connection((uri.host, uri.port), timeout=owner.connect_timeout_s)
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if uri.secure:
                import ssl

                sock = ssl.create_default_context().wrap_socket(sock, server_hostname=uri.host)
            self.sock = sock
            self.protocol = ClientProtocol(uri, max_size=MAX_MESSAGE_BYTES)
            self.protocol.send_request(self.protocol.connect())
            self._flush()
            self._messages: collections.deque = collections.deque()
            self._parts: list = []
            self._closed: str | None = None
            while self.protocol.state is State.CONNECTING and self.protocol.handshake_exc is None:
                if self._closed is not None:
                    raise _Closed(f"{self._closed} during the WebSocket handshake")
                self._read(deadline)
            if self.protocol.handshake_exc is not None:
                raise self.protocol.handshake_exc
        except BaseException:
            sock.close()
            raise
        self.packer = PackBuffer()
        self._frame = bytearray(self._HEAD + 2**16)

    def send(self, pieces: list) -> None:
        """One binary message (its bytes in pieces, `PackBuffer.pack`) as one frame, masked
        as a client must (RFC 6455 5.3) straight from the pieces into the kept buffer."""
        if self._closed is not None:
            raise _Closed(self._closed)
        views = [memoryview(piece).cast("B") for piece in pieces]
        n = sum(len(v) for v in views)
        if n < 126:
            head = struct.pack("!BB", 0x82, 0x80 | n)
        elif n < 2**16:
            head = struct.pack("!BBH", 0x82, 0x80 | 126, n)
        else:
            head = struct.pack("!BBQ", 0x82, 0x80 | 127, n)
        key = secrets.token_bytes(4)
        if len(self._frame) < self._HEAD + n:
            self._frame = bytearray(self._HEAD + n + n // 4)  # grown, then kept
        start = self._HEAD - len(head) - 4
        self._frame[start : self._HEAD] = head + key
        body = np.frombuffer(self._frame, np.uint8, n, self._HEAD)
        at = 0
        for view in views:
            _mask(view, key, at, body[at : at + len(view)])
            at += len(view)
        try:
            self.sock.sendall(memoryview(self._frame)[start : self._HEAD + n])
        except OSError as exc:
            raise _Closed(str(exc)) from exc

    def recv(self, timeout: float) -> object:
        """The next whole message (bytes; str for a text frame): TimeoutError after
        `timeout` seconds, _Closed when the connection is gone."""
        deadline = time.monotonic() + timeout
        while not self._messages:
            if self._closed is not None:
                raise _Closed(self._closed)
            self._read(deadline)
        return self._messages.popleft()

    def idle_ok(self) -> bool:
        """Read what arrived since the last call (pings are answered); False when the server
        closed the connection or sent what no request asked for."""
        try:
            while self._closed is None and (
                select.select([self.sock], [], [], 0)[0]
                or (hasattr(self.sock, "pending") and self.sock.pending())
            ):
                self._read(time.monotonic() + 1.0)
        except (OSError, _Closed):
            return False
        return self._closed is None and not self._messages

    def close(self) -> None:
        try:
            if self._closed is None:
                self.protocol.send_close()
                self._flush()
        except Exception:  # noqa: BLE001 (closing a broken connection)
            pass
        self.sock.close()

    def _read(self, deadline: float) -> None:
        from websockets.frames import Opcode

        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("timed out")
        self.sock.settimeout(left)
        try:
            data = self.sock.recv(RECV_BUFSIZE)
        except TimeoutError:
            raise
        except OSError as exc:  # reset
            self._closed = f"{type(exc).__name__}: {exc}"
            raise _Closed(self._closed) from exc
        if data:
            self.protocol.receive_data(data)
        else:
            self.protocol.receive_eof()
        try:
            self._flush()  # pongs, the answer to a close
        except OSError:
            pass
        for event in self.protocol.events_received():
            opcode = getattr(event, "opcode", None)
            if opcode in (Opcode.TEXT, Opcode.BINARY, Opcode.CONT):
                self._parts.append(event)
                if event.fin:
                    parts, self._parts = self._parts, []
                    body = b"".join(f.data for f in parts) if len(parts) > 1 else parts[0].data
                    text = parts[0].opcode is Opcode.TEXT
                    self._messages.append(bytes(body).decode() if text else body)
            elif opcode is Opcode.CLOSE:
                self._closed = f"closed by the server ({self.protocol.close_code})"
        if self.protocol.parser_exc is not None:  # not WebSocket
            self._closed = f"{type(self.protocol.parser_exc).__name__}: {self.protocol.parser_exc}"
        if not data and self._closed is None:
            self._closed = "the peer closed the connection"

    def _flush(self) -> None:
        for data in self.protocol.data_to_send():
            if data:
                self.sock.sendall(data)
            else:  # the end of the stream after a close
                try:
                    self.sock.shutdown(socket.SHUT_WR)
                except OSError:
                    pass


def _mask(piece: memoryview, key: bytes, at: int, out: np.ndarray) -> None:
    """out[i] = piece[i] ^ key[(at + i) % 4] (RFC 6455 5.3: `at` is the piece's offset in
    the frame's payload), four bytes at a time."""
    src = np.frombuffer(piece, np.uint8)
    turn = at % 4
    key = key[turn:] + key[:turn]
    n4 = len(src) // 4 * 4
    np.bitwise_xor(
        src[:n4].view(np.uint32), np.frombuffer(key, np.uint32)[0], out=out[:n4].view(np.uint32)
    )
    tail = len(src) - n4
    if tail:
        out[n4:] = src[n4:] ^ np.frombuffer(key, np.uint8)[:tail]


class _TcpLink(_Link):
    """A "tcp" transport connection: length-prefixed msgpack messages on a TCP socket."""

    def __init__(self, owner: RemoteEstimator) -> None:
        parts = urlsplit(owner.url)
        self.sock = socket.create_connection(
            (parts.hostname, parts.port), timeout=owner.connect_timeout_s
        )
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.packer = PackBuffer()

    def send(self, pieces: list) -> None:
        try:
            send_message(self.sock, pieces)
        except OSError as exc:
            raise _Closed(str(exc)) from exc

    def recv(self, timeout: float) -> object:
        self.sock.settimeout(timeout)
        try:
            return recv_message(self.sock)
        except TimeoutError:
            raise
        except OSError as exc:  # ConnectionError: closed or reset
            raise _Closed(str(exc)) from exc

    def idle_ok(self) -> bool:
        """False when the server closed the connection (or sent what nothing asked for)
        since the last call."""
        try:
            return not select.select([self.sock], [], [], 0)[0]
        except (OSError, ValueError):
            return False

    def close(self) -> None:
        self.sock.close()


def _query(query: Query) -> dict:
    """The wire form of a query: no truth travels (the oracle is not served)."""
    det = query.detection
    return {
        "rgb": query.rgb,
        "K": np.asarray(query.K, dtype=np.float64),
        "depth": query.depth,
        "box_xyxy": det.box_xyxy,
        "mask": det.mask,
        "score": float(det.score),
    }
