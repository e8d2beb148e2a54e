"""A TCP relay between the service and ArduPlane's SERIAL1 that can cut the link.

The service connects to :attr:`TcpRelay.port`; the relay connects on to ArduPlane and
copies bytes both ways. While :meth:`TcpRelay.cut` is on, whatever arrives in either
direction is dropped, as a radio out of range loses it (TCP itself stays up, as a
telemetry radio's serial port does; packets torn at the edges are resynchronised by the
MAVLink codecs at both ends).
"""

from __future__ import annotations

import contextlib
import socket
import threading


class TcpRelay:
    def __init__(self, upstream_port: int) -> None:
        self.upstream_port = upstream_port
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = int(self._server.getsockname()[1])
        self._cut = threading.Event()
        self._stop = threading.Event()
        self._socks: list[socket.socket] = []
        self.dropped_bytes = 0
        self._accept = threading.Thread(target=self._serve, name="relay-accept", daemon=True)

    def __enter__(self) -> TcpRelay:
        self._accept.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        # close() alone does not wake a thread blocked in accept() on Linux; shutdown() does.
        with contextlib.suppress(OSError):
            self._server.shutdown(socket.SHUT_RDWR)
        self._server.close()
        self._accept.join(timeout=5.0)
        for s in self._socks:
            with contextlib.suppress(OSError):
                s.close()

    def cut(self, on: bool) -> None:
        if on:
            self._cut.set()
        else:
            self._cut.clear()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                down, _ = self._server.accept()
            except OSError:
                return
            up = socket.create_connection(("127.0.0.1", self.upstream_port))
            self._socks += [down, up]
            for a, b in ((down, up), (up, down)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                data = src.recv(65536)
            except OSError:
                return
            if not data:
                with contextlib.suppress(OSError):
                    dst.shutdown(socket.SHUT_WR)
                return
            if self._cut.is_set():
                self.dropped_bytes += len(data)
                continue
            try:
                dst.sendall(data)
            except OSError:
                return
