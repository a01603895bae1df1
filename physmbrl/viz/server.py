"""A meshcat server that listens on loopback only.

meshcat's own ``meshcat.servers.zmqserver`` binds its ZeroMQ socket to 127.0.0.1 but starts
its HTTP/websocket file server with ``tornado.web.Application.listen(port)``, which listens
on *every* interface (0.0.0.0 and ::).  Anyone on the network could then watch (and, through
the websocket, feed) the viewer.  This module runs the same bridge with the file server
bound to 127.0.0.1.

Run as ``python -c "from physmbrl.viz.server import main; main()"``; it prints ``zmq_url=...`` and ``web_url=...``
like meshcat's server, which :func:`start_server` reads.

The server started by :func:`start_server` lives no longer than the process that started it,
however that one ends (normally, an exception, SIGTERM, SIGKILL):

- on Linux the child asks the kernel for SIGTERM when its parent dies
  (``prctl(PR_SET_PDEATHSIG, SIGTERM)``; the "parent" is the thread that started it, so
  start the server from a thread that outlives it, e.g. the main thread);
- everywhere, a watcher thread in the child ends it when its stdin pipe, whose other end
  only the parent holds, reaches end-of-file, or when its parent process id changes.
"""

from __future__ import annotations

import atexit
import os
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass
from urllib.parse import urlparse

HOST = "127.0.0.1"


@dataclass
class MeshcatServer:
    """A running loopback meshcat server (a child process)."""

    proc: subprocess.Popen
    zmq_url: str
    web_url: str

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def web_port(self) -> int:
        return int(urlparse(self.web_url).port)

    def visualizer(self):
        """A ``meshcat.Visualizer`` connected to this server."""
        import meshcat
        return meshcat.Visualizer(zmq_url=self.zmq_url)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            self.proc.stdin.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def start_server(timeout: float = 30.0) -> MeshcatServer:
    """Start a loopback-only meshcat server as a child process and return its URLs."""
    import selectors
    import time

    env = dict(os.environ)
    # Unbuffered stdout, so that select() sees every line that has not been read yet.  The
    # child's stdin is a pipe nobody writes to: it reaches end-of-file when this process dies
    # (the child's watcher then stops it); close_fds keeps other children from holding it open.
    code = f"from physmbrl.viz.server import main; main(parent_pid={os.getpid()})"
    proc = subprocess.Popen([sys.executable, "-u", "-c", code], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env, bufsize=0,
                            start_new_session=True, close_fds=True)
    urls: dict[str, str] = {}
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout
    while len(urls) < 2:
        if proc.poll() is not None:
            raise RuntimeError(f"the meshcat server exited early (code {proc.returncode})")
        if time.monotonic() > deadline or not sel.select(max(0.0, deadline - time.monotonic())):
            proc.kill()
            proc.wait()
            raise RuntimeError(f"the meshcat server did not report its URLs within {timeout:.0f} s")
        line = proc.stdout.readline().decode("utf-8", "replace").strip()
        for key in ("zmq_url", "web_url"):
            if line.startswith(key + "="):
                urls[key] = line.split("=", 1)[1]
    sel.close()
    server = MeshcatServer(proc, urls["zmq_url"], urls["web_url"])
    atexit.register(server.close)
    return server


def _bridge_class():
    from meshcat.servers.zmqserver import ZMQWebSocketBridge

    class LoopbackBridge(ZMQWebSocketBridge):
        """meshcat's bridge with the HTTP/websocket server bound to 127.0.0.1."""

        def make_app(self):
            app = super().make_app()
            listen = app.listen

            def listen_loopback(port, *args, **kwargs):
                kwargs.pop("address", None)
                return listen(port, *args, address=HOST, **kwargs)

            app.listen = listen_loopback
            return app

    return LoopbackBridge


PR_SET_PDEATHSIG = 1


def _die_with_parent(parent_pid: int) -> None:
    """Tie this process's life to ``parent_pid``'s (module docstring); returns at once."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # the watcher below still applies
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        _stop()
    threading.Thread(target=_watch_parent, args=(parent_pid,), name="parent-watch", daemon=True).start()


def _stop() -> None:
    try:
        os.kill(os.getpid(), signal.SIGTERM)  # default action: the process ends
    finally:
        os._exit(0)  # if SIGTERM is handled or ignored


def _watch_parent(parent_pid: int, interval: float = 0.5) -> None:
    import select

    fd = sys.stdin.fileno() if sys.stdin is not None else None
    while os.getppid() == parent_pid:
        if fd is None:
            threading.Event().wait(interval)
            continue
        try:
            ready, _, _ = select.select([fd], [], [], interval)
        except (OSError, ValueError):  # no select() on this kind of file (Windows pipes)
            fd = None
            continue
        if ready and not os.read(fd, 4096):  # end-of-file: the parent's end is closed
            break
    _stop()


def main(parent_pid: int | None = None) -> None:
    if parent_pid is not None:
        _die_with_parent(parent_pid)
    bridge = _bridge_class()(host=HOST)
    print(f"zmq_url={bridge.zmq_url}")
    print(f"web_url={bridge.web_url}")
    sys.stdout.flush()
    try:
        bridge.run()
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
