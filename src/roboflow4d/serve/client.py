"""The robot side of ``roboflow4d serve``: :class:`PlannerClient` sends plan requests and checks each reply
against its request; the loop uses it wherever it uses a model in this process
(:class:`~roboflow4d.loop.adapters.WorldModelPlanner`), under the same timeout, fault and fallback rules: a
refused request, a lost connection or a late reply is one planner fault of the loop, never a crash."""

from __future__ import annotations

import contextlib
import itertools
import json
import threading
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model.plan_request import ModelSpec, PlanRequest
from roboflow4d.serve import is_planner_url, protocol, read_token


class PlannerServiceError(RoboFlow4DError):
    """The service refused a request or could not be reached; ``status`` as in the reply (0: no reply)."""

    def __init__(self, message: str, status: int = 0):
        super().__init__(message)
        self.status = status


class PlannerClient:
    """A connection to a planner service, opened on first use and again after a loss. Safe to call from
    several threads: a call that finds the connection busy (e.g. a call the loop gave up on is still waiting)
    uses a connection of its own."""

    def __init__(self, url: str, *, token: str | None = None, timeout: float = 30.0):
        if not is_planner_url(url):
            raise RoboFlow4DError(f"a planner URL starts with ws:// or wss://, got {url!r}")
        self.url, self.token, self.timeout = url.rstrip("/") + "/", token, timeout
        self._connection = None
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._spec: ModelSpec | None = None

    @property
    def headers(self) -> dict:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def health(self) -> dict:
        url = "http" + self.url[2:] + "health"  # ws -> http, wss -> https
        try:
            opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # as the websocket: no proxy
            with opener.open(urllib.request.Request(url, headers=self.headers), timeout=self.timeout) as response:
                return json.loads(response.read())
        except urllib.error.HTTPError as err:
            raise PlannerServiceError(f"the planner at {self.url} answered {err.code}: "
                                      f"{err.read().decode(errors='replace').strip()}", err.code) from err
        except (urllib.error.URLError, OSError, ValueError) as err:
            reason = getattr(err, "reason", err)
            raise PlannerServiceError(f"cannot reach the planner at {self.url} ({reason}): is `roboflow4d serve` "
                                      "running there?") from err

    @property
    def spec(self) -> ModelSpec:
        if self._spec is None:
            self._spec = ModelSpec.from_dict(self.health())
        return self._spec

    def _connect(self):
        from websockets.exceptions import InvalidStatus, WebSocketException
        from websockets.sync.client import connect

        try:
            return connect(self.url, additional_headers=self.headers, open_timeout=self.timeout, compression=None,
                           max_size=None, proxy=None, legacy=True)
        except InvalidStatus as err:
            status = err.response.status_code
            body = err.response.body.decode(errors="replace").strip()
            raise PlannerServiceError(f"the planner at {self.url} refused the connection ({status}): {body}",
                                      status) from err
        except (OSError, TimeoutError, WebSocketException) as err:
            raise PlannerServiceError(f"cannot reach the planner at {self.url} ({err}): is `roboflow4d serve` "
                                      "running there?") from err

    def _exchange(self, connection, message: dict) -> dict:
        from websockets.exceptions import ConnectionClosed

        try:
            connection.send(protocol.encode(message))
            reply = protocol.decode(connection.recv(timeout=self.timeout))
        except ConnectionClosed as err:
            code = err.rcvd.code if err.rcvd is not None else None
            if code == 1009:
                raise PlannerServiceError(f"the request is larger than the planner accepts "
                                          f"({self.spec_limit()} bytes): send fewer or smaller frames", 413) from err
            raise PlannerServiceError(f"the connection to the planner at {self.url} was lost ({err})") from err
        except TimeoutError as err:
            raise PlannerServiceError(f"no reply from the planner at {self.url} within {self.timeout:g} s") from err
        if reply.get("id") != message["id"]:
            raise PlannerServiceError(f"the planner answered request {reply.get('id')} to request {message['id']}")
        return reply

    def spec_limit(self) -> str:
        try:
            return str(self.health().get("max_request_bytes", "?"))
        except PlannerServiceError:
            return "?"

    def plan(self, request: PlanRequest) -> np.ndarray:
        """The service's plans (S, N, K, 3) for ``request``; a :class:`PlannerServiceError` when refused."""
        try:
            message = protocol.request_message(request, next(self._ids))
        except ValueError as err:
            raise PlannerServiceError(f"cannot send this request: {err}", 400) from err
        if self._lock.acquire(blocking=False):
            try:
                if self._connection is None:
                    self._connection = self._connect()
                try:
                    reply = self._exchange(self._connection, message)
                except PlannerServiceError:
                    self._drop_connection()
                    raise
            finally:
                self._lock.release()
        else:  # the shared connection is busy
            with self._connect() as connection:
                reply = self._exchange(connection, message)
        if not reply.get("ok"):
            raise PlannerServiceError(f"the planner refused the request ({reply.get('status')}): {reply.get('error')}",
                                      int(reply.get("status") or 0))
        try:
            return protocol.unpack_array(reply.get("plans"), "plans")
        except RoboFlow4DError as err:
            raise PlannerServiceError(f"the planner's reply is malformed: {err}") from err

    def _drop_connection(self) -> None:
        if self._connection is not None:
            with contextlib.suppress(Exception):  # already gone
                self._connection.close()
            self._connection = None

    def close(self) -> None:
        with self._lock:
            self._drop_connection()


def client_for(url: str, token_file: str | Path | None = None, timeout: float = 30.0) -> PlannerClient:
    return PlannerClient(url, token=read_token(token_file), timeout=timeout)
