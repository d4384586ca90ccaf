"""The supervisor's REST API for people and tools (docs/method.md#overview): health, sessions and their live
quality, decision statistics, the agentic policy's version, checkpoint loading, Prometheus metrics
and a live page. Endpoints and their errors are documented in docs/rest_api.md.

`create_app` only reads a session registry and a policy holder; everything it needs from them is
in the two Protocols below, so tests drive it with small fakes. `RestServer` runs an app with
uvicorn in a background thread (bind to port 0 and read `.port`, as the gRPC servers do);
`start_rest_server` does both from a SupervisorSettings.

Errors are always JSON `{"detail": "<message>"}` with a 4xx status; request validation errors add
`errors` (location and message of each problem). Nothing ever answers with a traceback.
"""

from __future__ import annotations

import hmac
import logging
import socket
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Annotated, Any, Protocol

import uvicorn
from fastapi import Depends, FastAPI, HTTPException, Query, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from starlette.exceptions import HTTPException as StarletteHTTPException

from services.grpc_auth import deployment_token
from services.supervisor.live_page import LIVE_PAGE
from services.supervisor.rest_metrics import SupervisorCollector
from services.supervisor.rest_models import (
    CheckpointRequest,
    CheckpointResponse,
    ErrorBody,
    Health,
    PolicyInfo,
    SessionDetail,
    SessionList,
    SessionSummary,
    Stats,
    ValidationErrorBody,
    as_dict,
)

log = logging.getLogger(__name__)

# auto_error=False: a missing or non-Bearer header reaches the check, which answers 401 itself.
# Module level: the dependency's annotation is resolved against this module's globals.
_BEARER = HTTPBearer(auto_error=False, description="The supervisor's api_token, when one is configured.")

# Keys whose values never leave the process through /v1/config, at any depth.
_SECRET_MARKERS = ("token", "secret", "password")


class Snapshot(Protocol):
    """A session or stats snapshot as the registry returns it (services.supervisor.sessions)."""

    def to_dict(self) -> dict[str, Any]: ...


class Registry(Protocol):
    """What the API reads from the session registry (SessionRegistry); calls must be thread-safe.

    `snapshots()`: live sessions, then recently finished ones, each with a `status`;
    `snapshot(id, detailed=True)`: the live one with that id, else the latest finished one, else None;
    `stats()`: RegistryStats."""

    def snapshots(self) -> list[Snapshot]: ...

    def snapshot(self, episode_id: str, detailed: bool = True) -> Snapshot | None: ...

    def stats(self) -> Snapshot: ...


class Policy(Protocol):
    """What the API reads from and does to the agentic policy holder."""

    name: str
    version: int

    def describe(self) -> dict[str, Any]: ...

    def load_checkpoint(self, path: str) -> int: ...


def public_settings(settings: Mapping[str, Any]) -> dict[str, Any]:
    """The settings with every token, secret or password removed (recursively), JSON-ready."""

    def clean(value: Any) -> Any:
        if isinstance(value, Mapping):
            return {
                str(k): clean(v)
                for k, v in value.items()
                if not any(marker in str(k).lower() for marker in _SECRET_MARKERS)
            }
        if isinstance(value, list | tuple):
            return [clean(v) for v in value]
        return value

    return jsonable_encoder(clean(settings))


def _problem_list(exc: RequestValidationError) -> list[dict[str, str]]:
    # Only location and message: echoing the offending input back could be large or sensitive.
    return [{"loc": ".".join(str(p) for p in e.get("loc", ())), "msg": str(e.get("msg", ""))} for e in exc.errors()]


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def invalid_request(_: Request, exc: RequestValidationError) -> JSONResponse:
        problems = _problem_list(exc)
        detail = "; ".join(f"{p['loc']}: {p['msg']}" for p in problems) or "invalid request"
        return JSONResponse({"detail": detail, "errors": problems}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        return JSONResponse({"detail": str(exc.detail)}, status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(Exception)
    async def internal_error(_: Request, exc: Exception) -> JSONResponse:
        # Logged here with its traceback; the client only learns that it was not its fault.
        log.exception("REST request failed")
        return JSONResponse({"detail": f"internal error ({type(exc).__name__})"}, status_code=500)


def _bearer_check(api_token: str | None) -> Callable[..., None]:
    """A dependency that accepts the request iff it carries `Authorization: Bearer <api_token>`
    (always, when no token is configured). Compares in constant time."""
    expected = api_token.encode() if api_token else None

    def check(credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_BEARER)]) -> None:
        if expected is None:
            return
        given = credentials.credentials.encode() if credentials is not None else b""
        if not hmac.compare_digest(given, expected):
            reason = "missing bearer token" if credentials is None else "wrong bearer token"
            raise HTTPException(401, reason, headers={"WWW-Authenticate": "Bearer"})

    return check


