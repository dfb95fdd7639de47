"""The boxgrasp remote-estimator protocol: messages, numpy arrays on the wire, and `serve`.

This file imports nothing of boxgrasp: numpy, msgpack and websockets (>= 12, the sync API)
alone, on Python 3.8 or later, so that it can be copied into the environment of another
estimator (FoundationPose's, MegaPose's) and serve it there. docs/remote_estimator.md is the
specification; the summary:

- Transport: one WebSocket connection per client, binary frames, each one msgpack map.
  No compression (the payload is images: deflate costs more than it saves on loopback).
  Or "tcp": the same messages on a TCP connection, each an 8-byte big-endian length and
  its msgpack bytes (`send_message`, `recv_message`; no websockets needed). The server
  gives each connection a thread that reads, answers and writes (WebSocket: websockets'
  Sans-I/O handshake, then `_WsFrames`), sends no keepalive pings, and keeps freed memory
  mapped (`keep_freed_memory`): a 2.4 MB query costs its copies, not page faults.
- Arrays travel as maps {"__nd__": True, "dtype": "<f4", "shape": [480, 640], "data": bytes}
  (C order, the dtype a numpy `dtype.str` of a plain numeric or bool type); never pickle.
- On connect the server sends its handshake: {"type": "hello", "protocol": PROTOCOL_VERSION,
  "name", "server_id", "needs_depth", "can_track", "settings"}. A client that speaks another
  version closes the connection.
- Requests carry an "id" (an int the reply echoes) and a "type":
  "register" {"key", "registration"} -> {"type": "ok", "id", "ms"};
  "estimate" {"key", "query"} and "track" {"key", "query", "T_prev"} ->
  {"type": "result", "id", "ms", "result": {"T_cam_obj", "confidence", "corners_uv",
  "timings_ms", "failure"}}; "ms": the server's milliseconds from the frame's arrival to
  the reply (decoding and the estimator; not the reply's encoding);
  "detect" {"key", "query" (rgb, K, depth), "prior": [4, 4] or nil} -> {"type": "detections",
  "id", "ms", "detections": [{"box_xyxy", "mask", "score"}, ...]} (a served detector);
  any request can be answered {"type": "error", "id", "code", "message"}, code one of
  ERROR_CODES ("unknown_object": register `key` first).
- A bad message is answered with an error and never ends the server.

`serve(estimator, host, port)` serves any object with the methods of `ServedEstimator`.
"""

from __future__ import annotations

import socket
import struct
import sys
import threading
import time
import traceback
import uuid

import msgpack
import numpy as np

__all__ = [
    "PROTOCOL_VERSION",
    "ERROR_CODES",
    "ProtocolError",
    "ServedEstimator",
    "pack",
    "unpack",
    "encode",
    "decode",
    "serve",
    "make_server",
    "send_message",
    "send_pieces",
    "recv_message",
    "PackBuffer",
    "keep_freed_memory",
    "TRANSPORTS",
    "MAX_MESSAGE_BYTES",
]

PROTOCOL_VERSION = 1
ERROR_CODES = ("bad_request", "unknown_object", "estimator_error", "unsupported")
# The largest message either side accepts: a 1920 x 1440 RGB-D query is 22 MB.
MAX_MESSAGE_BYTES = 256 * 2**20
# Bytes read from the socket at a time: websockets' 64 KiB reassembles a 2 MB query from 36
# reads, costing more than the data's copy.
RECV_BUFSIZE = 2**20
# dtypes allowed on the wire (kind letters of numpy: bool, signed, unsigned, float).
_KINDS = "biuf"
_ND = "__nd__"


class ProtocolError(Exception):
    """A message that is not the protocol: not msgpack, not a map, a malformed array, a
    missing or mistyped field, another protocol version."""


