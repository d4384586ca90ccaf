"""Policy servers that speak other ecosystems' protocols, for tests and benchmarks, on 127.0.0.1.

- `OpenpiServer`: openpi's websocket policy server as `src/openpi/serving/websocket_policy_server.py`
  behaves, built from openpi-client's own `msgpack_numpy` and the `websockets` library: one
  metadata frame on connect, then request -> reply; an exception in the policy sends the
  traceback as a text frame and closes with 1011; `GET /healthz` answers 200.
- `OpenVLAServer`: OpenVLA's `vla-scripts/deploy.py`: FastAPI `POST /act`, bodies in
  `json-numpy`; any exception answers HTTP 200 with the JSON string "error".
- `ExpertReplay`: a policy behind either that replays the scripted expert (noise 0). It reads
  privileged state through a side channel, a shared reference to the env the episode runs in,
  and records what it received and what it answered.

Each server runs in a thread; `with Server(policy) as server:` gives `server.port`.
"""

from __future__ import annotations

import asyncio
import http
import logging
import threading
import traceback

import numpy as np
from fastapi import FastAPI, Request, Response
from fastapi.responses import JSONResponse

log = logging.getLogger(__name__)


class OpenpiServer:
    """`policy(request dict) -> reply dict`; `metadata` is the frame sent on connect."""

    def __init__(self, policy, metadata: dict | None = None, host: str = "127.0.0.1", port: int = 0) -> None:
        self.policy, self.metadata, self.host, self.port = policy, metadata or {}, host, port
        self._ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), name="openpi-server", daemon=True)
        self.connections = 0

    def __enter__(self) -> OpenpiServer:
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("openpi test server did not start")
        return self

    def __exit__(self, *exc_info) -> None:
        self._loop.call_soon_threadsafe(self._stop.set_result, None)
        self._thread.join(10)

    async def _main(self) -> None:
        from websockets.asyncio import server

        self._loop, self._stop = asyncio.get_running_loop(), asyncio.get_running_loop().create_future()
        async with server.serve(
            self._handler, self.host, self.port, compression=None, max_size=None, process_request=_health_check
        ) as running:
            self.port = running.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop

    async def _handler(self, websocket) -> None:
        import websockets
        from openpi_client import msgpack_numpy

        self.connections += 1
        packer = msgpack_numpy.Packer()
        await websocket.send(packer.pack(self.metadata))
        while True:
            try:
                obs = msgpack_numpy.unpackb(await websocket.recv())
                reply = self.policy(obs)
                reply["server_timing"] = {"infer_ms": 0.0}
                await websocket.send(packer.pack(reply))
            except websockets.ConnectionClosed:
                break
            except Exception:
                await websocket.send(traceback.format_exc())
                await websocket.close(
                    code=websockets.frames.CloseCode.INTERNAL_ERROR,
                    reason="Internal server error. Traceback included in previous frame.",
                )
                break


def _health_check(connection, request):
    if request.path == "/healthz":
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None  # go on with the websocket handshake


class OpenVLAServer:
    """`policy(payload dict) -> action array`; uvicorn in a thread."""

    def __init__(self, policy, host: str = "127.0.0.1", port: int = 0) -> None:
        import json_numpy
        import uvicorn

        self.policy, self.host = policy, host
        app = FastAPI()

        @app.post("/act")
        async def act(request: Request):
            try:
                payload = json_numpy.loads(await request.body())
                if "encoded" in payload:  # deploy.py's double-encoded variant
                    payload = json_numpy.loads(payload["encoded"])
                action = await asyncio.to_thread(self.policy, payload)
                return Response(json_numpy.dumps(action), media_type="application/json")
            except Exception:
                log.error(traceback.format_exc())
                return JSONResponse("error")

        self._server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning", lifespan="off"))
        self._thread = threading.Thread(target=self._server.run, name="openvla-server", daemon=True)
        self.port = port

    def __enter__(self) -> OpenVLAServer:
        self._thread.start()
        for _ in range(200):
            if self._server.started:
                break
            threading.Event().wait(0.05)
        else:
            raise RuntimeError("OpenVLA test server did not start")
        self.port = self._server.servers[0].sockets[0].getsockname()[1]
        return self

    def __exit__(self, *exc_info) -> None:
        self._server.should_exit = True
        self._thread.join(10)


class ExpertReplay:
    """The scripted expert (noise 0) answering for whatever episode `env` is in.

    `env` is set by the test (the side channel); `requests` keeps what the server received and
    `actions` the expert's actions, in LIBERO's convention, one per call."""

    def __init__(self, chunk: int = 1) -> None:
        from services.backends.scripted.backend import ScriptedBackend

        self.expert = ScriptedBackend(noise=0.0)
        self.env = None
        self.chunk = chunk
        self.requests: list[dict] = []
        self.actions: list[np.ndarray] = []
        self._episode = None

    def action(self, request: dict) -> np.ndarray:
        from agentic_exec.observation import Observation
        from sim_worker.privileged import privileged_state

        env = self.env
        if env.episode_id != self._episode:
            self.expert.reset(env.episode_id, env.task.task_id, 0)
            self._episode = env.episode_id
        obs = Observation(
            state=env.state_of_robot(),
            instruction=env.task.instruction,
            task_id=env.task.task_id,
            episode_id=env.episode_id,
            step=env.step_count,
            privileged=privileged_state(env.raw),
        )
        action = self.expert.infer(obs)[0].astype(np.float32)
        self.requests.append(request)
        self.actions.append(action)
        return action

    def openpi(self, request: dict) -> dict:
        """An openpi reply: the expert's action first, then rows that must never be executed."""
        first = self.action(request)
        return {"actions": np.vstack([first[None], np.full((self.chunk - 1, 7), 9.0, np.float32)])}

    def openvla(self, payload: dict) -> np.ndarray:
        """An OpenVLA reply: gripper in OpenVLA's [0, 1] (1 = open), the rest as the expert's."""
        from services.adapters.state import libero_to_openvla_gripper

        action = self.action(payload).copy()
        action[6] = libero_to_openvla_gripper(action[6])
        return action
