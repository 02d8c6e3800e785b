"""The wire's bodies: bytes to Python data and back, one strict parser per media type.

Every body, over HTTP or zenoh, goes through `decode_body`, which refuses (a ProtocolError, never
another exception) what the rest of the service could not carry through to an encoded response:
see its docstring for the rules and benchmarks/decode_cost.py for what they cost. orjson parses
and writes JSON (several times faster than the standard library on a step's arrays, which
matters on the event loop); msgpack carries the same data with raw bytes for arrays. A transport
without content types (zenoh) names the media type from the payload (`content_type_of`).
"""

from __future__ import annotations

import gc
import json
import math
import re
from array import array
from collections.abc import Callable, Mapping
from itertools import chain
from typing import Any

import numpy as np
import orjson

from service.wire.errors import ProtocolError
from service.wire.names import JSON_TYPE, MSGPACK_TYPE


def decode_body(body: bytes, content_type: str | None) -> Any:
    """Bytes to Python data with one strict parser per media type, or a ProtocolError.

    JSON is RFC 8259 UTF-8 parsed by orjson alone: what it refuses is refused (a byte-order
    mark, UTF-16/32, invalid UTF-8: 400), with NaN, Infinity and numbers that overflow a double
    named as the 422 non_finite, and integer literals too long for a double as a 422. msgpack is
    parsed by msgpack, ext types refused. Both then pass the same checks (`_check_tree`): depth
    at most MAX_DEPTH (400), at most MAX_ELEMENTS values (413), integers inside int64 and finite
    floats (422), no duplicate keys (400); so whatever is decoded can be validated, filtered,
    encoded and logged without a RecursionError, an OverflowError or a giant allocation.
    """
    if isinstance(body, bytearray | memoryview):
        body = bytes(body)
    kind = (content_type or JSON_TYPE).split(";")[0].strip().lower()
    if kind in (MSGPACK_TYPE, "application/x-msgpack"):
        data = _msgpack_loads(body)
        _check_tree(data, json_floats=False)
        return data
    if kind not in (JSON_TYPE, "text/json") and not kind.endswith("+json"):
        raise ProtocolError(415, "unsupported_media_type", f"content type {kind!r} is not accepted")
    return _json_loads(body)


MAX_DEPTH = 32
"""Nesting of objects and arrays; a step request needs 6 (an image as nested lists)."""
MAX_RANK = 8
"""Dimensions of one array, nested lists or the packed form's shape."""
MAX_ELEMENTS = 1 << 22
"""Values in one body (list items and object members), and elements of one packed array."""
INT64_MIN, INT64_MAX = -(1 << 63), (1 << 63) - 1
_BIG = 2.0**63
_LIST = frozenset([list])
_CONTAINERS = frozenset([list, dict])
_CHECKED = frozenset([int, float])
_INERT = frozenset([str, bytes, bool, type(None)])
"""Leaves with nothing to check."""
_GC_PAUSE_BYTES = 1 << 18
_BOMS = (b"\xef\xbb\xbf", b"\xfe\xff", b"\xff\xfe", b"\x00\x00\xfe\xff")
_NUMBER_TOKEN = re.compile(r"-?[0-9]+(\.[0-9]*)?([eE][-+]?[0-9]*)?")


def _json_loads(body: bytes | str) -> Any:
    raw = body.encode() if isinstance(body, str) else body
    if raw.startswith(_BOMS) or b"\x00" in raw[:4]:
        raise ProtocolError(400, "malformed_body", "the body is not UTF-8 JSON (RFC 8259 section "
                            "8.1: no byte-order mark, no UTF-16 or UTF-32)")
    try:
        data = _without_gc(lambda: orjson.loads(raw), len(raw))
    except orjson.JSONDecodeError as e:
        raise _json_refusal(e) from None
    members, big_floats = _check_tree(data, json_floats=True)
    # Every member's key is followed by one ':' outside strings, and orjson keeps one member of
    # each duplicate key: so as many ':' bytes as members means no duplicate. More ':' bytes
    # (a duplicate, or a ':' inside a string) or a float beyond int64 (maybe an integer literal
    # orjson rounded) send the body to the exact check.
    if _colons(raw) != members or big_floats:
        _exact_json_check(raw)
    return data


def _without_gc(parse: Callable[[], Any], size: int) -> Any:
    """Run a parser of a large body with cyclic garbage collection off: the tree it builds has
    no cycles, and else the collector rescans the growing tree every 700 new containers, which
    makes a large body's parse several times slower. Small bodies (every real request) skip the
    switch, which costs more than it saves there. Restores the previous state; another thread's
    pause overlapping this one at worst re-enables collection early."""
    if size < _GC_PAUSE_BYTES or not gc.isenabled():
        return parse()
    gc.disable()
    try:
        return parse()
    finally:
        gc.enable()


def _colons(raw: bytes) -> int:
    """':' bytes in the body; numpy counts them faster than bytes.count (one byte a cycle)."""
    return int(np.count_nonzero(np.frombuffer(raw, dtype=np.uint8) == 0x3A))


