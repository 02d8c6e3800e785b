"""The OpenAPI document as the step's contract, generated from the loaded bundle.

FastAPI describes the routes; this module fills in what only the bundle knows and what the
hand-written step handler does: every observation input with its shape, dtype and range (as a
nested list of numbers, or the `{dtype, shape, data}` form), the action bounds component by
component, the filters this bundle can run, the episode id pattern, both media types (JSON and
msgpack), every error response with its body (and Retry-After on 503), and the bearer scheme when
the service has a token. A client generator or a fuzzer (schemathesis runs in the test suite) can
then produce valid steps from the document alone. The request's part is written here, from the
bundle, with the constants of the structs that decode it (service/wire/step_codec.py), not
generated from them: they know nothing of a bundle's inputs and bounds.
"""

from __future__ import annotations

import math
from typing import Any

from service.bundle.manifest import Manifest
from service.wire.codec import INT64_MAX
from service.wire.names import (
    EPISODE_ID_PATTERN,
    HEALTH_PREFIX,
    JSON_TYPE,
    MSGPACK_TYPE,
    ROUTE_EPISODE,
    ROUTE_EPISODE_END,
    ROUTE_IMAGINATION,
    ROUTE_METRICS,
    ROUTE_MODEL,
    ROUTE_READY,
    ROUTE_STEP,
)
from service.wire.schema import (
    EPISODE_SECRET_PATTERN,
    MAX_DEADLINE_MS,
    MAX_OBS_AGE,
    MIN_DEADLINE_MS,
    OWNER_PATTERN,
    StepResponse,
)

ERROR_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["error"],
    "additionalProperties": False,
    "properties": {"error": {
        "type": "object",
        "required": ["code", "message", "field"],
        "additionalProperties": False,
        "properties": {
            "code": {"type": "string", "description": "machine-readable, e.g. stale_step"},
            "message": {"type": "string"},
            "field": {"type": ["string", "null"], "description": "the request field at fault"},
        },
    }},
}
STEP_ERRORS = {
    "400": "malformed body: not UTF-8 JSON or msgpack (malformed_body), a key twice "
           "(duplicate_key), nested too deep (too_deep)",
    "408": "the body did not arrive within the body timeout",
    "403": "the episode belongs to another client (another token's, not_your_episode), or its "
           "episode_secret is missing or wrong (wrong_secret)",
    "409": "t is behind the episode's last step, or a filter other than the episode's",
    "413": "the body is larger than this bundle's largest valid step, or holds too many values "
           "(too_large)",
    "415": "a content type other than JSON or msgpack",
    "422": "a field does not match the bundle (name, shape, dtype, range, bounds, filter), a "
           "number outside int64 or not finite (invalid_request, non_finite), an obs_age past "
           "the service's maximum (obs_too_old)",
    "503": "overloaded (the step would miss its deadline), or too many live episodes (in all, "
           "or of this token's client)",
}
EPISODE_ERRORS = {"403": "another client's episode, or its secret is missing or wrong "
                         "(X-Episode-Secret)",
                  "404": "no live episode with this id",
                  "422": "the id does not match the episode id pattern"}


def _nested(shape: list[int], item: dict[str, Any]) -> dict[str, Any]:
    if not shape:
        return item
    return {"type": "array", "minItems": shape[0], "maxItems": shape[0],
            "items": _nested(shape[1:], item)}


def _number(low: float | None, high: float | None, integer: bool = False) -> dict[str, Any]:
    s: dict[str, Any] = {"type": "integer" if integer else "number"}
    if low is not None:
        s["minimum"] = low
    if high is not None:
        s["maximum"] = high
    return s


def base64_pattern(n: int) -> str:
    """Standard base64 of exactly n bytes (with its padding)."""
    full, rest = divmod(n, 3)
    tail = {0: "", 1: "[A-Za-z0-9+/]{2}==", 2: "[A-Za-z0-9+/]{3}="}[rest]
    return f"^[A-Za-z0-9+/]{{{4 * full}}}{tail}$"


def observation_schema(manifest: Manifest) -> dict[str, Any]:
    props = {}
    for o in manifest.observation:
        image = o.dtype == "uint8"
        item = _number(0 if image else o.low, 255 if image else o.high, integer=image)
        size = math.prod(o.shape)
        encoded = [{
            "type": "object",
            "required": ["dtype", "shape", "data"],
            "additionalProperties": False,
            "properties": {
                "dtype": {"const": dtype},
                "shape": {"const": o.shape},
                "data": {"type": "string", "contentEncoding": "base64",
                         "pattern": base64_pattern(size * width),
                         "description": f"{size} little-endian {dtype}, base64 in JSON "
                                        "(raw bytes in msgpack)"},
            },
        } for dtype, width in ((("uint8", 1),) if image else (("float32", 4), ("float64", 8)))]
        props[o.name] = {
            "description": f"{o.dtype} {o.shape}" + (
                f" in [{o.low}, {o.high}]" if o.low is not None or o.high is not None else ""),
            "oneOf": [_nested(o.shape, item), *encoded],
        }
    return {"type": "object", "required": list(props), "additionalProperties": False,
            "properties": props}


def action_schema(manifest: Manifest, description: str) -> dict[str, Any]:
    a = manifest.action
    if len(a.shape) == 1:
        return {"type": "array", "description": description, "minItems": a.shape[0],
                "maxItems": a.shape[0], "items": False,
                "prefixItems": [_number(lo, hi) for lo, hi in zip(a.low, a.high, strict=True)]}
    return {**_nested(a.shape, _number(min(a.low), max(a.high))), "description": description}


