"""The wire: one schema for HTTP and zenoh (docs/design.md, "The wire protocol").

`names` (routes, zenoh keys, media types, id patterns; it imports nothing), `errors`, `schema`
and `codec` are what clients import, and they need numpy, pydantic and orjson only.
`step_codec` (msgspec) decodes a step body into typed structs, `validation` checks it against
the served bundle's manifest and `openapi` describes the routes for it: the service's side of
the same contract, which reads service.bundle.
"""