def _json_refusal(e: orjson.JSONDecodeError) -> ProtocolError:
    """orjson's refusal as the service's: the literal at the error names the 422s."""
    msg, doc, pos = str(e), e.doc if isinstance(e.doc, str) else "", e.pos
    if msg.startswith("depth limit exceeded"):
        return ProtocolError(400, "too_deep", f"nesting deeper than {MAX_DEPTH} levels")
    if msg.startswith("number is infinity"):
        m = _NUMBER_TOKEN.match(doc, pos)
        token = m.group(0) if m else ""
        if m and not m.group(1) and not m.group(2):
            return ProtocolError(422, "invalid_request",
                                 f"integer of {len(token.lstrip('-'))} digits is outside int64")
        return ProtocolError(422, "non_finite", f"{token[:40] or 'a number'} overflows a double")
    if doc.startswith(("NaN", "Infinity"), pos):
        name = "NaN" if doc.startswith("NaN", pos) else "Infinity"
        return ProtocolError(422, "non_finite", f"{name} is not a number this service accepts")
    return ProtocolError(400, "malformed_body", f"body is not valid JSON (RFC 8259, UTF-8): {msg}")


def _exact_json_check(raw: bytes) -> None:
    """The slow path, for a body orjson accepted and `_check_tree` bounded: reparse with exact
    integers and every member seen, refuse duplicate keys and integers outside int64. The stdlib
    parser only refuses here; what it would accept beyond orjson never gets this far."""
    try:
        exact = json.loads(raw, object_pairs_hook=_unique_pairs)
    except ProtocolError:
        raise
    except (ValueError, RecursionError) as e:  # cannot happen for a body orjson accepted
        raise ProtocolError(400, "malformed_body", f"body is not valid JSON: {e}") from None
    _check_tree(exact, json_floats=False)


