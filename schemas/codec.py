"""Bytes <-> messages, with a specific reason for every refusal.

Payloads are UTF-8 JSON of one schema, declared with zenoh encoding `application/json;{Schema}`
(or plain `application/json`, or nothing: zenoh's default `zenoh/bytes`). `decode` either returns
a validated, frozen message or raises `DecodeError(reason, detail)`; the reason is one
machine-readable word for the Rejection. Types are strict: an integer field takes a JSON integer
only (not "902", not 903.0), a string field a JSON string, a boolean true or false; a float field
takes any JSON number.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cache
from typing import Annotated, Any, TypeVar

from pydantic import Field, Json, TypeAdapter, ValidationError

from errxfer.schemas.messages import Message

M = TypeVar("M", bound=Message)

MAX_PAYLOAD_BYTES = 64 * 1024
MAX_BATCH_BYTES = 4 * 1024 * 1024  # RadarScan, CorrectedScan
PREFIX_CHARS = 256

_REASONS = {
    "json_invalid": "invalid_json",
    "json_type": "invalid_json",
    "missing": "missing_field",
    "extra_forbidden": "unknown_field",
    "finite_number": "not_finite",
    "greater_than": "out_of_range",
    "greater_than_equal": "out_of_range",
    "less_than": "out_of_range",
    "less_than_equal": "out_of_range",
    "string_pattern_mismatch": "bad_identifier",
    "string_too_long": "too_long",
    "model_type": "not_an_object",
}


class Refused(ValueError):
    """A message a service will not take, with a machine-readable reason for its Rejection."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class DecodeError(Refused):
    """A payload that is not a valid message of its key's schema."""


@cache
def _limit(model: type[Message]) -> int:
    """The largest payload of a schema: a scan's (with `plots`) or one message's."""
    return MAX_BATCH_BYTES if "plots" in model.model_fields else MAX_PAYLOAD_BYTES


def encode(message: Message) -> bytes:
    """The message's JSON, as `model_dump_json` writes it (UTF-8)."""
    return message.__pydantic_serializer__.to_json(message)


@cache
def encoding(model: type[Message]) -> str:
    """The zenoh encoding text of a schema: `application/json;{SchemaName}`."""
    return f"application/json;{model.__name__}"


DEFAULT_ENCODING = "zenoh/bytes"  # what a sender that declares no encoding sends


def decode(model: type[M], payload: bytes, encoding_text: str | None = None) -> M:
    """The message in payload; with `encoding_text` (a sample's, from the bus), refused unless
    it is JSON of this schema, plain JSON, or undeclared."""
    if encoding_text is not None and encoding_text not in (
        encoding(model),
        "application/json",
        DEFAULT_ENCODING,
    ):
        raise DecodeError(
            "wrong_encoding", f"encoding {encoding_text[:100]!r}, not {encoding(model)!r}"
        )
    limit = _limit(model)
    if len(payload) > limit:
        raise DecodeError("too_large", f"{len(payload)} bytes > {limit}")
    try:
        message = model.__pydantic_validator__.validate_json(payload, strict=True)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        loc = ".".join(str(p) for p in first["loc"])
        if first["loc"][:1] == ("schema_version",):
            reason = "unknown_schema_version"
        else:
            reason = _REASONS.get(first["type"], "schema")
            if reason == "schema" and first["type"].endswith(("_type", "_parsing")):
                reason = "wrong_type"
        more = f" (+{exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
        raise DecodeError(reason, f"{model.__name__}.{loc}: {first['msg']}{more}"[:500]) from None
    assert isinstance(message, model)
    return message


@cache
def _allowed(model: type[Message]) -> frozenset[str | None]:
    """The encodings a payload of the schema may declare (`decode`)."""
    return frozenset((encoding(model), "application/json", DEFAULT_ENCODING, None))


@cache
def _documents(model: type[Message]) -> Any:
    """The validator of a list of payloads, each one JSON document of the schema (pydantic's
    `Json`): each parsed and validated on its own, as `decode` does, in one call for all (the
    core's validator itself, as `decode` calls the model's); a payload that is not one is
    given back as it came (the union's second member, tried only after the first fails), so
    that it costs only itself."""
    document = Annotated[Json[model] | Any, Field(union_mode="left_to_right")]  # type: ignore[valid-type]
    return TypeAdapter(list[document]).validator


def decode_many(
    model: type[M], payloads: Sequence[bytes], encodings: Sequence[str | None]
) -> tuple[list[M], list[tuple[int, DecodeError]]]:
    """The messages of the payloads that decode, in order, and the index of each that does not
    with the DecodeError that `decode` raises for it. The payloads whose encoding and size pass
    are validated in one call, each as a document of its own (no payload reaches into the next,
    as a joined array would let it); each that fails is decoded alone for its reason, so that a
    bad payload costs itself, not its neighbours, and says what `decode` says."""
    allowed = _allowed(model)
    limit = _limit(model)
    n = len(payloads)
    if len(encodings) != n:
        raise ValueError(f"{n} payloads, {len(encodings)} encodings")
    if allowed.issuperset(encodings) and max(map(len, payloads), default=0) <= limit:
        batch = payloads if isinstance(payloads, list) else list(payloads)
        taken = _documents(model).validate_python(batch, strict=True)
    else:  # (one refused for its encoding or size is decoded alone: refused so)
        taken = [
            _documents(model).validate_python([p], strict=True)[0]
            if e in allowed and len(p) <= limit
            else p
            for p, e in zip(payloads, encodings, strict=True)
        ]
    if not n or set(map(type, taken)) == {model}:  # (the usual run, judged at once)
        return taken, []
    failed = [i for i, m in enumerate(taken) if type(m) is not model]
    out = [m for m in taken if type(m) is model]
    failures: list[tuple[int, DecodeError]] = []
    for i in failed:
        try:  # (a bug's: taken alone after all)
            out.insert(i - len(failures), decode(model, payloads[i], encodings[i]))
        except DecodeError as exc:
            failures.append((i, exc))
    return out, failures


def prefix(payload: bytes) -> str:
    """A bounded, printable start of a payload for a Rejection."""
    return payload[:PREFIX_CHARS].decode("utf-8", errors="replace")
