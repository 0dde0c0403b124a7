"""``roboflow4d serve``: a RoboFlow4D model answering plan requests over websockets (the slow system of the loop
on a GPU box, the fast executor on the robot PC).

- ``ws://HOST:PORT/`` takes plan requests (:mod:`roboflow4d.serve.protocol`), any number per connection,
  answered in order; ``http://HOST:PORT/health`` gives the model's id and what a caller needs of it
  (:class:`~roboflow4d.model.plan_request.ModelSpec`) as JSON.
- Safe by default: it listens on the loopback interface; on any other address it refuses to start without a
  token (``--token-file``), and with a token every request, the health check included, must carry
  ``Authorization: Bearer TOKEN``.
- Every request is checked before the model sees it; a bad one gets an error reply and the connection stays
  open. A message over the size limit closes that connection (code 1009). Plans are computed one at a time
  on a worker thread, so a slow or vanished client never holds up the others' reads and writes.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import http
import ipaddress
import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model.plan_request import ModelSpec, RequestError, check_request, run_request
from roboflow4d.serve import protocol, read_token

LOOPBACK = ("127.0.0.1", "::1", "localhost")


def is_loopback(host: str) -> bool:
    if host in LOOPBACK:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class PlanService:
    """One model behind the websocket endpoint: requests checked, then planned one at a time."""

    def __init__(self, model, model_id: str, *, token: str | None = None,
                 max_request_bytes: int = protocol.MAX_REQUEST_BYTES, snap: bool = False):
        self.model, self.token, self.max_request_bytes, self.snap = model, token, max_request_bytes, snap
        # snapped plans are other plans: the id says so, and results of the two never mix
        self.spec = ModelSpec.of(model, f"{model_id}+snap" if snap else model_id)
        self._worker = ThreadPoolExecutor(1, thread_name_prefix="roboflow4d-serve")
        self.served = 0

    def health(self) -> dict:
        return {"status": "ok", "protocol": protocol.PROTOCOL_VERSION, **self.spec.to_dict(),
                "max_request_bytes": self.max_request_bytes, "served": self.served}

    def authorised(self, headers) -> bool:
        if self.token is None:
            return True
        given = headers.get("Authorization", "")
        return hmac.compare_digest(given.encode(), f"Bearer {self.token}".encode())

    def process_request(self, connection, request):
        """Before the websocket handshake: the token, and the health endpoint."""
        if not self.authorised(request.headers):
            return connection.respond(http.HTTPStatus.UNAUTHORIZED,
                                      "missing or wrong token: send the header 'Authorization: Bearer TOKEN' with "
                                      "the token of the server's --token-file\n")
        path = request.path.split("?")[0]
        if path == "/health":
            response = connection.respond(http.HTTPStatus.OK, json.dumps(self.health()) + "\n")
            del response.headers["Content-Type"]
            response.headers["Content-Type"] = "application/json"
            return response
        if path != "/":
            return connection.respond(http.HTTPStatus.NOT_FOUND, "plan requests go to / and health checks to "
                                                                 "/health\n")
        return None

    def answer(self, data) -> tuple[dict, object | None]:
        """A message -> (its reply so far: the refusal, or just its id; the checked request, or None)."""
        rid = None
        try:
            message = protocol.decode(data)
            rid = protocol.request_id(message)
            request = protocol.parse_request(message)
            check_request(request, self.spec)
        except RequestError as err:
            return {"id": rid, "ok": False, "status": err.status, "error": str(err)}, None
        return {"id": rid}, request

    def plan(self, request):
        start = time.perf_counter()
        plans = run_request(self.model, request, snap=self.snap)
        return plans, time.perf_counter() - start

    async def handle(self, connection) -> None:
        from websockets.exceptions import ConnectionClosed

        loop = asyncio.get_running_loop()
        try:
            async for data in connection:
                reply, request = self.answer(data)
                if request is not None:
                    try:
                        plans, seconds = await loop.run_in_executor(self._worker, self.plan, request)
                        reply.update(ok=True, plans=protocol.pack_array(plans), seconds=seconds)
                        self.served += 1
                    except RoboFlow4DError as err:  # e.g. a step count below the model's trained timesteps
                        reply.update(ok=False, status=400, error=str(err))
                    except Exception as err:  # the model failed: the client hears why, the server goes on
                        reply.update(ok=False, status=500, error=f"the planner failed: {type(err).__name__}: {err}")
                await connection.send(protocol.encode(reply))
        except ConnectionClosed:  # the client went away, perhaps mid-request: nothing to answer
            return

    def close(self) -> None:
        self._worker.shutdown(wait=False, cancel_futures=True)


def _serve(service: PlanService, host: str, port: int):
    from websockets.asyncio.server import serve

    # the size limit: an encoded request is its arrays plus some hundred bytes of keys
    return serve(service.handle, host, port, process_request=service.process_request,
                 max_size=service.max_request_bytes, compression=None, ping_interval=20, ping_timeout=20)


def check_binding(host: str, token: str | None) -> None:
    if token is None and not is_loopback(host):
        raise RoboFlow4DError(f"--host {host} listens beyond this machine: give --token-file with a secret token "
                              "(clients send it as 'Authorization: Bearer TOKEN'), or keep --host 127.0.0.1")


def serve_forever(service: PlanService, host: str, port: int, *, log=print) -> None:
    """Serve until SIGINT or SIGTERM."""
    import signal

    check_binding(host, service.token)

    async def main():
        stop = asyncio.get_running_loop().create_future()
        for sig in (signal.SIGINT, signal.SIGTERM):
            asyncio.get_running_loop().add_signal_handler(sig, stop.set_result, sig)
        try:
            server = await _serve(service, host, port)
        except OSError as err:
            raise RoboFlow4DError(f"cannot listen on {host}:{port}: {err.strerror or err}; choose another --port "
                                  "or stop what holds it") from err
        async with server:
            bound = server.sockets[0].getsockname()[1]
            log(f"serving model {service.spec.model_id} on ws://{host}:{bound}/ (health: http://{host}:{bound}/health)"
                + (", token required" if service.token else ""))
            sig = await stop
            log(f"stopped by {signal.Signals(sig).name} after {service.served} plans")

    try:
        asyncio.run(main())
    finally:
        service.close()


def serve_model(model_dir: str | Path, host: str, port: int, *, token_file: str | Path | None = None,
                compile: bool = False, max_request_bytes: int = protocol.MAX_REQUEST_BYTES,
                snap: bool = False) -> None:
    """``roboflow4d serve``: load the model (refusing a bad folder or binding before anything listens);
    ``snap``: every plan ends at the goal the model reads (a model with a goal)."""
    from roboflow4d.evaluate.compatibility import PLANNER_CONFIG, model_folder
    from roboflow4d.fileio import file_digest
    from roboflow4d.model.roboflow4d import RoboFlow4D

    token = read_token(token_file)
    check_binding(host, token)
    if not 0 <= port < 65536:
        raise RoboFlow4DError(f"--port must be 0 to 65535, got {port}")
    folder = model_folder(model_dir, PLANNER_CONFIG)
    model = RoboFlow4D.from_pretrained(folder).eval()
    if snap and model.goal is None:
        raise RoboFlow4DError(f"--snap-goal ends plans at the goal a model reads: {folder} reads none")
    if compile:
        from roboflow4d.model.fast import optimise_for_planning

        model = optimise_for_planning(model)
    service = PlanService(model, file_digest(folder / "model.safetensors"), token=token,
                          max_request_bytes=int(max_request_bytes), snap=snap)
    serve_forever(service, host, port)


class BackgroundServer:
    """The service on a thread of this process, on a free loopback port (tests, benchmarks)::

        with BackgroundServer(service) as server:
            client = PlannerClient(server.url)
    """

    def __init__(self, service: PlanService, host: str = "127.0.0.1", port: int = 0):
        self.service, self.host, self.port = service, host, port
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Future | None = None
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}/"

    def _run(self) -> None:
        async def main():
            self._loop = asyncio.get_running_loop()
            self._stop = self._loop.create_future()
            async with await _serve(self.service, self.host, self.port) as server:
                self.port = server.sockets[0].getsockname()[1]
                self._ready.set()
                await self._stop

        try:
            asyncio.run(main())
        except BaseException as err:
            self._error = err
            self._ready.set()

    def __enter__(self) -> BackgroundServer:
        check_binding(self.host, self.service.token)
        self._thread = threading.Thread(target=self._run, daemon=True, name="roboflow4d-serve-loop")
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None:
            raise self._error
        return self

    def __exit__(self, *exc) -> None:
        if self._loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop already ended
                self._loop.call_soon_threadsafe(lambda: self._stop.done() or self._stop.set_result(None))
        self._thread.join(30)
        self.service.close()
