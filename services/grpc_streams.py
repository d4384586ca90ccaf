"""One helper for the client side of a bidirectional gRPC stream.

gRPC's Python API takes the requests as an iterator and gives the replies as a blocking
iterator. `BidiStream` turns both into queues: `send` never blocks, `receive(timeout)` waits at
most `timeout` for the next reply, and a reader thread forwards replies, the server's error and
the end of the stream. The worker's `Supervise` stream uses it; the action server's `InferStream`
is read in the caller's thread instead (`services.action_server.client.ReusedInferStream`).
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator

import grpc

_END = object()


class StreamEnded(Exception):
    """The server closed the stream without an error (no more replies)."""


class BidiStream:
    """`open_call(request_iterator)` is a stub method such as `stub.Supervise`.

    `receive` returns the next reply; raises queue.Empty after `timeout`, grpc.RpcError with the
    server's status, or StreamEnded when the server closed the stream. Not thread-safe: one
    sender and one receiver (the caller) at a time."""

    def __init__(self, open_call: Callable[[Iterator], Iterator], name: str = "stream-reader"):
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._replies: queue.SimpleQueue = queue.SimpleQueue()
        # No deadline on the stream itself: it lives for many messages; each receive has its own.
        self._call = open_call(iter(self._requests.get, _END))
        self._reader = threading.Thread(target=self._read, name=name, daemon=True)
        self._reader.start()
        self.closed = False

    def _read(self) -> None:
        try:
            for reply in self._call:
                self._replies.put(reply)
        except grpc.RpcError as exc:
            self._replies.put(exc)
        self._replies.put(_END)

    def send(self, message) -> None:
        self._requests.put(message)

    def receive(self, timeout: float | None):
        reply = self._replies.get(timeout=timeout)
        if reply is _END:
            self._replies.put(_END)  # every later receive sees the end too
            raise StreamEnded()
        if isinstance(reply, grpc.RpcError):
            raise reply
        return reply

    def close(self, wait_s: float = 1.0) -> None:
        """Half-close (no more requests) and wait up to `wait_s` for the server to finish; then cancel."""
        if self.closed:
            return
        self.closed = True
        self._requests.put(_END)
        self._reader.join(timeout=wait_s)
        if self._reader.is_alive():
            self._call.cancel()
            self._reader.join(timeout=wait_s)

    def cancel(self) -> None:
        self.closed = True
        self._call.cancel()
