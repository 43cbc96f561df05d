"""Where the API may listen: without API keys, on loopback only, unless ``NFICP_ALLOW_UNAUTHENTICATED_PUBLIC``
opts in (anyone who can reach it could submit and read every job). The one rule, applied wherever the app
starts:

* ``nficp serve`` asks :func:`refusal` before it starts anything (no embedded Redis, no worker);
* the app's lifespan (``service.main``) asks it again for the addresses the server is about to serve,
  so ``uvicorn service.main:app --host 0.0.0.0``, ``--workers N``, gunicorn and the Dockerfile's command
  all fail to start (uvicorn exits 3) instead of serving: the sockets this process already listens on
  (a supervisor's, bound before the app starts), else the host uvicorn will bind;
* and, where no server could be told apart (another ASGI server), :class:`LocalAddressGuard` answers
  ``403 public_listen_refused`` to every request that arrived on a non-loopback local address.

Each says so in the log: an error when refused, a warning when the opt-in lets it serve beyond loopback.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import os
import signal
import socket
import stat

log = logging.getLogger("nficp.api")

OPT_IN = "NFICP_ALLOW_UNAUTHENTICATED_PUBLIC"


class ListenRefused(RuntimeError):
    """The API was asked to listen beyond loopback with no API keys and no opt-in."""


def is_loopback(host: str) -> bool:
    """``localhost`` or a loopback address (IPv4-mapped IPv6 included); any other name may resolve anywhere."""
    if host == "localhost":
        return True
    try:
        addr = ipaddress.ip_address(host.strip("[]").split("%", 1)[0])
    except ValueError:
        return False
    mapped = getattr(addr, "ipv4_mapped", None)
    return (mapped or addr).is_loopback


def _why(host: str) -> str:
    return (f"refusing to listen on {host} with no API keys: anyone who can reach it could submit and read "
            f"every job. Set NFICP_API_KEYS=key1,key2, or {OPT_IN}=1 to serve it without keys on a network "
            "you trust")


def refusal(host: str, settings) -> str | None:
    """Why the API must not listen on ``host`` with these settings, or None when it may."""
    if is_loopback(host) or settings.api_key_list or settings.allow_unauthenticated_public:
        return None
    return _why(host)


def opted_in(host: str, settings) -> bool:
    """Whether the opt-in is what lets the API listen on ``host`` (worth a warning)."""
    return not (is_loopback(host) or settings.api_key_list) and bool(settings.allow_unauthenticated_public)


def _warn(host: str) -> None:
    log.warning("listening on %s with no API keys (%s=1): anyone who can reach it can submit and read every "
                "job", host, OPT_IN)


# --- where this process is about to serve ----------------------------------------------------------------
def _listening_sockets() -> list[str]:
    """Local addresses of the TCP sockets this process already listens on: those a supervisor bound before
    the app started (``uvicorn --workers``, gunicorn, ``--fd``, socket activation). Empty when there are
    none or the process's descriptors cannot be listed."""
    fd_dir = "/proc/self/fd" if os.path.isdir("/proc/self/fd") else "/dev/fd"
    try:
        fds = [int(name) for name in os.listdir(fd_dir)]
    except (OSError, ValueError):
        return []
    hosts = []
    for fd in fds:
        try:
            if not stat.S_ISSOCK(os.fstat(fd).st_mode):
                continue
            s = socket.socket(fileno=os.dup(fd))
        except OSError:
            continue
        try:
            if (s.family in (socket.AF_INET, socket.AF_INET6) and s.type == socket.SOCK_STREAM
                    and s.getsockopt(socket.SOL_SOCKET, socket.SO_ACCEPTCONN)):
                hosts.append(s.getsockname()[0])
        except OSError:
            pass
        finally:
            s.close()
    return hosts


def _uvicorn_host() -> str | None:
    """The address uvicorn will bind once the lifespan has started (it binds after): found through the
    signal handler its ``Server`` installs in the main thread. None when this is not uvicorn's main thread;
    ``localhost`` for a unix socket (local by nature)."""
    server = getattr(signal.getsignal(signal.SIGINT), "__self__", None)
    config = getattr(server, "config", None)
    if type(server).__module__.split(".")[0] != "uvicorn" or config is None:
        return None
    if getattr(config, "uds", None):
        return "localhost"
    if getattr(config, "fd", None) is not None:
        try:
            with socket.socket(fileno=os.dup(config.fd)) as s:
                return s.getsockname()[0]
        except OSError:
            return None
    return str(config.host)


def serving_hosts() -> list[str] | None:
    """The addresses this process will serve, or None when they cannot be told (then the per-request guard
    is what holds)."""
    hosts = _listening_sockets()
    if hosts:
        return hosts
    host = _uvicorn_host()
    return None if host is None else [host]


def check_startup(settings) -> bool:
    """At the app's start: raise :class:`ListenRefused` (logged) when it would serve beyond loopback against
    the rule; warn when the opt-in allows it. Returns whether the addresses were known."""
    hosts = serving_hosts()
    if hosts is None:
        if refusal("0.0.0.0", settings):
            log.info("cannot tell which address this server listens on: with no API keys, requests that "
                     "arrive on a non-loopback address are refused (403)")
        return False
    for host in hosts:
        why = refusal(host, settings)
        if why:
            log.error(why)
            raise ListenRefused(why)
        if opted_in(host, settings):
            _warn(host)
    return True


class LocalAddressGuard:
    """ASGI middleware, installed only when the rule can bite (no keys, no opt-in): a request that arrived on
    a non-loopback local address (``scope["server"]``) is refused, whatever server runs the app. Test
    transports name no address (``testserver``) and pass."""

    def __init__(self, app):
        self.app = app
        self.seen: dict[str, bool] = {}

    def _public(self, host: str) -> bool:
        verdict = self.seen.get(host)
        if verdict is None:
            try:
                ipaddress.ip_address(host.split("%", 1)[0])
                verdict = not is_loopback(host)
            except ValueError:
                verdict = False
            if verdict:
                log.error("refusing requests that arrive on %s: no API keys (set NFICP_API_KEYS, or %s=1)",
                          host, OPT_IN)
            self.seen[host] = verdict
        return verdict

    async def __call__(self, scope, receive, send):
        server = scope.get("server") if scope["type"] in ("http", "websocket") else None
        if not server or not server[0] or not self._public(str(server[0])):
            return await self.app(scope, receive, send)
        if scope["type"] != "http":
            return  # a websocket is refused by closing it unanswered
        body = json.dumps({"error": {"code": "public_listen_refused", "message": _why(str(server[0]))}}).encode()
        await send({"type": "http.response.start", "status": 403,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})
