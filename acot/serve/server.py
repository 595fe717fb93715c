"""Websocket policy server speaking openpi's protocol (see protocol.py), for robots and out-of-env evaluators.

    policy = PolicyRunner.from_dir("runs/x/policy", spec)   # anything with .infer(obs, seed=None) and .metadata
    with PolicyServer(policy, ServerConfig(port=8000)).start() as server:
        server.wait()                                                  # or: serve_forever()

Per connection: the metadata frame, then request/reply pairs. A request is a map of observation keys
(LeRobot feature names + "prompt"; `aliases` renames a client's keys, e.g. openpi's LIBERO client's
"observation/image"; an optional integer `seed` fixes the chunk's flow noise, so a remote evaluation can
reproduce a local one); the reply is the policy's output plus `server_timing`. Whatever goes wrong with a
request (undecodable bytes, a wrong key or shape, a policy exception) is answered with a text frame naming
the problem, which `WebsocketClientPolicy.infer` raises as RuntimeError, and the connection stays open.
A frame over `max_message_bytes` is the exception: websockets cannot skip its payload, so that connection is
closed with code 1009 ("message too big"); the server goes on serving every other connection.

Each connection runs in its own thread (websockets' sync server); inference is serialised by one lock
because there is one model. `GET /healthz` answers 200 with JSON counters and latency percentiles, without
touching the model, so a supervisor can probe a server that is busy inferring.
"""

from __future__ import annotations

import http
import ipaddress
import json
import logging
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import Request, Response, Server, ServerConnection, serve

from acot.serve.protocol import ProtocolError, packb, unpackb

logger = logging.getLogger(__name__)

PROTOCOL = "openpi-msgpack-numpy"
HEALTH_PATH = "/healthz"
SEED_KEY = "seed"  # optional request key: the chunk's noise seed, for reproducible remote evaluation


class ServedPolicy(Protocol):
    """What the server needs from a policy: one observation map in, a map of arrays out; `seed` (when the
    client sends one) fixes the chunk's flow noise."""

    @property
    def metadata(self) -> dict[str, Any]: ...

    def infer(self, obs: dict[str, Any], seed: int | None = None) -> dict[str, Any]: ...


@dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"  # loopback unless told otherwise: the protocol has no authentication
    port: int = 8000  # 0: any free port (tests)
    max_message_bytes: int = 16 * 2**20  # three 224x224 uint8 images are ~0.45 MB
    aliases: Mapping[str, str] = field(default_factory=dict)  # client key -> observation key
    log_every: int = 100  # requests between latency summaries in the log

    def __post_init__(self):
        if not self.host:
            raise ValueError("serve.host is empty; use 127.0.0.1 (local) or 0.0.0.0 (all interfaces)")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"serve.port={self.port} is not a TCP port (0-65535; 0 picks a free one)")
        if self.max_message_bytes < 1024:
            raise ValueError(
                f"serve.max_message_bytes={self.max_message_bytes} is too small for any observation"
            )
        if self.log_every < 1:
            raise ValueError("serve.log_every must be >= 1")
        aliases = dict(self.aliases)
        targets = list(aliases.values())
        if len(set(targets)) != len(targets):
            raise ValueError(f"serve.aliases maps two client keys to the same observation key: {aliases}")
        object.__setattr__(self, "aliases", aliases)


def apply_aliases(obs: dict[str, Any], aliases: Mapping[str, str]) -> dict[str, Any]:
    """Renames client keys to observation keys; a request that sends both names is ambiguous."""
    out = {}
    for key, value in obs.items():
        target = aliases.get(key, key)
        if target in out:
            raise ValueError(f"observation key {target!r} arrives twice (directly and as alias {key!r})")
        out[target] = value
    return out


class LatencyLog:
    """Server-side inference time of the last `window` requests, in ms."""

    def __init__(self, window: int = 10_000):
        self._ms: deque[float] = deque(maxlen=window)
        self._lock = threading.Lock()
        self.requests = 0
        self.errors = 0

    def record(self, ms: float | None) -> None:
        with self._lock:
            self.requests += 1
            if ms is None:
                self.errors += 1
            else:
                self._ms.append(ms)

    def summary(self) -> dict[str, Any]:
        with self._lock:
            ms = np.asarray(self._ms, dtype=np.float64)
            out: dict[str, Any] = {"requests": self.requests, "errors": self.errors}
        if ms.size:
            p50, p95, p99 = np.percentile(ms, [50, 95, 99])
            out["infer_ms"] = {"p50": float(p50), "p95": float(p95), "p99": float(p99), "n": int(ms.size)}
        return out


