"""The OpenIGTLink server the headset (and the desktop hologram) connect to.

pyigtl packs the messages, but its ``OpenIGTLinkServer`` serves one client at a time from one shared
queue (a message goes to whichever client pops it) and installs process signal handlers, so the
socket side is written here: a TCP server on the configured bind address that serves any number of
clients at once, each with a *latest-frame slot*.

Publishing never blocks the caller.  A frame is handed to every client; it goes out at once with a
non-blocking send if the client is idle, otherwise it waits in that client's slot, replacing (and
counting as dropped) any older frame still waiting there.  A frame that has started on the wire is
always finished, so a client never sees a torn message.  A slow, stalled or vanished client costs at
most two frames of memory and never delays the others.  A newly connected client receives the latest
frame immediately.  A frame may be published as the function that packs it: it is packed only if
a client needs it (at once while any is connected, else when one connects before the next frame),
so a stream nobody watches (a simulated study's) costs no packing.  Whatever clients send (e.g. 3D
Slicer's STATUS or GET_ queries) is read and ignored.

A client that has not drained its socket for ``stall_timeout_s`` (protocol ``[headset]
client_stall_timeout_s``, default 2 s) -- a frame started on the wire and not finished since, or a
frame that finished with the next one stuck behind it -- is dropped, so connections that never read
cannot hold the client slots.  While every slot is taken, new connections wait in the listen queue
(they are not refused); the moment a slot frees, the oldest waiting one is accepted and gets the
latest frame.  Each client's kernel send buffer is kept small (:data:`SEND_BUFFER_BYTES`), so a
client that stops reading shows up as stalled within a few frames and resumes with fresh frames,
not seconds-old ones.
"""

from __future__ import annotations

import errno
import logging
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from study.errors import DeviceError

__all__ = ["ClientStats", "HeadsetServer", "ServerStats"]

log = logging.getLogger(__name__)

DEFAULT_PORT = 18944
DEFAULT_STALL_TIMEOUT_S = 2.0
#: SO_SNDBUF of each client connection (Linux doubles it): about twenty frames of ~1.5 kB
SEND_BUFFER_BYTES = 16 * 1024


@dataclass
class ClientStats:
    """Counters of one connection."""

    address: str
    frames_sent: int = 0
    frames_dropped: int = 0
    bytes_sent: int = 0
    #: on the server's clock: since when a frame has been waiting to drain (None: drained)
    undrained_since_s: float | None = None


@dataclass
class ServerStats:
    """Counters of the server since it started."""

    frames_published: int = 0
    connections: int = 0
    disconnections: int = 0
    #: of the disconnections, clients dropped for not draining their socket
    evicted_stalled: int = 0
    clients: list[ClientStats] = field(default_factory=list)


class _Client:
    def __init__(self, sock: socket.socket, address: str) -> None:
        self.sock = sock
        self.stats = ClientStats(address)
        self.out: memoryview | None = None  # the frame on the wire (remainder)
        self.next: bytes | None = None  # the newest frame waiting
        self.want_write = False


