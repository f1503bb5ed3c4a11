"""A python-can interface that carries CAN frames between processes over loopback TCP.

Kernel CAN (socketcan, vcan) is not available on the development machines and UDP multicast is
forbidden, so the simulator's F/T sensor and ft_reader meet on a tiny frame hub instead:

    can.Bus(interface="grains_loopback", channel="tcp/127.0.0.1:17600")

Every bus on the same channel connects to the hub at that loopback port. The hub is hosted by the
first opener (hub="auto", the default: if nobody listens yet, this bus binds the port and serves
the hub in a daemon thread of its own process), or explicitly (hub=True: host or fail; hub=False:
only ever connect). A frame sent by one bus reaches every other bus on the channel, never the
sender itself (like a CAN controller without receive-own-messages). If the hosting process goes
away the others reconnect, and one of them becomes the new hub; frames sent meanwhile are lost,
as on a CAN bus that is off (ft_reader counts them as sequence gaps).

Wire record (little endian, 22 bytes): timestamp f64 (sender's time.time()), arbitration id u32,
flags u8 (bit0 extended id, bit1 remote frame, bit2 error frame), dlc u8, data 8 bytes. Classic
CAN only (no CAN FD). Only 127.x.x.x / localhost hosts are accepted.
"""
from __future__ import annotations

import logging
import re
import selectors
import socket
import struct
import threading
import time

import can

log = logging.getLogger("grains.can_loopback")

RECORD = struct.Struct("<dIBB8s")
FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR = 1, 2, 4
_CHANNEL = re.compile(r"^tcp/(127\.\d+\.\d+\.\d+|localhost):(\d+)$")


def parse_channel(channel: str) -> tuple[str, int]:
    """'tcp/127.0.0.1:PORT' -> (host, port); anything not on loopback is refused."""
    match = _CHANNEL.match(str(channel))
    if not match:
        raise ValueError(f"grains_loopback channel must be 'tcp/127.0.0.1:PORT', got {channel!r}")
    return match.group(1), int(match.group(2))


def encode_frame(msg: can.Message) -> bytes:
    if msg.is_fd or msg.dlc > 8:
        raise ValueError("grains_loopback carries classic CAN frames only (dlc <= 8)")
    flags = (FLAG_EXTENDED if msg.is_extended_id else 0) | (FLAG_REMOTE if msg.is_remote_frame else 0) \
        | (FLAG_ERROR if msg.is_error_frame else 0)
    data = bytes(msg.data).ljust(8, b"\0")
    return RECORD.pack(msg.timestamp or time.time(), msg.arbitration_id, flags, msg.dlc, data)


def decode_frame(record: bytes, channel: str) -> can.Message:
    ts, arb, flags, dlc, data = RECORD.unpack(record)
    return can.Message(timestamp=ts, arbitration_id=arb, is_extended_id=bool(flags & FLAG_EXTENDED),
                       is_remote_frame=bool(flags & FLAG_REMOTE), is_error_frame=bool(flags & FLAG_ERROR),
                       dlc=dlc, data=data[:dlc], channel=channel, is_rx=True)


class FrameHub:
    """Accepts loopback connections and relays every record to every other connection."""

    def __init__(self, listener: socket.socket):
        self._listener = listener
        self._sel = selectors.DefaultSelector()
        self._sel.register(listener, selectors.EVENT_READ)
        self._buffers: dict[socket.socket, bytearray] = {}
        self._stop = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._sel.register(self._wake_r, selectors.EVENT_READ)
        self.thread = threading.Thread(target=self._serve, name="can-hub", daemon=True)
        self.thread.start()

    def _drop(self, conn: socket.socket) -> None:
        self._buffers.pop(conn, None)
        try:
            self._sel.unregister(conn)
        except (KeyError, ValueError):
            pass
        conn.close()

    def _serve(self) -> None:
        while not self._stop.is_set():
            for key, _ in self._sel.select(timeout=0.5):
                sock = key.fileobj
                if sock is self._wake_r:
                    continue
                if sock is self._listener:
                    conn, _addr = self._listener.accept()
                    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    self._buffers[conn] = bytearray()
                    self._sel.register(conn, selectors.EVENT_READ)
                    continue
                try:
                    chunk = sock.recv(65536)
                except OSError:
                    chunk = b""
                if not chunk:
                    self._drop(sock)
                    continue
                buf = self._buffers[sock]
                buf += chunk
                whole = len(buf) - len(buf) % RECORD.size
                if not whole:
                    continue
                out, buf[:] = bytes(buf[:whole]), buf[whole:]
                for other in list(self._buffers):
                    if other is not sock:
                        try:
                            other.sendall(out)
                        except OSError:
                            self._drop(other)
        for conn in list(self._buffers):
            self._drop(conn)
        self._sel.close()
        self._listener.close()
        self._wake_r.close()
        self._wake_w.close()

    def close(self) -> None:
        self._stop.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        self.thread.join(timeout=2.0)