def _unique_pairs(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    d = dict(pairs)
    if len(d) != len(pairs):
        seen: set[Any] = set()
        for k, _ in pairs:
            if k in seen:
                raise ProtocolError(400, "duplicate_key",
                                    f"key {str(k)[:64]!r} appears more than once")
            seen.add(k)
    return d


def _refuse_ext(code: int, data: bytes) -> Any:
    raise ProtocolError(400, "malformed_body", f"msgpack extension type {code} is not accepted")


def _msgpack_loads(body: bytes) -> Any:
    import msgpack

    try:
        # lengths are bounded by the body's (msgpack's default): no header allocates more
        return _without_gc(lambda: msgpack.unpackb(
            body, raw=False, strict_map_key=True, object_pairs_hook=_unique_pairs,
            ext_hook=_refuse_ext), len(body))
    except ProtocolError:
        raise
    except msgpack.StackError:
        raise ProtocolError(400, "too_deep", f"nesting deeper than {MAX_DEPTH} levels") from None
    except Exception as e:  # msgpack raises several unrelated types
        raise ProtocolError(400, "malformed_body", f"body is not valid msgpack: {e}") from None


def _check_tree(root: Any, *, json_floats: bool, depth: int = 1) -> tuple[int, bool]:
    """Bound what a parser built, iteratively (no recursion to exhaust): depth, value count,
    int64 range, finite floats, known leaf types. Returns the number of object members and
    whether a float beyond int64 was seen (json_floats: orjson turns integer literals beyond
    64 bits into floats, so such a float may have been an integer). `depth`: the root's, for
    a part of a body (service/wire/step_codec.py)."""
    members = values = 0
    big = False
    t = type(root)
    if t is not dict and t is not list:
        return 0, _check_leaf(root, t, None, json_floats)
    stack: list[tuple[Any, int, str | None]] = [(root, depth, None)]
    while stack:
        node, depth, field = stack.pop()
        if depth > MAX_DEPTH:
            raise ProtocolError(400, "too_deep", f"nesting deeper than {MAX_DEPTH} levels", field)
        n = len(node)
        if type(node) is dict:
            members += n
            if n > 64:  # not a request's object: its values as one list, counted there
                stack.append((list(node.values()), depth, field))
                continue
            values += n
            if values > MAX_ELEMENTS:
                raise ProtocolError(413, "too_large", f"more than {MAX_ELEMENTS} values", field)
            for k, v in node.items():
                t = type(v)
                if t is dict or t is list:
                    stack.append((v, depth + 1, _child(field, k, depth)))
                elif t not in _INERT:
                    big |= _check_leaf(v, t, _child(field, k, depth), json_floats)
            continue
        values += n
        if values > MAX_ELEMENTS:
            raise ProtocolError(413, "too_large", f"more than {MAX_ELEMENTS} values", field)
        if _plain_numbers(node):
            continue
        # A list's items by kind, each kind at once: its nested lists flattened into one node
        # (a 64x64x3 image is 3 steps), its objects' values likewise, its numbers checked
        # together, so a body of a million small items costs a few C passes, not a million
        # trips round this loop.
        kinds = set(map(type, node))
        if list in kinds:
            lists = node if kinds == _LIST else [v for v in node if type(v) is list]
            stack.append((list(chain.from_iterable(lists)), depth + 1, field))
        if dict in kinds:
            dicts = [v for v in node if type(v) is dict]
            if depth + 1 > MAX_DEPTH:
                raise ProtocolError(400, "too_deep", f"nesting deeper than {MAX_DEPTH} levels",
                                    field)
            m = sum(map(len, dicts))
            members += m
            if m:
                # the objects' members, one node at the objects' depth; values counts them
                stack.append((list(chain.from_iterable(map(dict.values, dicts))), depth + 1,
                              field))
        if kinds & _CHECKED:
            nums = [v for v in node if type(v) in _CHECKED]
            if not _plain_numbers(nums):
                for v in nums:
                    big |= _check_leaf(v, type(v), field, json_floats)
        for t in kinds - _CHECKED - _INERT - _CONTAINERS:
            _check_leaf(None, t, field, json_floats)  # refuses the unknown type
    return members, big


def _child(field: str | None, key: Any, depth: int) -> str | None:
    """The field an error names, as pydantic would: `t`, `observation.state`."""
    if field is None:
        return str(key)
    return f"{field}.{key}" if depth == 2 else field


def _plain_numbers(node: list[Any]) -> bool:
    """A list of numbers, finite and inside int64, checked at C speed, since an image as nested
    lists is 10^4 numbers: `bytes` takes only ints in [0, 255], `array('q')` only ints inside
    int64, `array('d')` only numbers, then numpy bounds them; a short list (an action, a shape)
    is quicker in a plain loop. False sends the list item by item (which finds what is wrong)."""
    if len(node) <= 32:
        for x in node:
            t = type(x)
            if t is int:
                if not INT64_MIN < x < INT64_MAX:
                    return False
            elif t is not float or not -_BIG < x < _BIG:  # False for NaN and infinities too
                return False
        return True
    try:
        bytes(node)  # ints in [0, 255]: an image, quicker than array('q')
        return True
    except (TypeError, ValueError):
        pass
    try:
        array("q", node)
        return True
    except OverflowError:
        return False
    except TypeError:
        pass  # floats, or not numbers
    try:
        a = np.frombuffer(array("d", node), dtype=np.float64)
    except (TypeError, OverflowError):
        return False
    return bool((np.abs(a) < _BIG).all())  # False for NaN and infinities too


def _check_leaf(v: Any, t: type, field: str | None, json_floats: bool) -> bool:
    if t is int:
        if not INT64_MIN <= v <= INT64_MAX:
            shown = str(v) if v.bit_length() <= 128 else f"of {v.bit_length()} bits"
            raise ProtocolError(422, "invalid_request", f"integer {shown} is outside int64", field)
        return False
    if t is float:
        if not math.isfinite(v):
            raise ProtocolError(422, "non_finite", "NaN or infinity", field)
        return json_floats and abs(v) >= _BIG
    if t not in _INERT:
        raise ProtocolError(400, "malformed_body", f"values of type {t.__name__} are not "
                            "accepted", field)
    return False


_SNIFFED = ("", "zenoh/bytes", "zenoh/string", "text/plain", "application/octet-stream")
_MSGPACK_MAPS = frozenset([*range(0x80, 0x90), 0xDE, 0xDF])


def default_deadline(body: bytes) -> bool:
    """A step body that names no deadline of its own, so admission can decide it on the
    default deadline before the parse (a false "no" only costs a parse: the bytes may be
    anywhere, an image's included)."""
    return b"deadline_ms" not in body


def content_type_of(encoding: str | None, payload: bytes) -> str:
    """JSON or msgpack for a transport without content types (zenoh): the encoding if it names
    one, else the payload's first byte (a msgpack map marker means msgpack, anything else JSON,
    so that a JSON array gets JSON's 422 like over HTTP). Other named encodings are a 415."""
    kind = (encoding or "").split(";")[0].strip().lower()
    if kind in (MSGPACK_TYPE, "application/x-msgpack"):
        return MSGPACK_TYPE
    if kind in (JSON_TYPE, "text/json") or kind.endswith("+json"):
        return JSON_TYPE
    if kind in _SNIFFED:
        return MSGPACK_TYPE if payload[:1] and payload[0] in _MSGPACK_MAPS else JSON_TYPE
    raise ProtocolError(415, "unsupported_media_type", f"encoding {kind!r} is not accepted")


def encode_body(data: Any, content_type: str = JSON_TYPE) -> bytes:
    if content_type.startswith(MSGPACK_TYPE):
        import msgpack

        return msgpack.packb(data, use_bin_type=True)
    _require_finite(data)
    return orjson.dumps(data)


def _require_finite(data: Any) -> None:
    """orjson writes NaN and infinities as null; JSON has no such numbers, so refuse them as
    json.dumps(allow_nan=False) does rather than send a silent null."""
    if isinstance(data, float):
        if not math.isfinite(data):
            raise ValueError(f"out of range float value {data!r} is not JSON compliant")
    elif isinstance(data, Mapping):
        for v in data.values():
            _require_finite(v)
    elif isinstance(data, list | tuple):
        for v in data:
            _require_finite(v)
