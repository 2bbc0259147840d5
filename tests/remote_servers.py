"""Servers the remote-data tests start on 127.0.0.1: an S3 API (moto), a plain HTTP folder, and a
TCP proxy in front of either that can cut a response off mid-body.

moto's server mode is a real S3 REST endpoint (signatures, ranged GETs, listings) that runs in this
process without docker, credentials or network, which MinIO or LocalStack would need.
"""

from __future__ import annotations

import contextlib
import functools
import http.server
import os
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def s3_server() -> Iterator[str]:
    """An S3 endpoint URL (moto); the caller sets AWS_ENDPOINT_URL to it."""
    import logging

    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one line per request otherwise
    port = free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.stop()


def upload(folder: Path, bucket: str, prefix: str = "") -> None:
    """Every file under `folder` to s3://bucket/prefix/..., with boto3 against AWS_ENDPOINT_URL."""
    import boto3

    s3 = boto3.client("s3", endpoint_url=os.environ["AWS_ENDPOINT_URL"])
    with contextlib.suppress(s3.exceptions.BucketAlreadyOwnedByYou, s3.exceptions.BucketAlreadyExists):
        s3.create_bucket(Bucket=bucket)
    for path in sorted(folder.rglob("*")):
        if path.is_file():
            key = "/".join(filter(None, [prefix, path.relative_to(folder).as_posix()]))
            s3.upload_file(str(path), bucket, key)


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


@contextlib.contextmanager
def http_folder(folder: Path) -> Iterator[str]:
    """`python -m http.server`'s handler serving `folder` (Range requests are not supported by it:
    fsspec falls back to whole-file reads); yields its base URL."""
    handler = functools.partial(_QuietHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


class DroppingProxy:
    """A TCP proxy to `upstream` (host, port). While `drops` > 0, each response longer than
    `after` bytes is cut there (the connection closed mid-body) and `drops` goes down by one.
    `delay_s`: each chunk the client sends waits that long before it goes on (a GET, HEAD or LIST
    is one chunk), as if the store answered every request `delay_s` later; connections wait
    independently, so concurrent requests overlap as they would on a network."""

    def __init__(self, upstream: tuple[str, int], after: int = 2048, delay_s: float = 0.0):
        self.upstream, self.after, self.drops, self.dropped = upstream, after, 0, 0
        self.delay_s = delay_s
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(64)
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        self.lock = threading.Lock()
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                client, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._pair, args=(client,), daemon=True).start()

    def _pair(self, client: socket.socket) -> None:
        up = socket.create_connection(self.upstream)

        def forward() -> None:
            with contextlib.suppress(OSError):
                while data := client.recv(65536):
                    if self.delay_s:
                        time.sleep(self.delay_s)
                    up.sendall(data)
            with contextlib.suppress(OSError):
                up.shutdown(socket.SHUT_WR)

        threading.Thread(target=forward, daemon=True).start()
        sent = 0
        try:
            while data := up.recv(65536):
                with self.lock:
                    cut = self.drops > 0 and sent + len(data) > self.after
                    if cut:
                        self.drops -= 1
                        self.dropped += 1
                if cut:
                    client.sendall(data[: max(0, self.after - sent)])
                    break
                client.sendall(data)
                sent += len(data)
        except OSError:
            pass
        finally:
            for s in (client, up):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
                s.close()

    def close(self) -> None:
        self.sock.close()