class HeadsetServer:
    """A many-client OpenIGTLink server with stale-frame dropping.

    Parameters
    ----------
    port : int
        TCP port (0 picks a free one; :attr:`port` tells which after :meth:`start`).  Default 18944.
    bind_address : str
        Interface to listen on; ``127.0.0.1`` (default) keeps the stream on this PC, the lab
        network's address (or ``0.0.0.0``) lets a HoloLens on the Wi-Fi connect.
    max_clients : int
        Clients served at once; further connections wait in the listen queue until a slot frees.
    stall_timeout_s : float
        A client that has not drained its socket for this long is dropped (protocol ``[headset]
        client_stall_timeout_s``).
    clock : callable, optional
        The clock stall times are measured on (seconds); default :func:`time.monotonic`.  Tests
        inject one to drive eviction deterministically.
    """

    def __init__(
        self,
        port: int = DEFAULT_PORT,
        bind_address: str = "127.0.0.1",
        *,
        max_clients: int = 8,
        stall_timeout_s: float = DEFAULT_STALL_TIMEOUT_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not 0 <= int(port) <= 65535:
            raise ValueError(f"port: expected 0..65535, got {port}")
        if max_clients < 1:
            raise ValueError(f"max_clients: expected >= 1, got {max_clients}")
        if not stall_timeout_s > 0:  # also rejects nan
            raise ValueError(f"stall_timeout_s: expected a positive number of seconds, got {stall_timeout_s}")
        self.stall_timeout_s = float(stall_timeout_s)
        self._clock = clock
        self._accepting = True
        self.bind_address = bind_address
        self._requested_port = int(port)
        self.port = int(port)
        self.max_clients = max_clients
        self._lock = threading.Lock()
        self._clients: list[_Client] = []
        self._latest: bytes | Callable[[], bytes] | None = None  # the newest frame, or what packs it
        self._stats = ServerStats()
        self._selector: selectors.BaseSelector | None = None
        self._listener: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = False

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> HeadsetServer:
        """Bind and start serving in a background thread.

        Raises
        ------
        DeviceError
            If the address cannot be bound (port in use, address not on this PC).
        """
        if self._thread is not None:
            return self
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            listener.bind((self.bind_address, self._requested_port))
        except OSError as exc:
            listener.close()
            hint = (
                "another program (an earlier 'study ar-stream', 3D Slicer's OpenIGTLinkIF, PLUS) already "
                "listens there: stop it or pass another --port"
                if exc.errno == errno.EADDRINUSE
                else "check that the bind address is one of this PC's interfaces (protocol [headset] bind_address)"
            )
            raise DeviceError(
                "OpenIGTLink server: cannot listen on "
                f"{self.bind_address}:{self._requested_port} ({exc.strerror}); {hint}"
            ) from None
        listener.listen(16)
        listener.setblocking(False)
        self._listener = listener
        self.port = listener.getsockname()[1]
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._selector = selectors.DefaultSelector()
        self._selector.register(listener, selectors.EVENT_READ, "accept")
        self._accepting = True
        self._selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._stopping = False
        self._thread = threading.Thread(target=self._serve, name=f"igtl-server-{self.port}", daemon=True)
        self._thread.start()
        log.info("OpenIGTLink server listening on %s:%d", self.bind_address, self.port)
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Close every connection and the listening socket; safe to call twice."""
        if self._thread is None:
            return
        self._stopping = True
        self._wake()
        self._thread.join(timeout_s)
        self._thread = None
        with self._lock:
            for c in self._clients:
                self._close_client_locked(c, "server stopped")
            self._clients.clear()
        for s in (self._listener, self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        if self._selector is not None:
            self._selector.close()
        self._listener = self._wake_r = self._wake_w = None
        self._selector = None
        log.info("OpenIGTLink server on port %d stopped", self.port)

    def __enter__(self) -> HeadsetServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- publishing ------------------------------------------------------------------------------
    @property
    def n_clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def stats(self) -> ServerStats:
        """A snapshot of the counters (one :class:`ClientStats` per open connection)."""
        with self._lock:
            return ServerStats(
                frames_published=self._stats.frames_published,
                connections=self._stats.connections,
                disconnections=self._stats.disconnections,
                evicted_stalled=self._stats.evicted_stalled,
                clients=[ClientStats(**vars(c.stats)) for c in self._clients],
            )

    def publish(self, frame: bytes | Callable[[], bytes]) -> int:
        """Hand one frame (the packed messages of one tracker frame) to every client; never blocks.

        Clients that have not drained their socket for ``stall_timeout_s`` are dropped first.

        Parameters
        ----------
        frame : bytes or callable
            The packed messages, or a function without arguments that returns them: it is called
            (once) only if a client needs the frame, now or when one connects before the next frame.

        Returns
        -------
        int
            The number of connected clients the frame was handed to.
        """
        if not callable(frame) and not frame:
            raise ValueError("publish: expected the packed bytes of at least one message, got nothing")
        if callable(frame) and self.n_clients:  # packed outside the lock while someone watches
            frame = self._packed(frame)
        need_wake = False
        with self._lock:
            need_wake = self._evict_stalled_locked() > 0
            if callable(frame) and self._clients:  # a client connected meanwhile
                frame = self._packed(frame)
            self._latest = frame
            self._stats.frames_published += 1
            n = len(self._clients)
            for c in list(self._clients):
                if c.out is None:
                    c.out = memoryview(frame)
                    self._send_locked(c)
                else:
                    if c.next is not None:
                        c.stats.frames_dropped += 1
                    c.next = frame
                if c.out is not None and not c.want_write:
                    need_wake = True
        if need_wake:
            self._wake()
        return n

    # -- internals -------------------------------------------------------------------------------
    @staticmethod
    def _packed(pack: Callable[[], bytes]) -> bytes:
        frame = pack()
        if not frame:
            raise ValueError("publish: the frame packed to nothing; expected the bytes of at least one message")
        return frame

    def _wake(self) -> None:
        try:
            if self._wake_w is not None:
                self._wake_w.send(b"\0")
        except (BlockingIOError, OSError):
            pass  # a wake-up is already pending

    def _send_locked(self, c: _Client) -> None:
        """Send as much of the client's pending frame(s) as the socket takes now.

        Keeps ``undrained_since_s``: None once everything went out; otherwise the time of the last
        finished frame (or of the first attempt, if none finished since the socket last drained).
        """
        finished = False
        while c.out is not None:
            try:
                n = c.sock.send(c.out)
            except BlockingIOError:
                break
            except OSError as exc:
                self._close_client_locked(c, f"send failed ({exc.strerror or exc})")
                return
            c.stats.bytes_sent += n
            if n < len(c.out):
                c.out = c.out[n:]
                break
            c.stats.frames_sent += 1
            finished = True
            if c.next is not None:
                c.out, c.next = memoryview(c.next), None
            else:
                c.out = None
        if c.out is None:
            c.stats.undrained_since_s = None
        elif finished or c.stats.undrained_since_s is None:
            c.stats.undrained_since_s = self._clock()

    def _evict_stalled_locked(self) -> int:
        """Drop every client that has not drained its socket for ``stall_timeout_s``; how many."""
        now = self._clock()
        stalled = [
            c
            for c in self._clients
            if c.stats.undrained_since_s is not None and now - c.stats.undrained_since_s >= self.stall_timeout_s
        ]
        for c in stalled:
            waited = now - c.stats.undrained_since_s  # type: ignore[operator]
            self._close_client_locked(c, f"stalled: its socket has not drained for {waited:.1f} s, dropped")
            self._stats.evicted_stalled += 1
        return len(stalled)

    def _close_client_locked(self, c: _Client, reason: str) -> None:
        if c in self._clients:
            self._clients.remove(c)
            self._stats.disconnections += 1
        if self._selector is not None:
            try:
                self._selector.unregister(c.sock)
            except (KeyError, ValueError):
                pass
        try:
            c.sock.close()
        except OSError:
            pass
        c.out = c.next = None
        log.info("OpenIGTLink client %s disconnected: %s", c.stats.address, reason)

    def _accept(self) -> None:
        assert self._listener is not None and self._selector is not None
        with self._lock:
            if len(self._clients) >= self.max_clients:
                return
        while True:
            try:
                sock, addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                log.warning("OpenIGTLink server: accept failed: %s", exc)
                return
            address = f"{addr[0]}:{addr[1]}"
            with self._lock:
                sock.setblocking(False)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
                c = _Client(sock, address)
                self._clients.append(c)
                self._stats.connections += 1
                self._selector.register(sock, selectors.EVENT_READ, c)
                if callable(self._latest):
                    self._latest = self._packed(self._latest)
                if self._latest is not None:
                    c.out = memoryview(self._latest)
                    self._send_locked(c)
                full = len(self._clients) >= self.max_clients
            log.info("OpenIGTLink client %s connected", address)
            if full:
                return  # the others wait in the listen queue until a slot frees

    def _serve(self) -> None:
        sel = self._selector
        assert sel is not None and self._listener is not None
        tick_s = min(0.25, self.stall_timeout_s / 4)
        while not self._stopping:
            with self._lock:
                self._evict_stalled_locked()
                accepting = len(self._clients) < self.max_clients
                if accepting != self._accepting:  # a full server leaves new connections in the listen queue
                    if accepting:
                        sel.register(self._listener, selectors.EVENT_READ, "accept")
                    else:
                        sel.unregister(self._listener)
                        log.warning(
                            "OpenIGTLink server: %d clients, further connections wait for a free slot",
                            self.max_clients,
                        )
                    self._accepting = accepting
                for c in self._clients:
                    want = c.out is not None
                    if want != c.want_write:
                        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if want else 0)
                        sel.modify(c.sock, events, c)
                        c.want_write = want
            try:
                ready = sel.select(timeout=tick_s)
            except OSError:
                if self._stopping:
                    return
                raise
            for key, events in ready:
                if key.data == "accept":
                    self._accept()
                elif key.data == "wake":
                    try:
                        while self._wake_r is not None and self._wake_r.recv(4096):
                            pass
                    except (BlockingIOError, OSError):
                        pass
                else:
                    c = key.data
                    if events & selectors.EVENT_READ:
                        self._read(c)
                    if events & selectors.EVENT_WRITE:
                        with self._lock:
                            if c in self._clients:
                                self._send_locked(c)

    def _read(self, c: _Client) -> None:
        try:
            data = c.sock.recv(65536)
        except BlockingIOError:
            return
        except OSError as exc:
            with self._lock:
                self._close_client_locked(c, f"receive failed ({exc.strerror or exc})")
            return
        if not data:
            with self._lock:
                self._close_client_locked(c, "closed by the client")