def step_request_schema(manifest: Manifest, filters: list[str],
                        max_obs_age: int = MAX_OBS_AGE) -> dict[str, Any]:
    return {
        "type": "object",
        "title": "StepRequest",
        "required": ["episode_id", "t", "observation", "nominal_action"],
        "additionalProperties": False,
        "properties": {
            "episode_id": {"type": "string", "pattern": EPISODE_ID_PATTERN,
                           "description": "client-chosen, one per robot run"},
            "t": {"type": "integer", "minimum": 0, "maximum": INT64_MAX,
                  "description": "last + 1 steps; last repeats the stored answer; a jump is a "
                                 "gap (re-anchor); an unknown episode with t > 0 restarts"},
            "observation": observation_schema(manifest),
            "nominal_action": action_schema(manifest, "the controller's action"),
            "executed_action": {"oneOf": [
                action_schema(manifest, "what the robot really did at t - 1"),
                {"type": "null"}]},
            "obs_age": {"oneOf": [
                {"type": "integer", "minimum": 0, "maximum": max_obs_age},
                {"type": "null"}],
                "description": "steps since the observation was taken (it is of step "
                               "t - obs_age): the belief is rolled forward from there through "
                               "the actions executed since; null or 0: of step t"},
            "filter": {"oneOf": [{"enum": filters}, {"type": "null"}],
                       "description": "honoured when the episode starts"},
            "episode_secret": {"oneOf": [
                {"type": "string", "pattern": EPISODE_SECRET_PATTERN}, {"type": "null"}],
                "description": "on the first step, binds the episode to its robot: later steps "
                               "and GET/end must present it"},
            "deadline_ms": {"oneOf": [
                {"type": "number", "minimum": MIN_DEADLINE_MS, "maximum": MAX_DEADLINE_MS},
                {"type": "null"}],
                "description": "refused at once (503 overloaded) if it cannot be met"},
            "fence": {"oneOf": [{
                "type": "object", "required": ["owner", "epoch"], "additionalProperties": False,
                "properties": {"owner": {"type": "string", "pattern": OWNER_PATTERN},
                               "epoch": {"type": "integer", "minimum": 0,
                                         "maximum": INT64_MAX}}}, {"type": "null"}],
                "description": "the owner and epoch of the last answer the robot accepted "
                               "(docs/deploy.md, Fencing)"},
        },
    }


def _errors(codes: dict[str, str]) -> dict[str, Any]:
    out = {}
    for code, why in codes.items():
        r: dict[str, Any] = {"description": why,
                             "content": {JSON_TYPE: {"schema": {"$ref":
                                                                "#/components/schemas/Error"}}}}
        if code == "503":
            r["headers"] = {"Retry-After": {"schema": {"type": "integer", "minimum": 1},
                                            "description": "seconds before trying again"}}
        out[code] = r
    return out


def complete(schema: dict[str, Any], manifest: Manifest, filters: list[str],
             token: bool, max_obs_age: int = MAX_OBS_AGE) -> dict[str, Any]:
    """Fill FastAPI's generated document in with the bundle's contract (mutates and returns)."""
    comps = schema.setdefault("components", {}).setdefault("schemas", {})
    comps["StepRequest"] = step_request_schema(manifest, filters, max_obs_age)
    comps["Error"] = ERROR_SCHEMA
    resp = StepResponse.model_json_schema(ref_template="#/components/schemas/{model}")
    comps.update(resp.pop("$defs", {}))
    comps["StepResponse"] = resp
    ref = {"$ref": "#/components/schemas/StepRequest"}
    auth = {"401": "no valid bearer token"} if token else {}
    paths = schema["paths"]
    step = paths[ROUTE_STEP]["post"]
    step["requestBody"] = {"required": True,
                           "content": {JSON_TYPE: {"schema": ref}, MSGPACK_TYPE: {"schema": ref}}}
    ok = {"$ref": "#/components/schemas/StepResponse"}
    step["responses"] = {"200": {"description": "the filtered action and its diagnostics",
                                 "content": {JSON_TYPE: {"schema": ok},
                                             MSGPACK_TYPE: {"schema": ok}}},
                         **_errors({**STEP_ERRORS, **auth})}
    step["summary"] = f"One control step of an episode (bundle {manifest.name} {manifest.version})"
    for route, extra in ((ROUTE_EPISODE, {}), (ROUTE_EPISODE_END, {}),
                         (ROUTE_IMAGINATION, {"409": "the episode has no step yet"})):
        for op in paths[route].values():
            for p in op.get("parameters", []):
                if p.get("name") == "episode_id":
                    p["schema"] = {"type": "string", "pattern": EPISODE_ID_PATTERN}
            op["responses"].pop("422", None)
            op["responses"].update(_errors({**EPISODE_ERRORS, **extra, **auth}))
    for route in (ROUTE_MODEL, ROUTE_METRICS):
        for op in paths[route].values():
            op["responses"].update(_errors(auth))
    paths[ROUTE_METRICS]["get"]["responses"]["200"] = {
        "description": "Prometheus text exposition",
        "content": {"text/plain": {"schema": {"type": "string"}}}}
    paths[ROUTE_READY]["get"]["responses"].update(
        _errors({"503": "not ready: warming up, or saturated"}))
    if token:
        schema.setdefault("components", {})["securitySchemes"] = {
            "bearer": {"type": "http", "scheme": "bearer",
                       "description": "the service's --token-file; not needed on /health/*"}}
        for route, ops in paths.items():
            if not route.startswith(HEALTH_PREFIX):
                for op in ops.values():
                    op["security"] = [{"bearer": []}]
    return schema