def encode(obj: object) -> object:
    """`obj` with every numpy array (and numpy scalar) replaced by its wire form, recursively
    through dicts, lists and tuples."""
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _KINDS:
            raise ProtocolError(f"arrays of dtype {obj.dtype} cannot travel (numbers or bool only)")
        a = np.ascontiguousarray(obj)
        # The array's own memory: msgpack copies it once into the message, no bytes between.
        return {_ND: True, "dtype": a.dtype.str, "shape": list(a.shape), "data": _bytes_of(a)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: encode(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [encode(v) for v in obj]
    return obj


def _bytes_of(a: np.ndarray) -> memoryview:
    """The bytes of the C-contiguous array `a`, without a copy."""
    return memoryview(a.reshape(-1).view(np.uint8))


def decode(obj: object) -> object:
    """Inverse of `encode`: wire arrays back to numpy arrays (writable copies); ProtocolError
    for a malformed one (unknown dtype, shape and byte count that disagree)."""
    if isinstance(obj, dict):
        if obj.get(_ND) is True:
            return _array(obj)
        return {k: decode(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [decode(v) for v in obj]
    return obj


def _array(d: dict) -> np.ndarray:
    try:
        dtype = np.dtype(d["dtype"])
        shape = tuple(int(n) for n in d["shape"])
        data = d["data"]
    except (KeyError, TypeError, ValueError) as exc:
        raise ProtocolError(f"malformed array ({exc!r}): needs dtype, shape and data") from exc
    if (
        dtype.kind not in _KINDS
        or not isinstance(data, (bytes, bytearray, memoryview))
        or any(n < 0 for n in shape)
    ):
        raise ProtocolError(f"malformed array: dtype {dtype}, shape {shape}")
    n = 1
    for s in shape:
        n *= s
    if isinstance(data, memoryview):
        data = data.cast("B")
    if n * dtype.itemsize != len(data):
        raise ProtocolError(
            f"malformed array: shape {shape} of {dtype} needs {n * dtype.itemsize} bytes, got "
            f"{len(data)}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def pack(message: dict) -> bytes:
    """One message (a dict, arrays inside) as the bytes of one binary frame."""
    return msgpack.packb(encode(message), use_bin_type=True)


def unpack(frame: object) -> dict:
    """The message of one frame; ProtocolError unless it is msgpack bytes holding a map with
    a string "type"."""
    if not isinstance(frame, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"expected a binary frame, got {type(frame).__name__}")
    try:
        message = msgpack.unpackb(frame, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several types for bad input
        raise ProtocolError(f"not msgpack ({type(exc).__name__}: {exc})") from exc
    if not isinstance(message, dict) or not isinstance(message.get("type"), str):
        raise ProtocolError(f"expected a map with a 'type', got {type(message).__name__}")
    return decode(message)


class ServedEstimator:
    """What `serve` needs of an estimator (subclass it, or give any object with these).

    name: shown in the handshake. needs_depth, can_track: capabilities. settings: a dict of
    JSON-able values (what it was built with).

    register(key, registration): keep what estimation needs of the object called `key`.
    registration holds "views": a list of {"rgb" [H, W, 3] uint8, "depth" [H, W] float32
    metres (0: none), "mask" [H, W] bool, "K" [3, 3], "T_cam_obj" [4, 4]} (the reference
    views and their known poses, OpenCV camera frame), "box_min", "box_max" [3] (object
    frame, metres), "symmetry_turns" [S, 4, 4] float64 and "symmetry_looks_same" [S] bool
    (the symmetries the registration inferred, `perception.symmetry.Symmetry`), "name", and
    "model_points" [M, 3] float32 (object frame) where the client has a fused model;
    docs/remote_estimator.md lists the rest.

    estimate(key, query) -> result; track(key, query, T_prev) -> result. query holds "rgb"
    [H, W, 3] uint8, "K" [3, 3], "depth" [H, W] float32 or None, "box_xyxy" [4] (pixels),
    "mask" [H, W] bool or None, "score". result: {"T_cam_obj": [4, 4] or None, "confidence":
    float in [0, 1], "corners_uv": [8, 2] or None, "timings_ms": {stage: ms},
    "failure": None or a reason}. A KeyError for an unknown key is answered "unknown_object".
    """

    name = "estimator"
    needs_depth = False
    can_track = False
    settings: dict = {}

    def register(self, key: str, registration: dict) -> None:
        raise NotImplementedError

    def estimate(self, key: str, query: dict) -> dict:
        raise NotImplementedError

    def track(self, key: str, query: dict, T_prev: np.ndarray) -> dict:
        return self.estimate(key, query)


class PackBuffer:
    """Packs messages without a buffer of their size: the msgpack bytes of a message as a
    list of pieces, the small ones packed into one msgpack buffer kept from message to
    message, each large array (>= 64 KiB) a view of the array's own memory after its bin
    header. Joined, the pieces are `pack(message)`'s bytes; a sender writes them with one
    `sendmsg` or masks them into its frame, and the 2.4 MB of a query are not copied first.

    A fresh buffer per message would cost more than the copy into it: glibc hands a freed
    multi-megabyte block back to the kernel, and the next one faults its pages in again (a
    2.4 MB query: ~1200 page faults, 3 to 9 ms on the development machine against 0.15 ms for
    the copy: benchmarks/bench_copy_faults.py). Not thread-safe: one per connection.
    """

    LARGE = 2**16  # msgpack writes a bin of this size or more with a 5-byte header ("bin 32")

    def __init__(self) -> None:
        self._packer = msgpack.Packer(use_bin_type=True, autoreset=False)

    def pack(self, message: dict) -> list:
        """The pieces (bytes and memoryviews) of `message`'s bytes, valid until the arrays
        in it change."""
        self._parts: list = []
        self._packer.reset()
        self._walk(encode(message))
        self._flush()
        return self._parts

    def _walk(self, obj: object) -> None:
        pk = self._packer
        if isinstance(obj, dict):
            pk.pack_map_header(len(obj))
            for key, value in obj.items():
                pk.pack(key)
                self._walk(value)
        elif isinstance(obj, list):
            pk.pack_array_header(len(obj))
            for value in obj:
                self._walk(value)
        elif isinstance(obj, memoryview) and obj.nbytes >= self.LARGE:
            self._flush()
            self._parts.append(b"\xc6" + struct.pack("!I", obj.nbytes))
            self._parts.append(obj.cast("B") if obj.format != "B" else obj)
        else:
            pk.pack(obj)

    def _flush(self) -> None:
        if len(self._packer.getbuffer()):
            self._parts.append(self._packer.bytes())
            self._packer.reset()


def keep_freed_memory() -> bool:
    """Ask glibc's allocator to keep freed blocks of up to 32 MiB in the process (no mmap of
    their own, no trimming below 512 MiB), so that the buffers of the next message reuse
    pages already mapped instead of faulting fresh ones in (see `PackBuffer`). Process-wide;
    True where it took (glibc), False elsewhere (nothing changed)."""
    try:
        import ctypes

        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError, TypeError):  # not glibc (macOS, Windows)
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    return bool(mallopt(M_MMAP_THRESHOLD, 32 * 2**20)) and bool(
        mallopt(M_TRIM_THRESHOLD, 512 * 2**20)
    )


class _Handler:
    """One served estimator: the handshake and the answer to each frame (thread-safe: calls
    into the estimator run one at a time)."""

    def __init__(self, estimator: object, log) -> None:  # noqa: ANN001
        self.estimator = estimator
        self.log = log
        self.lock = threading.Lock()
        self.hello = {
            "type": "hello",
            "protocol": PROTOCOL_VERSION,
            "name": str(getattr(estimator, "name", type(estimator).__name__)),
            "server_id": uuid.uuid4().hex,
            "needs_depth": bool(getattr(estimator, "needs_depth", False)),
            "can_track": bool(getattr(estimator, "can_track", False)),
            "can_detect": callable(getattr(estimator, "detect", None)),
            "settings": dict(getattr(estimator, "settings", {}) or {}),
        }

    def answer(self, frame: object) -> bytes:
        rid = None
        t = time.perf_counter()
        try:
            message = unpack(frame)
            rid = message.get("id")
            reply = self._dispatch(message, rid)
            reply["ms"] = 1e3 * (time.perf_counter() - t)  # decode + estimator (no encode)
            return pack(reply)
        except ProtocolError as exc:
            return pack(_error(rid, "bad_request", str(exc)))
        except Exception as exc:  # the estimator's own failure: reported, the server goes on
            last = traceback.format_exception_only(type(exc), exc)[-1].strip()
            self.log(f"estimator raised: {last}")
            return pack(_error(rid, "estimator_error", last))

    def _dispatch(self, message: dict, rid: object) -> dict:
        kind = message["type"]
        if kind not in ("register", "estimate", "track", "detect"):
            return _error(rid, "unsupported", f"unknown message type {kind!r}")
        if kind == "detect" and not callable(getattr(self.estimator, "detect", None)):
            return _error(rid, "unsupported", f"{self.hello['name']} serves no detector")
        key = message.get("key")
        if not isinstance(key, str):
            raise ProtocolError(f"{kind} needs a string 'key', got {type(key).__name__}")
        with self.lock:
            if kind == "register":
                registration = message.get("registration")
                if not isinstance(registration, dict):
                    raise ProtocolError("register needs a 'registration' map")
                self.estimator.register(key, registration)
                return {"type": "ok", "id": rid}
            query = message.get("query")
            if not isinstance(query, dict):
                raise ProtocolError(f"{kind} needs a 'query' map")
            try:
                if kind == "detect":
                    prior = message.get("prior")
                    if prior is not None and not (
                        isinstance(prior, np.ndarray) and prior.shape == (4, 4)
                    ):
                        raise ProtocolError("detect's 'prior' must be nil or a [4, 4] array")
                    found = self.estimator.detect(key, query, prior)
                    return {"type": "detections", "id": rid, "detections": list(found)}
                if kind == "track":
                    T_prev = message.get("T_prev")
                    if not isinstance(T_prev, np.ndarray) or T_prev.shape != (4, 4):
                        raise ProtocolError("track needs 'T_prev', a [4, 4] array")
                    result = self.estimator.track(key, query, T_prev)
                else:
                    result = self.estimator.estimate(key, query)
            except KeyError as exc:
                if exc.args and exc.args[0] == key:
                    return _error(rid, "unknown_object", f"no object registered as {key!r}")
                raise
            return {"type": "result", "id": rid, "result": result}


def _error(rid: object, code: str, message: str) -> dict:
    return {"type": "error", "id": rid, "code": code, "message": message}


def make_server(  # noqa: ANN201
    estimator: object,
    host: str = "127.0.0.1",
    port: int = 8765,
    log=None,  # noqa: ANN001
    transport: str = "ws",
):
    """A server serving `estimator` (see `ServedEstimator`) on host:port, not started: call
    its `serve_forever()` (and `shutdown()` from another thread). transport: "ws"
    (WebSocket, binary frames) or "tcp" (each message an 8-byte big-endian length, then
    its msgpack bytes: the same messages without WebSocket's framing and masking). port 0
    picks a free port: `server.socket.getsockname()[1]`. OSError when the port is taken.
    Calls `keep_freed_memory()`: the process's freed buffers stay mapped for the next query."""
    if transport not in TRANSPORTS:
        raise ValueError(f"transport must be one of {TRANSPORTS}, got {transport!r}")
    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    handler = _Handler(estimator, log)
    keep_freed_memory()  # each query's buffers reuse the last one's pages (see PackBuffer)
    if transport == "tcp":
        return _tcp_server(handler, host, port)

    return _ws_server(handler, host, port)


TRANSPORTS = ("ws", "tcp")
_HEADER = struct.Struct("!Q")


def send_message(sock: socket.socket, payload: bytes | memoryview | list) -> None:
    """One message on a "tcp" transport socket: its length (8 bytes, big-endian), then it,
    in one write. payload: its bytes, or their pieces (`PackBuffer.pack`), which `sendmsg`
    gathers without joining them."""
    pieces = payload if isinstance(payload, list) else [payload]
    n = sum(memoryview(piece).nbytes for piece in pieces)
    send_pieces(sock, [_HEADER.pack(n), *pieces])


def send_pieces(sock: socket.socket, pieces: list) -> None:
    """The bytes of `pieces` (bytes-like, in order) on the plain socket `sock`, in one write
    where it can: a small head written alone costs a segment and a wake-up of the peer of
    its own. Large pieces are not joined (`sendmsg` gathers them); without `sendmsg`
    (Windows) small pieces are joined and large ones written one by one."""
    views = [memoryview(piece).cast("B") for piece in pieces]
    if not hasattr(sock, "sendmsg"):
        small: list = []
        for view in views:
            if len(view) < 2**16:
                small.append(view)
                continue
            if small:
                sock.sendall(b"".join(small))
                small = []
            sock.sendall(view)
        if small:
            sock.sendall(b"".join(small))
        return
    while views:
        sent = sock.sendmsg(views[:1024])  # IOV_MAX; a socket with a timeout may write part
        while views and sent >= len(views[0]):
            sent -= len(views[0])
            views.pop(0)
        if sent:
            views[0] = views[0][sent:]


def recv_message(sock: socket.socket) -> bytearray:
    """The next message of a "tcp" transport socket; ConnectionError when the peer closed
    it, ProtocolError for a length over MAX_MESSAGE_BYTES (socket timeouts pass as
    socket.timeout)."""
    n = _HEADER.unpack(bytes(_recv_exact(sock, _HEADER.size)))[0]
    if n > MAX_MESSAGE_BYTES:
        raise ProtocolError(
            f"a message of {n} bytes announced, over the limit of {MAX_MESSAGE_BYTES} (this "
            "is not a boxgrasp tcp peer, or it sends what it should not)"
        )
    return _recv_exact(sock, n)


def _recv_exact(sock: socket.socket, n: int) -> bytearray:
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        k = sock.recv_into(view[got:], min(n - got, RECV_BUFSIZE))
        if k == 0:
            raise ConnectionError("the peer closed the connection")
        got += k
    return buf


def _threading_server(host: str, port: int, connection: type):  # noqa: ANN202
    """A socketserver serving each connection with `connection` in a daemon thread of its
    own, bound to (host, port): IPv6 where the host is one ("::1", "::")."""
    import socketserver

    class Server(socketserver.ThreadingTCPServer):
        allow_reuse_address = True
        daemon_threads = True
        address_family = socket.AF_INET6 if ":" in host else socket.AF_INET

    return Server((host, port), connection)


def _tcp_server(handler: _Handler, host: str, port: int):  # noqa: ANN202
    import socketserver

    class Connection(socketserver.BaseRequestHandler):
        def handle(self) -> None:
            sock = self.request
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            try:
                send_message(sock, pack(handler.hello))
                while True:
                    try:
                        frame = recv_message(sock)
                    except ProtocolError as exc:  # a length no message has: answer, hang up
                        send_message(sock, pack(_error(None, "bad_request", str(exc))))
                        return
                    send_message(sock, handler.answer(frame))
            except OSError:  # the client left (closed, reset): nothing to answer
                return

    return _threading_server(host, port, Connection)


def _ws_server(handler: _Handler, host: str, port: int):  # noqa: ANN202
    """WebSocket connections, each in one thread of its own that reads, answers and writes:
    websockets' Sans-I/O server protocol for the opening handshake, then `_WsFrames`.
    (websockets' sync server hands every frame from a reader thread to the handler's, a
    wake-up more per query, and copies a frame three times between socket and message.)
    No keepalive pings: a client reads nothing between two calls, and TCP tells of a peer
    that died."""
    import socketserver

    class Connection(socketserver.BaseRequestHandler):
        def handle(self) -> None:
            sock = self.request
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            try:
                frames = _WsFrames.accept(sock)
                if frames is None:  # refused: not a WebSocket upgrade
                    return
                frames.send(pack(handler.hello))
                while True:
                    message = frames.recv()
                    if message is None:  # closed
                        return
                    frames.send(handler.answer(message))
            except OSError:  # the client left (closed, reset): nothing to answer
                return

    return _threading_server(host, port, Connection)


class _WsFrames:
    """The server side of an open WebSocket connection (RFC 6455 section 5): whole messages
    read into one buffer each and unmasked in place, pings answered, a close answered.
    A peer that breaks the framing gets a close with the reason and the connection ends."""

    _MAX_HEAD = 2**16  # an HTTP upgrade request longer than this is refused

    def __init__(self, sock: socket.socket, leftover: bytes) -> None:
        self.sock = sock
        self.pending = memoryview(leftover)  # bytes read past the handshake
        # A one-frame message is read into this buffer, kept from message to message: what
        # the handler makes of a message (`unpack`) copies out of it.
        self.kept = bytearray(2**16)

    @classmethod
    def accept(cls, sock: socket.socket):  # noqa: ANN206
        """The opened connection, or None after refusing (HTTP 4xx) what is no upgrade."""
        from websockets.protocol import State
        from websockets.server import ServerProtocol

        head = b""
        while b"\r\n\r\n" not in head:
            data = sock.recv(4096)
            if not data or len(head) > cls._MAX_HEAD:
                return None
            head += data
        end = head.index(b"\r\n\r\n") + 4
        ws = ServerProtocol(max_size=MAX_MESSAGE_BYTES)
        ws.receive_data(head[:end])
        requests = ws.events_received()
        if requests:
            ws.send_response(ws.accept(requests[0]))
        for out in ws.data_to_send():
            if out:
                sock.sendall(out)
        if ws.state is not State.OPEN:
            return None
        return cls(sock, head[end:])

    def send(self, payload: bytes) -> None:
        """One binary message, one unmasked frame (a server masks nothing)."""
        self._frame(0x2, payload)

    def recv(self) -> bytes | str | None:
        """The next whole message (bytes; str for a text one), None once closed."""
        parts: list = []
        first = None
        size = 0
        while True:
            b0, b1 = self._read(2)
            fin, opcode, n = b0 & 0x80, b0 & 0x0F, b1 & 0x7F
            if b0 & 0x70 or not b1 & 0x80:
                return self._fail(1002, "reserved bits set or an unmasked frame")
            if n == 126:
                n = struct.unpack("!H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack("!Q", self._read(8))[0]
            if opcode >= 0x8 and (not fin or n > 125):
                return self._fail(1002, "a fragmented or long control frame")
            if opcode < 0x8:
                size += n
                if size > MAX_MESSAGE_BYTES:
                    return self._fail(1009, f"a message over {MAX_MESSAGE_BYTES} bytes")
            key = self._read(4)
            one = fin and opcode in (0x1, 0x2) and first is None
            body = self._read(n, self._kept(n) if one else None)
            _unmask(body, key)
            if opcode == 0x8:  # close: answered with its code, then the end
                self._frame(0x8, bytes(body[:2]))
                return None
            if opcode == 0x9:
                self._frame(0xA, bytes(body))
            elif opcode == 0xA:
                pass
            elif opcode in (0x1, 0x2) and first is None or opcode == 0x0 and first is not None:
                first = opcode if first is None else first
                parts.append(body)
                if fin:
                    message = parts[0] if len(parts) == 1 else b"".join(parts)
                    return bytes(message).decode("utf-8", "replace") if first == 0x1 else message
            else:
                return self._fail(1002, f"unexpected opcode {opcode}")

    def _kept(self, n: int) -> memoryview:
        if len(self.kept) < n:
            self.kept = bytearray(n + n // 4)
        return memoryview(self.kept)[:n]

    def _read(self, n: int, buf: memoryview | None = None) -> bytearray | memoryview:
        """The next n bytes (into `buf` where given)."""
        buf = bytearray(n) if buf is None else buf
        got = min(n, len(self.pending))
        if got:
            buf[:got] = self.pending[:got]
            self.pending = self.pending[got:]
        view = memoryview(buf)
        while got < n:
            k = self.sock.recv_into(view[got:], min(n - got, RECV_BUFSIZE))
            if k == 0:
                raise ConnectionError("the peer closed the connection")
            got += k
        return buf

    def _frame(self, opcode: int, payload: bytes) -> None:
        n = len(payload)
        if n < 126:
            head = struct.pack("!BB", 0x80 | opcode, n)
        elif n < 2**16:
            head = struct.pack("!BBH", 0x80 | opcode, 126, n)
        else:
            head = struct.pack("!BBQ", 0x80 | opcode, 127, n)
        send_pieces(self.sock, [head, payload])

    def _fail(self, code: int, reason: str) -> None:
        self._frame(0x8, struct.pack("!H", code) + reason.encode()[:120])
        return None


def _unmask(body: bytearray | memoryview, key: bytes) -> None:
    """body[i] ^= key[i % 4], in place, four bytes at a time."""
    a = np.frombuffer(body, np.uint8)
    n4 = len(a) // 4 * 4
    if n4:
        words = a[:n4].view(np.uint32)
        np.bitwise_xor(words, np.frombuffer(key, np.uint32)[0], out=words)
    if len(a) > n4:
        a[n4:] ^= np.frombuffer(bytes(key), np.uint8)[: len(a) - n4]


def serve(
    estimator: object,
    host: str = "127.0.0.1",
    port: int = 8765,
    log=None,  # noqa: ANN001
    transport: str = "ws",
) -> None:
    """Serve `estimator` (see `ServedEstimator`) on ws://host:port (transport "ws") or
    tcp://host:port ("tcp") until interrupted. It binds to 127.0.0.1 (this machine only)
    unless `host` says otherwise ("0.0.0.0": every interface), and says where it listens on
    stderr (or through `log`)."""
    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    with make_server(estimator, host, port, log, transport) as server:
        bound = server.socket.getsockname()
        who = "this machine only" if host in ("127.0.0.1", "localhost", "::1") else "the network"
        log(
            f"serving {getattr(estimator, 'name', 'estimator')} on {transport}://{bound[0]}:"
            f"{bound[1]} (protocol {PROTOCOL_VERSION}; bound to {host}: {who})"
        )
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass
