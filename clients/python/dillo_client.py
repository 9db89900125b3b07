"""A client of `dillo serve`, the DILLO steering service (Python standard library only).

    pip install clients/python                # or copy dillo_client.py next to your code
    from dillo_client import DilloClient
    client = DilloClient("http://127.0.0.1:8090")
    info = client.info()                      # latent_dim, chunk_dim, k, action_dim, tasks, ...
    answer = client.evaluate(latent, candidates, deadline_ms=50)
    chunk = candidates[answer["selected"]]    # always set, also after a fallback or a missed deadline

`latent` is a sequence of D_z floats; `candidates` a sequence of N chunks, each k*action_dim floats
(flat) or k rows of action_dim floats. NumPy arrays are accepted (anything with `.tolist()`).

Errors are typed, all subclasses of `DilloError` (message, HTTP status, the field at fault, the
service's request id): `DilloInvalidRequest` (400, 404, 405, 413, 422: fix the request),
`DilloUnauthorized` (401: a missing or wrong token), `DilloRateLimited` (429, with `retry_after`
in seconds), `DilloTimeout` (the client's timeout, or a 408), `DilloUnavailable` (503, or the
service cannot be reached), `DilloServerError` (500: the judge failed on this request). A service
started with a bearer token (`dillo serve --token-file`) needs `DilloClient(url, token=...)`.
"""
import json
import math
import socket
import urllib.error
import urllib.request

__all__ = [
    "DilloClient",
    "DilloError",
    "DilloInvalidRequest",
    "DilloUnauthorized",
    "DilloRateLimited",
    "DilloTimeout",
    "DilloUnavailable",
    "DilloServerError",
]


class DilloError(Exception):
    """The service refused a request (status >= 400) or could not be reached (status None)."""

    def __init__(self, message, status=None, param=None, request_id=None):
        super().__init__(message if status is None else f"HTTP {status}: {message}")
        self.message = message
        self.status = status
        self.param = param
        self.request_id = request_id


class DilloInvalidRequest(DilloError):
    """The request itself is wrong (a bad field, out of range, too large, unknown endpoint)."""


class DilloUnauthorized(DilloError):
    """The service wants a bearer token, and this one is missing or wrong."""


class DilloRateLimited(DilloError):
    """Too many requests (this client's rate, or a full queue); `retry_after` is in seconds."""

    def __init__(self, message, status=None, param=None, request_id=None, retry_after=None):
        super().__init__(message, status, param, request_id)
        self.retry_after = retry_after


class DilloTimeout(DilloError):
    """The service did not answer within the client's timeout (or timed out reading the body)."""


class DilloUnavailable(DilloError):
    """The service cannot be reached, or is shutting down."""


class DilloServerError(DilloError):
    """The service failed on this request (its request id helps to find it in the access log)."""


def _error_for(status, message, param, request_id, retry_after):
    """The typed exception of an HTTP error status."""
    if status == 429:
        return DilloRateLimited(message, status, param, request_id, retry_after)
    kind = {401: DilloUnauthorized, 408: DilloTimeout, 503: DilloUnavailable}.get(status)
    if kind is None:
        kind = DilloServerError if status >= 500 else DilloInvalidRequest
    return kind(message, status, param, request_id)


def _plain(x):
    """Nested lists of floats from lists, tuples or NumPy arrays; refuses NaN/inf before sending."""
    if hasattr(x, "tolist"):
        x = x.tolist()
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    v = float(x)
    if not math.isfinite(v):
        raise DilloError(f"non-finite value {v} (every value must be finite)")
    return v


class DilloClient:
    """A blocking client; one instance may be used from one thread at a time."""

    def __init__(self, base_url="http://127.0.0.1:8090", timeout=30.0, token=None):
        if not base_url.startswith(("http://", "https://")):
            raise DilloError(f"base URL {base_url!r} must start with http:// or https://")
        if not (isinstance(timeout, (int, float)) and math.isfinite(timeout) and timeout > 0):
            raise DilloError(f"timeout {timeout!r} must be a finite number of seconds > 0")
        if token is not None and (not token.strip() or any(ch.isspace() for ch in token.strip())):
            raise DilloError("the token is empty or holds whitespace")
        self.base_url = base_url.rstrip("/")
        self.timeout = timeout
        self.token = None if token is None else token.strip()

    def _call(self, method, path, body=None):
        data = None if body is None else json.dumps(body, allow_nan=False).encode()
        headers = {"Content-Type": "application/json"} if data is not None else {}
        if self.token is not None:
            headers["Authorization"] = f"Bearer {self.token}"
        req = urllib.request.Request(self.base_url + path, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                return json.loads(resp.read())
        except (TimeoutError, socket.timeout):
            raise DilloTimeout(f"{self.base_url}{path}: no answer within {self.timeout} s") from None
        except urllib.error.HTTPError as e:
            raw = e.read()
            retry = e.headers.get("Retry-After")
            retry = float(retry) if retry and retry.replace(".", "", 1).isdigit() else None
            try:
                err = json.loads(raw)["error"]
                message, param, rid = err.get("message", ""), err.get("param"), err.get("request_id")
            except (ValueError, KeyError, TypeError):
                message, param, rid = raw.decode(errors="replace"), None, None
            rid = rid or e.headers.get("x-request-id")
            raise _error_for(e.code, message, param, rid, retry) from None
        except urllib.error.URLError as e:
            if isinstance(e.reason, (TimeoutError, socket.timeout)):
                raise DilloTimeout(f"{self.base_url}{path}: no answer within {self.timeout} s") from None
            raise DilloUnavailable(f"cannot reach {self.base_url}: {e.reason}") from None

    def health(self):
        """`GET /v1/health`: status, uptime, queue lengths, counters."""
        return self._call("GET", "/v1/health")

    def info(self):
        """`GET /v1/info`: the student's dimensions, tasks, defaults and limits."""
        return self._call("GET", "/v1/info")

    def evaluate(self, latent, candidates, task=None, descriptions=None, deadline_ms=None,
                 selection=None, fallback=None, threshold=None):
        """`POST /v1/evaluate`: a verdict per candidate and the candidate to execute.

        descriptions: "none" | "selected" | "all"; selection: "first-positive" | "max-p-positive";
        fallback: "first-candidate" | "last-refused" | "highest-p". Options left as None take the
        service's defaults (see `info()["defaults"]`).
        """
        body = {"latent": _plain(latent), "candidates": _plain(candidates)}
        if task is not None:
            body["task"] = task
        options = {k: v for k, v in [("descriptions", descriptions), ("deadline_ms", deadline_ms),
                                     ("selection", selection), ("fallback", fallback),
                                     ("threshold", threshold)] if v is not None}
        if options:
            body["options"] = options
        return self._call("POST", "/v1/evaluate", body)