class PolicyServer:
    def __init__(
        self,
        policy: ServedPolicy,
        config: ServerConfig | None = None,
        extra_metadata: Mapping[str, Any] | None = None,  # e.g. the weights digest `acot serve` publishes
    ):
        self.policy = policy
        self.config = config or ServerConfig()
        self.latency = LatencyLog()
        self._infer_lock = threading.Lock()
        self._server: Server | None = None
        self._thread: threading.Thread | None = None
        self._metadata = packb(
            {
                **policy.metadata,
                **(extra_metadata or {}),
                "protocol": PROTOCOL,
                "aliases": dict(self.config.aliases),
            }
        )

    # -- lifecycle ----------------------------------------------------------------------------------

    @property
    def port(self) -> int:
        assert self._server is not None, "server not started"
        return self._server.socket.getsockname()[1]

    def start(self) -> PolicyServer:
        """Binds and serves in a background thread; returns at once (the socket is listening)."""
        assert self._server is None, "server already started"
        host = self.config.host
        if not _is_loopback(host):
            logger.warning(
                "binding %s: the policy is reachable from the network without authentication", host
            )
        self._server = serve(
            self._handle,
            host,
            self.config.port,
            compression=None,  # images do not compress; deflate only costs latency
            max_size=self.config.max_message_bytes,
            process_request=self._health,
        )
        self._thread = threading.Thread(target=self._server.serve_forever, name="policy-server", daemon=True)
        self._thread.start()
        logger.info(
            "serving on ws://%s:%d (health: http://%s:%d%s)", host, self.port, host, self.port, HEALTH_PATH
        )
        return self

    def wait(self) -> None:
        """Blocks until the server is stopped (Ctrl-C stops it)."""
        assert self._thread is not None, "server not started"
        try:
            while self._thread.is_alive():
                self._thread.join(timeout=0.5)
        except KeyboardInterrupt:
            logger.info("interrupted")
        finally:
            self.stop()

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            if self._thread is not None:
                self._thread.join(timeout=10)
            logger.info("stopped; %s", json.dumps(self.latency.summary()))
        self._server = self._thread = None

    def __enter__(self) -> PolicyServer:
        return self if self._server is not None else self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- protocol -----------------------------------------------------------------------------------

    def _health(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path != HEALTH_PATH:
            return None  # go on with the websocket handshake
        body = json.dumps({"status": "ok", **self.latency.summary()})
        return connection.respond(http.HTTPStatus.OK, body + "\n")

    def _handle(self, connection: ServerConnection) -> None:
        peer = connection.remote_address
        logger.info("connection from %s", peer)
        try:
            connection.send(self._metadata)
            for message in connection:
                connection.send(self.reply(message))
        except ConnectionClosed as e:
            logger.info("connection from %s closed (%s)", peer, e)

    def reply(self, message: bytes | str) -> bytes | str:
        """One request -> the packed reply, or an error text. Never raises."""
        try:
            obs = self._decode(message)
            seed = _pop_seed(obs)
            with self._infer_lock:
                infer_start = time.perf_counter()
                result = self.policy.infer(obs, seed=seed)
                infer_ms = (time.perf_counter() - infer_start) * 1e3
            packed = packb({**result, "server_timing": {"infer_ms": infer_ms}})
        except ValueError as e:  # the client's fault: say what to fix
            self.latency.record(None)
            logger.debug("rejected request: %s", e)
            return f"invalid request: {e}"
        except Exception as e:  # ours: log the traceback, tell the client, keep serving
            self.latency.record(None)
            logger.exception("inference failed")
            return f"internal server error ({type(e).__name__}: {e}); the server keeps serving"
        self.latency.record(infer_ms)
        if self.latency.requests % self.config.log_every == 0:
            logger.info("latency %s", json.dumps(self.latency.summary()))
        return packed

    def _decode(self, message: bytes | str) -> dict[str, Any]:
        if isinstance(message, str):
            raise ProtocolError("expected a binary msgpack frame, got a text frame")
        obs = unpackb(message)
        if not isinstance(obs, dict):
            raise ProtocolError(f"a request must be a map of observation keys, got {type(obs).__name__}")
        bad = [k for k in obs if not isinstance(k, str)]
        if bad:
            raise ProtocolError(f"observation keys must be strings, got {bad[0]!r}")
        return apply_aliases(obs, self.config.aliases)


def _pop_seed(obs: dict[str, Any]) -> int | None:
    """The optional `seed` key (our extension: openpi clients never send it) -> a non-negative int."""
    if SEED_KEY not in obs:
        return None
    seed = obs.pop(SEED_KEY)
    if isinstance(seed, np.ndarray) and seed.shape == ():
        seed = seed[()]
    if isinstance(seed, bool | np.bool_) or not isinstance(seed, int | np.integer) or not 0 <= seed < 2**63:
        raise ProtocolError(f"'{SEED_KEY}' must be an integer in [0, 2**63), got {seed!r}")
    return int(seed)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