class LoopbackBus(can.BusABC):
    """python-can bus on a loopback TCP frame hub (see the module docstring)."""

    def __init__(self, channel: str = "tcp/127.0.0.1:17600", hub: str | bool = "auto",
                 connect_timeout_s: float = 5.0, **kwargs):
        self._host, self._port = parse_channel(channel)
        self.channel_info = f"grains_loopback {channel}"
        self._channel = channel
        self._hub_mode = hub
        self._connect_timeout_s = connect_timeout_s
        self._hub: FrameHub | None = None
        self._sock: socket.socket | None = None
        self._send_lock = threading.Lock()
        self._rx = bytearray()
        self._closed = False
        self._sel = selectors.DefaultSelector()
        self._selected: socket.socket | None = None
        self.reconnects = 0
        self._open()
        super().__init__(channel=channel, **kwargs)

    # --- connection --------------------------------------------------------------------------
    def _try_host(self) -> bool:
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            listener.bind((self._host, self._port))
        except OSError:
            listener.close()
            return False
        listener.listen(16)
        self._hub = FrameHub(listener)
        log.info("hosting CAN frame hub on %s", self._channel)
        return True

    def _open(self) -> None:
        deadline = time.monotonic() + self._connect_timeout_s
        delay = 0.01
        while True:
            if self._hub_mode is True and self._hub is None and not self._try_host():
                raise can.CanInitializationError(f"cannot host a CAN hub on {self._channel}: port in use")
            try:
                sock = socket.create_connection((self._host, self._port), timeout=1.0)
                break
            except OSError as exc:
                # Nobody serves the channel: the first opener hosts the hub (a lost bind race retries).
                if self._hub_mode == "auto" and self._hub is None and self._try_host():
                    continue
                if time.monotonic() >= deadline:
                    raise can.CanInitializationError(f"no CAN hub on {self._channel}: {exc}") from exc
                time.sleep(delay)   # pacing a connect retry against a deadline
                delay = min(2 * delay, 0.2)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(None)
        self._sock = sock
        self._rx.clear()

    def _reconnect(self) -> None:
        """The hub went away: reconnect (or host) with the usual deadline."""
        with self._send_lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None
            if self._hub is not None:      # our own hub died with its thread? start afresh
                self._hub.close()
                self._hub = None
            self._open()
            self.reconnects += 1

    # --- BusABC ------------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send one frame. If the hub went away, reconnect (or host it) and send again: a bus that
        only ever sends (the sim's sensor) would otherwise never notice and stay cut off."""
        self._send_records(encode_frame(msg))

    def send_batch(self, msgs: list[can.Message]) -> None:
        """Send frames back to back in one write (the sim's three frames of one F/T sample): the hub
        and the reader then wake once per sample instead of once per frame."""
        self._send_records(b"".join(encode_frame(m) for m in msgs))

    def _send_records(self, record: bytes) -> None:
        for attempt in (1, 2):
            with self._send_lock:
                sock = self._sock
                if sock is None or self._closed:
                    raise can.CanOperationError("grains_loopback bus is closed")
                try:
                    sock.sendall(record)
                    return
                except OSError as exc:
                    failure = exc
            if attempt == 2 or self._closed:
                break
            log.warning("CAN hub on %s went away (send failed: %s): reconnecting", self._channel, failure)
            try:
                self._reconnect()
            except can.CanInitializationError as exc:
                raise can.CanOperationError(str(exc)) from exc
        raise can.CanOperationError(f"grains_loopback send failed: {failure}") from failure

    def _recv_internal(self, timeout: float | None):
        if len(self._rx) >= RECORD.size:
            return self._pop(), False
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._closed:
            sock = self._sock
            if sock is None:
                return None, False
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not self._readable(sock, remaining):
                return None, False
            try:
                chunk = sock.recv(65536)
            except OSError:
                chunk = b""
            if not chunk:
                if self._closed:
                    return None, False
                log.warning("CAN hub on %s went away: reconnecting", self._channel)
                try:
                    self._reconnect()
                except can.CanInitializationError as exc:
                    raise can.CanOperationError(str(exc)) from exc
                continue
            self._rx += chunk
            if len(self._rx) >= RECORD.size:
                return self._pop(), False
        return None, False

    def _readable(self, sock: socket.socket, timeout: float | None) -> bool:
        if self._selected is not sock:      # (re)connected: watch the new socket
            if self._selected is not None:
                self._sel.unregister(self._selected)
            self._sel.register(sock, selectors.EVENT_READ)
            self._selected = sock
        return bool(self._sel.select(timeout))

    def _pop(self) -> can.Message:
        record = bytes(self._rx[:RECORD.size])
        del self._rx[:RECORD.size]
        return decode_frame(record, self._channel)

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self._send_lock:
            if self._sock is not None:
                try:
                    self._sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                self._sock.close()
                self._sock = None
        if self._hub is not None:
            self._hub.close()
            self._hub = None
        self._sel.close()
        super().shutdown()

    @property
    def hosts_hub(self) -> bool:
        return self._hub is not None

