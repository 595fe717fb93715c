"""A client of `acot serve` for our own evaluators: one observation + noise seed in, one action chunk out.

    policy = ServerPolicy("ws://127.0.0.1:8000")
    policy.metadata                                    # the server's first frame (action space, cameras, ...)
    chunk = policy(obs, seed=7)                        # {"actions": [H, a], "coarse_actions", "safety", "infer_ms"}

It speaks the same openpi protocol as openpi-client's `WebsocketClientPolicy` (protocol.py), plus the optional
`seed` key, so a rollout through a server draws exactly the chunks a local rollout draws. It is a
`controllers.PolicyCall`: `acot rollout rollout.method=server rollout.server=<url>` hands one to every env
worker. The connection opens on first use and is dropped when the object is pickled (Ray ships it to its
actors); a connection lost mid-run is reopened once and the request re-sent (seeded, hence idempotent).
"""

from __future__ import annotations

import logging
from typing import Any

from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.sync.client import ClientConnection, connect

from acot.serve.protocol import packb, unpackb
from acot.serve.server import PROTOCOL, SEED_KEY

logger = logging.getLogger(__name__)


class ServerPolicy:
    def __init__(self, url: str, open_timeout_s: float = 10.0, reply_timeout_s: float = 300.0):
        if not isinstance(url, str) or not url.startswith(("ws://", "wss://")):
            raise ValueError(
                f"policy server address {url!r} is not a websocket URL; use ws://<host>:<port>, e.g. "
                "ws://127.0.0.1:8000 for `acot serve policy=<dir> serve.port=8000`"
            )
        if open_timeout_s <= 0 or reply_timeout_s <= 0:
            raise ValueError("ServerPolicy timeouts must be > 0 seconds")
        self.url, self.open_timeout_s, self.reply_timeout_s = url, open_timeout_s, reply_timeout_s
        self._ws: ClientConnection | None = None
        self._metadata: dict[str, Any] | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_ws": None}  # a socket does not travel; the copy reconnects on first use

    @property
    def metadata(self) -> dict[str, Any]:
        self._connection()
        assert self._metadata is not None
        return self._metadata

    def __call__(self, obs: dict[str, Any], seed: int) -> dict[str, Any]:
        request = packb({**obs, SEED_KEY: int(seed)})
        for attempt in range(2):
            ws = self._connection()
            try:
                ws.send(request)
                reply = ws.recv(timeout=self.reply_timeout_s)
                break
            except ConnectionClosed as e:
                self.close()
                if attempt:
                    raise ConnectionError(f"policy server {self.url} closed the connection twice: {e}") from e
                logger.warning("policy server %s closed the connection (%s); reconnecting", self.url, e)
            except TimeoutError as e:
                self.close()
                raise TimeoutError(
                    f"policy server {self.url} sent no reply within {self.reply_timeout_s:.0f} s"
                ) from e
        if isinstance(reply, str):  # the server's error text: the request was at fault, or the server
            raise RuntimeError(f"policy server {self.url}: {reply}")
        out = unpackb(reply)
        if not isinstance(out, dict) or "actions" not in out:
            raise RuntimeError(f"policy server {self.url} replied without 'actions': {type(out).__name__}")
        timing = out.pop("server_timing", None) or {}
        if "infer_ms" in timing:
            out["infer_ms"] = float(timing["infer_ms"])  # model time; the caller times the round trip
        return out

    def close(self) -> None:
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    def _connection(self) -> ClientConnection:
        if self._ws is not None:
            return self._ws
        hint = "is `acot serve policy=<dir>` running there?"
        try:
            ws = connect(self.url, compression=None, max_size=None, open_timeout=self.open_timeout_s)
        except (OSError, TimeoutError, InvalidHandshake, InvalidURI) as e:
            raise ConnectionError(f"cannot reach the policy server at {self.url} ({e}); {hint}") from e
        try:
            metadata = unpackb(ws.recv(timeout=self.open_timeout_s))
        except (ConnectionClosed, TimeoutError, ValueError) as e:
            ws.close()
            raise ConnectionError(f"{self.url} sent no policy metadata frame ({e}); {hint}") from e
        if not isinstance(metadata, dict) or metadata.get("protocol") != PROTOCOL:
            ws.close()
            raise ConnectionError(f"{self.url} does not speak {PROTOCOL} (first frame: {metadata!r:.200})")
        self._ws, self._metadata = ws, metadata
        return ws