def create_app(
    registry: Registry,
    policy: Policy,
    settings_dict: Mapping[str, Any],
    api_token: str | None,
    ready: Callable[[], bool],
    checkpoint_dir: Path | None = None,
    grpc_refused: Callable[[], Mapping[str, int]] | None = None,
) -> FastAPI:
    """The REST app over `registry` and `policy`.

    `settings_dict` is served by /v1/config without any token or secret; `api_token` (None or ""
    disables it) guards POST /v1/policy/checkpoint; `ready()` decides /readyz (an exception counts
    as not ready). Checkpoints load only from inside `checkpoint_dir` (symbolic links resolved;
    a relative path is relative to it); None refuses every load. The app keeps its own
    Prometheus CollectorRegistry, so several apps can live in one process; `grpc_refused()`, when
    given, is the gRPC server's count of calls refused for their token, by reason (/metrics).
    """
    app = FastAPI(
        title="agentic-exec supervisor",
        version="1",
        description="Sessions, live execution quality, decisions and the agentic policy. See docs/rest_api.md.",
        responses={500: {"model": ErrorBody, "description": "A failure inside the supervisor (logged there)"}},
    )
    _install_error_handlers(app)
    config = public_settings(settings_dict)
    root = Path(checkpoint_dir).expanduser().resolve() if checkpoint_dir is not None else None
    require_token = _bearer_check(api_token)
    metrics = CollectorRegistry(auto_describe=False)
    metrics.register(SupervisorCollector(registry, policy, grpc_refused))

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def live_page() -> HTMLResponse:
        return HTMLResponse(LIVE_PAGE)

    @app.get("/healthz", response_model=Health, tags=["health"], summary="Liveness: the process answers")
    def healthz() -> Health:
        return Health(status="ok")

    @app.get(
        "/readyz",
        response_model=Health,
        tags=["health"],
        summary="Readiness: 200 when the supervisor takes sessions, else 503",
        responses={503: {"model": Health, "description": "Not ready yet"}},
    )
    def readyz() -> JSONResponse:
        try:
            is_ready = bool(ready())
        except Exception:  # a failing probe means "not ready", not a 500
            log.exception("readiness probe failed")
            is_ready = False
        body = Health(status="ready" if is_ready else "not ready")
        return JSONResponse(body.model_dump(), status_code=200 if is_ready else 503)

    @app.get("/v1/policy", response_model=PolicyInfo, tags=["policy"], summary="The agentic policy in use")
    def get_policy() -> PolicyInfo:
        return PolicyInfo(name=policy.name, version=policy.version, description=jsonable_encoder(policy.describe()))

    @app.post(
        "/v1/policy/checkpoint",
        response_model=CheckpointResponse,
        tags=["policy"],
        summary="Load a checkpoint file (on the supervisor's host) into the agentic policy",
        dependencies=[Depends(require_token)],
        responses={
            400: {"model": ErrorBody, "description": "The file cannot be read"},
            401: {"model": ErrorBody, "description": "Missing or wrong bearer token"},
            403: {"model": ErrorBody, "description": "The path is outside the checkpoint directory (or none is set)"},
            404: {
                "model": ErrorBody,
                "description": "No file at that path in the checkpoint directory (or a path no file system takes)",
            },
            422: {
                "model": ValidationErrorBody,
                "description": "Malformed body, or the file is not a valid checkpoint for this policy",
            },
        },
    )
    def load_checkpoint(body: CheckpointRequest) -> CheckpointResponse:
        # A plain (sync) handler: loading may take a while and runs in FastAPI's thread pool.
        if root is None:
            log.warning("refused checkpoint %r: no checkpoint directory configured", body.path)
            raise HTTPException(403, "checkpoint loading is disabled: the supervisor has no checkpoint_dir")
        try:
            path = (root / Path(body.path).expanduser()).resolve()
            inside = path.is_relative_to(root)
            is_file = inside and path.is_file()
        except (OSError, RuntimeError, ValueError) as e:  # name too long, unknown ~user, NUL byte
            # A well-formed request naming a file that cannot exist: not found, like any other.
            raise HTTPException(404, f"bad checkpoint path {body.path!r}: {e}") from e
        if not inside:
            # Logged: someone asked for a file outside the directory, by mistake or not.
            log.warning("refused checkpoint %r: outside the checkpoint directory %s", body.path, root)
            raise HTTPException(403, f"checkpoint path {body.path!r} is outside the checkpoint directory")
        if not is_file:
            raise HTTPException(404, f"no checkpoint file {body.path!r} in the checkpoint directory")
        previous = policy.version
        try:
            version = policy.load_checkpoint(str(path))
        except OSError as e:
            raise HTTPException(400, f"cannot read checkpoint {str(path)!r}: {e}") from e
        except ValueError as e:
            raise HTTPException(422, f"bad checkpoint {str(path)!r}: {e}") from e
        return CheckpointResponse(name=policy.name, version=version, previous_version=previous, path=str(path))

    @app.get("/v1/config", tags=["config"], summary="The supervisor's settings (never its token)")
    def get_config() -> dict[str, Any]:
        return config

    @app.get(
        "/v1/sessions",
        response_model=SessionList,
        tags=["sessions"],
        summary="Live sessions, in start order",
        responses={422: {"model": ValidationErrorBody, "description": "A malformed query parameter"}},
    )
    def list_sessions(
        include_finished: Annotated[
            bool, Query(description="Also the recently ended sessions the registry keeps (latest first)")
        ] = False,
    ) -> SessionList:
        sessions = [SessionSummary.model_validate(as_dict(s)) for s in registry.snapshots()]
        return SessionList(sessions=[s for s in sessions if include_finished or s.status == "live"])

    @app.get(
        "/v1/sessions/{episode_id:path}",
        response_model=SessionDetail,
        tags=["sessions"],
        summary="One session's quality series and decisions (live, else the latest ended one)",
        responses={
            404: {"model": ErrorBody, "description": "No session with that episode id"},
            422: {"model": ValidationErrorBody, "description": "A malformed path"},
        },
    )
    def get_session(episode_id: str) -> SessionDetail:
        snapshot = registry.snapshot(episode_id, detailed=True)
        if snapshot is None:
            raise HTTPException(404, f"no session with episode_id {episode_id!r}")
        return SessionDetail.model_validate(as_dict(snapshot))

    @app.get("/v1/stats", response_model=Stats, tags=["stats"], summary="Decision and session statistics")
    def get_stats() -> Stats:
        return Stats.model_validate(as_dict(registry.stats()))

    @app.get("/metrics", tags=["metrics"], summary="Prometheus metrics", response_class=Response)
    def get_metrics() -> Response:
        return Response(generate_latest(metrics), media_type=CONTENT_TYPE_LATEST)

    return app


def start_rest_server(
    settings: Any,
    registry: Registry,
    policy: Policy,
    ready: Callable[[], bool],
    grpc_refused: Callable[[], Mapping[str, int]] | None = None,
) -> RestServer:
    """The REST API for a supervisor, started on `settings.host`:`settings.rest_port` (0: a free
    port; read `.port`). `settings` is a pydantic model (SupervisorSettings) with `host`,
    `rest_port` and `api_token` (SecretStr, str or None; None: the deployment's
    AGENTIC_EXEC_API_TOKEN, if set); /v1/config serves its other fields."""
    token = settings.api_token
    token = token.get_secret_value() if hasattr(token, "get_secret_value") else token
    token = token or deployment_token()
    checkpoint_dir = getattr(settings, "checkpoint_dir", None)
    app = create_app(
        registry,
        policy,
        settings.model_dump(mode="json"),
        token,
        ready,
        checkpoint_dir=checkpoint_dir,
        grpc_refused=grpc_refused,
    )
    return RestServer(app, settings.host, settings.rest_port).start()


class RestServer:
    """Runs an ASGI app with uvicorn in a daemon thread.

    `start()` binds `host:port` itself (port 0 picks a free one), so `.port` is known once it
    returns and the server already accepts connections. `stop()` asks uvicorn to finish and waits
    for the thread. Uvicorn touches neither the process's logging nor its signal handlers.
    """

    def __init__(self, app: Any, host: str = "127.0.0.1", port: int = 0, startup_timeout: float = 10.0):
        self._app = app
        self._host = host
        self._requested_port = port
        self._startup_timeout = startup_timeout
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self.port: int | None = None

    @property
    def url(self) -> str:
        """Base URL, e.g. http://127.0.0.1:43121 (after start)."""
        host = f"[{self._host}]" if ":" in self._host else self._host
        return f"http://{host}:{self.port}"

    def start(self) -> RestServer:
        if self._thread is not None:
            raise RuntimeError("RestServer already started")
        family = socket.AF_INET6 if ":" in self._host else socket.AF_INET
        sock = socket.create_server((self._host, self._requested_port), family=family)
        self.port = sock.getsockname()[1]
        config = uvicorn.Config(
            self._app,
            log_config=None,  # leave the host process's logging alone
            access_log=False,
            lifespan="off",
            timeout_graceful_shutdown=2,
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._run, args=(sock,), name=f"rest:{self.port}", daemon=True)
        self._thread.start()
        self._wait_started()
        return self

    def _run(self, sock: socket.socket) -> None:
        try:
            self._server.run(sockets=[sock])
        except BaseException as e:  # reported by start(); a daemon thread has nowhere else to say it
            self._error = e
        finally:
            sock.close()

    def _wait_started(self) -> None:
        deadline = time.monotonic() + self._startup_timeout
        while not self._server.started and self._thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        if not self._server.started:
            self.stop()
            raise RuntimeError(f"REST server on {self._host}:{self.port} did not start") from self._error

    def stop(self, timeout: float = 5.0) -> None:
        """Stop serving; idempotent. Open keep-alive connections are closed."""
        if self._server is None or self._thread is None:
            return
        self._server.should_exit = True
        self._thread.join(timeout)
        if self._thread.is_alive():  # a client holding a request open: stop waiting for it
            self._server.force_exit = True
            self._thread.join(timeout)

    def __enter__(self) -> RestServer:
        return self.start() if self._thread is None else self

    def __exit__(self, *_: object) -> None:
        self.stop()
