"""Columnar scans: a scan's plots as one array per field, in JSON or Apache Arrow IPC.

One source for each columnar message: the per-plot model (`RadarPlot`, `CorrectedPlot`). Every
field of it but `schema_version`, `sensor_id` and `scan` becomes a column of the same name, with
the field's own type, bounds, pattern and description (`spec`); from that one list come

- the pydantic model (`RadarScanColumns`, `CorrectedScanColumns`, `schema_version` 2, which tells
  them from the row-wise `RadarScan`, version 1), whose JSON Schema is written by `errxfer schema`;
- the Arrow schema (`arrow_schema`), written beside it as `schemas/arrow/{Name}.arrow` (an IPC
  schema message: `pyarrow.ipc.read_schema`); each message's schema metadata adds its
  `sensor_id` and `scan`;
- the vectorised validation (`Columns.checked`): ranges, finiteness, identifiers and repeated
  plot ids judged as array operations, with the per-plot reasons the row model gives
  (`out_of_range`, `not_finite`, `bad_identifier`, `missing_field`, `wrong_type`, `duplicate`).

A bad row is refused alone, with its reason; the good rows of its scan go on. A column that a
2-D radar has not (elevation) is left out or null; a per-plot optional value (a target label, an
altitude) is null where absent. A `CorrectedPlot`'s covariance is the column `covariance`, each
row the matrix row-major (4 or 9 numbers).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from types import NoneType, UnionType
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import annotated_types as at
import numpy as np
import pyarrow as pa
import pydantic_core
from pydantic import Field, StringConstraints, TypeAdapter, ValidationError, create_model
from pydantic.fields import FieldInfo

from errxfer.schemas import codec
from errxfer.schemas.codec import DecodeError
from errxfer.schemas.messages import (
    SCHEMA_VERSION,
    CorrectedPlot,
    CorrectedScan,
    Count,
    Identifier,
    Message,
    RadarPlot,
    RadarScan,
)

COLUMNAR_VERSION: Literal[2] = 2
ARROW_ENCODING = "application/vnd.apache.arrow.stream"
MAX_ROWS = 10_000
SCALARS = ("sensor_id", "scan")
Kind = Literal["float", "int", "str", "matrix"]
_IDENTIFIER = TypeAdapter(Identifier)
_COUNT = TypeAdapter(Count)
assert SCHEMA_VERSION != COLUMNAR_VERSION


@dataclass(frozen=True)
class Column:
    """One column: a per-plot field's type and constraints. `nullable`: a row may lack it;
    `whole`: the column may be left out (all rows lack it: a 2-D radar's elevation)."""

    name: str
    kind: Kind
    nullable: bool
    annotation: Any
    description: str | None = None
    ge: float = -math.inf
    gt: float = -math.inf
    le: float = math.inf
    lt: float = math.inf
    pattern: str | None = None
    choices: tuple[str, ...] | None = None
    max_length: int | None = None

    @property
    def bounded(self) -> bool:
        return (self.ge, self.gt, self.le, self.lt) != (-math.inf, -math.inf, math.inf, math.inf)

    def arrow_type(self) -> pa.DataType:
        return {
            "float": pa.float64(),
            "int": pa.int64(),
            "str": pa.string(),
            "matrix": pa.list_(pa.float64()),
        }[self.kind]


def _walk(tp: Any, found: dict[str, Any]) -> Any:
    """The base type of an annotation, and (into `found`) every constraint on the way."""
    origin = get_origin(tp)
    if origin is Annotated:
        base, *meta = get_args(tp)
        for m in meta:
            _collect(m, found)
        return _walk(base, found)
    if origin in (Union, UnionType):
        args = [a for a in get_args(tp) if a is not NoneType]
        if len(args) < len(get_args(tp)):
            found["nullable"] = True
        if all(get_origin(a) is tuple for a in args):
            return tuple
        (only,) = args
        return _walk(only, found)
    if origin is Literal:
        found["choices"] = tuple(get_args(tp))
        return str
    if origin is tuple:
        return tuple
    return tp


def _collect(m: Any, found: dict[str, Any]) -> None:
    if isinstance(m, FieldInfo):
        for inner in m.metadata:
            _collect(inner, found)
        if m.description and "description" not in found:
            found["description"] = m.description
    elif isinstance(m, StringConstraints):
        if m.pattern is not None:
            found["pattern"] = m.pattern
        if m.max_length is not None:
            found["max_length"] = m.max_length
    elif isinstance(m, at.MaxLen):
        found["max_length"] = m.max_length
    elif isinstance(m, at.Ge | at.Gt | at.Le | at.Lt):
        name = type(m).__name__.lower()
        found[name] = float(getattr(m, name))


_KINDS: dict[Any, Kind] = {float: "float", int: "int", str: "str", tuple: "matrix"}


@cache
def spec(row: type[Message]) -> tuple[Column, ...]:
    """The columns of a row model's columnar form, in the model's field order."""
    out = []
    for name, info in row.model_fields.items():
        if name in ("schema_version", *SCALARS):
            continue
        found: dict[str, Any] = {"nullable": False}
        for m in info.metadata:
            _collect(m, found)
        base = _walk(info.annotation, found)
        kind = _KINDS[base]
        description = info.description or found.pop("description", None)
        found.pop("description", None)
        out.append(Column(name, kind, annotation=info.annotation, description=description, **found))
    return tuple(out)


def _model(row: type[Message], name: str, doc: str) -> type[Message]:
    fields: dict[str, Any] = {
        "schema_version": (
            Literal[2],
            Field(default=COLUMNAR_VERSION, description="2: plots as columns (1: RadarScan rows)"),
        ),
        "sensor_id": (Identifier, ...),
        "scan": (Count, ...),
    }
    for c in spec(row):
        column = list[c.annotation]  # type: ignore[name-defined]
        text = f"one value per plot: {c.description or c.name}"
        if c.nullable:
            fields[c.name] = (column | None, Field(default=None, description=text))
        else:
            fields[c.name] = (column, Field(max_length=MAX_ROWS, description=text))
    return create_model(name, __base__=Message, __doc__=doc, **fields)


RadarScanColumns = _model(
    RadarPlot, "RadarScanColumns", "Every plot of one scan of one sensor, one column per field."
)
CorrectedScanColumns = _model(
    CorrectedPlot,
    "CorrectedScanColumns",
    "The corrected plots of one scan of one sensor, one column per field of CorrectedPlot.",
)
ROWS: dict[type[Message], type[Message]] = {
    RadarScanColumns: RadarPlot,
    CorrectedScanColumns: CorrectedPlot,
}
COLUMNAR: tuple[type[Message], ...] = tuple(ROWS)
FORM: dict[type[Message], type[Message]] = {
    RadarScan: RadarScanColumns,
    CorrectedScan: CorrectedScanColumns,
}  # a row-wise scan (version 1) -> its columnar form (version 2), on the same key


@cache
def arrow_schema(model: type[Message]) -> pa.Schema:
    """The Arrow schema of a columnar message (its contract; a message's metadata adds its
    `sensor_id` and `scan`)."""
    fields = [
        pa.field(
            c.name,
            c.arrow_type(),
            nullable=c.nullable,
            metadata={"description": c.description} if c.description else None,
        )
        for c in spec(ROWS[model])
    ]
    meta = {"message": model.__name__, "schema_version": str(COLUMNAR_VERSION)}
    return pa.schema(fields, metadata=meta)


# the decoded form -------------------------------------------------------------------------------


@dataclass(frozen=True)
class RowRefusal:
    """A row of a columnar message refused alone: its index, its plot_id (if any), why."""

    row: int
    plot_id: int | None
    reason: str
    detail: str


@dataclass(frozen=True)
class Columns:
    """A columnar message in memory: its model, scalars and one array per present column (float
    columns NaN, string columns None where null; `matrix` columns (N, k)), the rows that were
    refused left out, with their reasons."""

    model: type[Message]
    sensor_id: str
    scan: int
    data: Mapping[str, np.ndarray]
    refused: tuple[RowRefusal, ...] = ()
    schema_version: int = field(default=COLUMNAR_VERSION)

    def __len__(self) -> int:
        return len(self.data["plot_id"])

    @classmethod
    def checked(
        cls,
        model: type[Message],
        sensor_id: str,
        scan: int,
        data: dict[str, np.ndarray],
        nulls: dict[str, np.ndarray],
        refused: Iterable[RowRefusal] = (),
    ) -> Columns:
        """The rows of data that the row model would take; the others refused, with the row
        model's reason (the first that applies: missing, not finite, out of range, identifier,
        repeated). `nulls`: the rows each column has no value in. The numeric bounds are one
        array comparison over all float columns at once."""
        if model is RadarScanColumns and (
            ("elevation_rad" in data) != ("sigma_elevation_rad" in data)
        ):
            raise DecodeError(
                "missing_field", "give elevation_rad and sigma_elevation_rad together"
            )
        n = len(data["plot_id"])
        checks: list[tuple[np.ndarray, str, str]] = []  # (rows, reason, detail), in order
        for r in refused:
            one = np.zeros(n, dtype=bool)
            one[r.row] = True
            checks.append((one, r.reason, r.detail))
        plan = _plan(model)
        names = [k for k in plan.names if k in data]
        if names:
            m = np.vstack([data[k] if data[k].ndim == 1 else data[k].T for k in names])
            idx, ge, gt, le, lt = _bounds(model, tuple((k, _width(data[k])) for k in names))
            with np.errstate(invalid="ignore"):
                finite = np.isfinite(m)
                inside = (m >= ge) & (m > gt) & (m <= le) & (m < lt)
            ok = bool(inside.all())  # (NaN is never inside)
            if not ok and nulls:
                null = np.zeros(m.shape, dtype=bool)
                row = 0
                for k in names:
                    w = _width(data[k])
                    if k in nulls:
                        null[row : row + w] = nulls[k]
                    row += w
                nullable = plan.nullable[idx, None]
                ok = bool((inside | (null & nullable)).all())
            if not ok:
                if not nulls:
                    null = np.zeros(m.shape, dtype=bool)
                for mask, why in (
                    (null & ~plan.nullable[idx, None], "missing_field"),
                    (~finite & ~null, "not_finite"),
                    (~inside & finite & ~null, "out_of_range"),
                ):
                    for j in np.flatnonzero(mask.any(axis=1)):
                        c = plan.columns[idx[j]]
                        checks.append((mask[j], why, f"{c.name}: {_what(c, why)}"))
        ids = data["plot_id"]
        if (ids < 0).any():
            checks.append((ids < 0, "out_of_range", "plot_id: < 0"))
        for c in plan.strings:
            v = data.get(c.name)
            if v is not None:
                bad = _bad_strings(c, v)
                if bad is not None:
                    checks.append((bad, _string_reason(c), f"{c.name}: not allowed"))
        if model is RadarScanColumns and len(set(ids.tolist())) < n:
            _, first = np.unique(ids, return_index=True)
            again = np.ones(n, dtype=bool)
            again[first] = False
            checks.append((again, "duplicate", "plot_id repeats within the scan"))
        if not checks:
            return cls(model, sensor_id, scan, data)
        reason = np.full(n, "", dtype=object)
        detail = np.full(n, "", dtype=object)
        for mask, why, what in checks:
            new = mask & (reason == "")
            reason[new], detail[new] = why, what
        bad = reason != ""
        plot_ids = ids.tolist()
        out = tuple(
            RowRefusal(int(i), plot_ids[i] if plot_ids[i] >= 0 else None, reason[i], detail[i])
            for i in np.flatnonzero(bad)
        )
        good = ~bad
        kept = {k: v[good] for k, v in data.items()}
        return cls(model, sensor_id, scan, kept, out)

    def select(self, index: np.ndarray | slice) -> Columns:
        """The rows at index (a mask, indices or a slice), as a message of their own."""
        data = {k: v[index] for k, v in self.data.items()}
        return Columns(self.model, self.sensor_id, self.scan, data)

    def column(self, name: str) -> np.ndarray:
        """A column, filled (NaN, None) where the message leaves it out."""
        v = self.data.get(name)
        if v is not None:
            return v
        n = len(self)
        return np.full(n, math.nan) if _kinds(self.model)[name] == "float" else np.full(n, None)

    @classmethod
    def of(cls, model: type[Message], row: Message) -> Columns:
        """One validated row message (a plot that came alone) as a one-row message
        (`of_many`)."""
        return cls.of_many(model, [row])

    @classmethod
    def of_many(cls, model: type[Message], rows: Sequence[Message]) -> Columns:
        """Validated row messages of one sensor's scan (plots that came one by one) as one
        message, not checked again: their required numbers one array (the columns views of
        it), the others one each. An optional number the first row leaves out is left out: the
        rows give the same optional numbers (the caller's grouping); a string may be None."""
        dicts = [r.__dict__ for r in rows]
        numbers, rest = _one_row_plan(model)
        table = np.array([[d[n] for n in numbers] for d in dicts])
        data = {n: table[:, i] for i, n in enumerate(numbers)}
        first = dicts[0]
        for c in rest:
            if c.kind == "str":
                values = [d[c.name] for d in dicts]
                if any(v is not None for v in values):
                    data[c.name] = np.array(values, dtype=object)
            elif first[c.name] is None:
                continue
            elif c.kind == "matrix":
                data[c.name] = np.array([[x for r in d[c.name] for x in r] for d in dicts])
            else:
                data[c.name] = np.array([d[c.name] for d in dicts])
        return cls(model, first["sensor_id"], first["scan"], data)

    def rows(self, tuples: bool = True) -> list[dict[str, Any]]:
        """Each row as every field of the row model, in its order (None for a null value); a
        matrix as nested tuples (the model's), or lists (`tuples` False: the same JSON)."""
        n = len(self)
        cols: dict[str, list[Any]] = {
            "schema_version": [SCHEMA_VERSION] * n,
            "sensor_id": [self.sensor_id] * n,
            "scan": [self.scan] * n,
        }
        for c in spec(ROWS[self.model]):
            v = self.data.get(c.name)
            if v is None:
                cols[c.name] = [None] * n
            elif c.kind == "float":
                cols[c.name] = _floats(v, c.nullable)
            elif c.kind == "matrix":
                k = math.isqrt(v.shape[1])
                nested = v.reshape(n, k, k).tolist()
                cols[c.name] = [tuple(map(tuple, m)) for m in nested] if tuples else nested
            else:
                cols[c.name] = v.tolist()
        names = list(cols)
        return [dict(zip(names, vals, strict=True)) for vals in zip(*cols.values(), strict=True)]

    def row_payloads(self) -> list[bytes]:
        """Each row's JSON, as the row model's `model_dump_json` writes it (the per-plot wire)."""
        return [pydantic_core.to_json(r) for r in self.rows(tuples=False)]

    def row_wise_payload(self) -> bytes:
        """The JSON of the row-wise scan (version 1: `RadarScan`, `CorrectedScan`)."""
        doc = {
            "schema_version": SCHEMA_VERSION,
            "sensor_id": self.sensor_id,
            "scan": self.scan,
            "plots": self.rows(tuples=False),
        }
        return pydantic_core.to_json(doc)

    def row_wise(self) -> Message:
        """The message as its row-wise scan (version 1: `RadarScan`, `CorrectedScan`)."""
        scan = next(k for k, v in FORM.items() if v is self.model)
        fields: dict[str, Any] = {"sensor_id": self.sensor_id, "scan": self.scan}
        fields["plots"] = self.messages()
        return scan.model_construct(None, **fields)

    def row(self, i: int) -> Message:
        """Row i as its (already checked) row model, built without validating it again."""
        values: dict[str, Any] = {"sensor_id": self.sensor_id, "scan": self.scan}
        kinds = _kinds(self.model)
        for name, v in self.data.items():
            x = v[i]
            if kinds[name] == "matrix":
                k = math.isqrt(len(x))
                x = tuple(zip(*[iter(x.tolist())] * k, strict=True))
            elif isinstance(x, np.generic):
                x = x.item()
                if x != x:  # NaN: a null value
                    x = None
            values[name] = x
        return ROWS[self.model].model_construct(None, **values)

    def messages(self) -> list[Message]:
        """Each row as its (already checked) row model, built without validating it again."""
        row = ROWS[self.model]
        return [row.model_construct(**r) for r in self.rows()]


@dataclass(frozen=True)
class _Plan:
    """A columnar model's checks as arrays: its numeric columns' bounds, its string columns."""

    columns: tuple[Column, ...]
    names: tuple[str, ...]
    ge: np.ndarray
    gt: np.ndarray
    le: np.ndarray
    lt: np.ndarray
    nullable: np.ndarray
    strings: tuple[Column, ...]


@cache
def _plan(model: type[Message]) -> _Plan:
    cols = tuple(c for c in spec(ROWS[model]) if c.kind in ("float", "matrix"))
    return _Plan(
        cols,
        tuple(c.name for c in cols),
        np.array([c.ge for c in cols]),
        np.array([c.gt for c in cols]),
        np.array([c.le for c in cols]),
        np.array([c.lt for c in cols]),
        np.array([c.nullable for c in cols]),
        tuple(c for c in spec(ROWS[model]) if c.kind == "str"),
    )


@cache
def _bounds(model: type[Message], present: tuple[tuple[str, int], ...]) -> tuple[np.ndarray, ...]:
    """For the rows of the stacked float columns present (name, width): each row's column
    index in the plan, and its bounds as column vectors."""
    plan = _plan(model)
    where = {n: i for i, n in enumerate(plan.names)}
    idx = np.concatenate([np.full(w, where[n]) for n, w in present])
    return idx, plan.ge[idx, None], plan.gt[idx, None], plan.le[idx, None], plan.lt[idx, None]


def _width(v: np.ndarray) -> int:
    return 1 if v.ndim == 1 else v.shape[1]


def _what(c: Column, why: str) -> str:
    if why != "out_of_range":
        return {"missing_field": "null", "not_finite": "not a finite number"}[why]
    lo = f"[{c.ge:g}" if c.ge > -math.inf else f"({c.gt:g}"
    hi = f"{c.le:g}]" if c.le < math.inf else f"{c.lt:g})"
    return f"out of {lo}, {hi}"


def concat(parts: list[Columns]) -> Columns:
    """Messages of one model, sensor and scan as one: a column some leave out is filled."""
    first = parts[0]
    if len(parts) == 1:
        return first
    data: dict[str, np.ndarray] = {}
    for c in spec(ROWS[first.model]):
        arrays = [p.data.get(c.name) for p in parts]
        if all(a is None for a in arrays):
            continue
        if any(a is None for a in arrays):
            arrays = [p.column(c.name) for p in parts]
        data[c.name] = np.concatenate(arrays)  # type: ignore[arg-type]
    return Columns(first.model, first.sensor_id, first.scan, data)


def _floats(v: np.ndarray, nullable: bool) -> list[Any]:
    """A float column as a list, None where a nullable one is NaN."""
    if not nullable:
        return v.tolist()
    null = np.isnan(v)
    if not null.any():
        return v.tolist()
    if null.all():
        return [None] * len(v)
    return [None if n else x for x, n in zip(v.tolist(), null.tolist(), strict=True)]


@cache
def _one_row_plan(model: type[Message]) -> tuple[tuple[str, ...], tuple[Column, ...]]:
    """A row model's required number columns (one array for a row), and its other columns."""
    columns = spec(ROWS[model])
    numbers = tuple(c.name for c in columns if c.kind == "float" and not c.nullable)
    return numbers, tuple(c for c in columns if c.name not in numbers)


@cache
def _kinds(model: type[Message]) -> dict[str, Kind]:
    return {c.name: c.kind for c in spec(ROWS[model])}


def _string_reason(c: Column) -> str:
    return "bad_identifier" if c.pattern is not None else "out_of_range"


_good_strings: dict[str, set[str]] = {}  # strings that passed, per column (bounded)


def _bad_strings(c: Column, values: np.ndarray) -> np.ndarray | None:
    """Rows whose string breaks the column's pattern, choices or length (None passes); None
    when every row passes (the usual case: a set lookup of strings seen before)."""
    good = _good_strings.setdefault(c.name, set())
    seen = set(values.tolist())
    seen.discard(None)
    if seen <= good:
        return None
    pattern = re.compile(c.pattern) if c.pattern is not None else None
    bad_ones = set()
    for s in seen - good:
        ok = (
            (pattern is None or pattern.match(s) is not None)
            and (c.choices is None or s in c.choices)
            and (c.max_length is None or len(s) <= c.max_length)
        )
        if not ok:
            bad_ones.add(s)
        elif len(good) < 100_000:
            good.add(s)
    if not bad_ones:
        return None
    return np.array([s in bad_ones for s in values.tolist()], dtype=bool)


# JSON -------------------------------------------------------------------------------------------

_JSON_TYPES = {"float": (float, int), "int": (int,), "str": (str,), "matrix": (list,)}


def _scalars(doc: dict[str, Any], model: type[Message]) -> tuple[str, int]:
    if doc.get("schema_version") != COLUMNAR_VERSION:
        raise DecodeError("unknown_schema_version", f"{model.__name__}.schema_version must be 2")
    try:
        sensor_id = _IDENTIFIER.validate_python(doc.get("sensor_id"), strict=True)
        scan = _COUNT.validate_python(doc.get("scan"), strict=True)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        raise DecodeError("schema", f"{model.__name__}: {err['msg']}") from None
    return sensor_id, scan


def decode_json(model: type[Message], payload: bytes) -> Columns:
    """A columnar message from its JSON; DecodeError when it is not one."""
    try:
        doc = pydantic_core.from_json(payload, allow_inf_nan=True)
    except ValueError as exc:
        raise DecodeError("invalid_json", str(exc)[:300]) from None
    if not isinstance(doc, dict):
        raise DecodeError("not_an_object", f"{model.__name__}: not a JSON object")
    columns = spec(ROWS[model])
    known = {"schema_version", *SCALARS, *(c.name for c in columns)}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise DecodeError("unknown_field", f"{model.__name__}.{unknown[0]}: not a column")
    sensor_id, scan = _scalars(doc, model)
    lists: dict[str, list[Any]] = {}
    for c in columns:
        v = doc.get(c.name)
        if v is None:
            if not c.nullable:
                raise DecodeError("missing_field", f"{model.__name__}.{c.name}: missing")
            continue
        if not isinstance(v, list):
            raise DecodeError("wrong_type", f"{model.__name__}.{c.name}: not a list")
        lists[c.name] = v
    return _from_lists(model, sensor_id, scan, lists)


def _from_lists(
    model: type[Message], sensor_id: str, scan: int, lists: dict[str, list[Any]]
) -> Columns:
    lengths = {len(v) for v in lists.values()}
    if len(lengths) != 1:
        raise DecodeError("column_length", f"{model.__name__}: columns of lengths {lengths}")
    (n,) = lengths
    if n > MAX_ROWS:
        raise DecodeError("too_large", f"{n} rows > {MAX_ROWS}")
    data: dict[str, np.ndarray] = {}
    nulls: dict[str, np.ndarray] = {}
    wrong: list[RowRefusal] = []
    for c in spec(ROWS[model]):
        v = lists.get(c.name)
        if v is None:
            continue
        try:  # strict, as the row model: a number for a float, an integer for an int
            v = _ELEMENTS[c.kind].validate_python(v, strict=True)
        except ValidationError as exc:
            v = list(v)
            for err in exc.errors(include_url=False):
                i = err["loc"][0]
                assert isinstance(i, int)
                if v[i] is not None:
                    v[i] = None
                    wrong.append(RowRefusal(i, None, "wrong_type", f"{c.name}: {err['msg']}"))
        null: np.ndarray | None = None
        if c.kind == "float":
            arr = np.array(v, dtype=np.float64)
            if np.isnan(arr).any():
                null = np.array([x is None for x in v], dtype=bool)
        elif c.kind == "int":
            arr = np.array(v)
            if arr.dtype != np.int64:
                null = np.array([x is None for x in v], dtype=bool)
                arr = np.array([-1 if x is None else x for x in v], dtype=np.int64)
        elif c.kind == "str":
            arr = np.array(v, dtype=object)
        else:
            widths = {len(r) for r in v if r is not None}
            if len(widths) > 1 or not widths <= {4, 9}:
                raise DecodeError("wrong_type", f"{c.name}: rows of 4 or 9 numbers")
            k = widths.pop() if widths else 4
            arr = np.array([[math.nan] * k if r is None else r for r in v], float).reshape(-1, k)
            if np.isnan(arr).any():
                null = np.array([x is None for x in v], dtype=bool)
        data[c.name] = arr
        if null is not None and null.any():
            nulls[c.name] = null
    return Columns.checked(model, sensor_id, scan, data, nulls, wrong)


_ELEMENTS: dict[str, TypeAdapter[Any]] = {
    "float": TypeAdapter(list[float | None]),
    "int": TypeAdapter(list[int | None]),
    "str": TypeAdapter(list[str | None]),
    "matrix": TypeAdapter(list[list[float] | None]),
}


def encode_json(columns: Columns) -> bytes:
    doc: dict[str, Any] = {
        "schema_version": COLUMNAR_VERSION,
        "sensor_id": columns.sensor_id,
        "scan": columns.scan,
    }
    for c in spec(ROWS[columns.model]):
        v = columns.data.get(c.name)
        if v is None:
            continue
        doc[c.name] = _floats(v, c.nullable) if c.kind == "float" else v.tolist()
    return pydantic_core.to_json(doc)


# Arrow ------------------------------------------------------------------------------------------


def encode_arrow(columns: Columns) -> bytes:
    """One IPC stream: the message's schema (with its `sensor_id` and `scan`) and one batch."""
    base = arrow_schema(columns.model)
    arrays, fields = [], []
    for c in spec(ROWS[columns.model]):
        v = columns.data.get(c.name)
        if v is None:
            continue
        if c.kind == "float":
            null = np.isnan(v) if c.nullable else None
            arr = pa.array(v, mask=null if null is not None and null.any() else None)
        elif c.kind == "matrix":
            offsets = np.arange(0, v.size + 1, max(v.shape[1], 1), dtype=np.int32)
            arr = pa.ListArray.from_arrays(offsets, pa.array(v.ravel()))
        elif c.kind == "int":
            arr = pa.array(v, type=pa.int64())
        else:
            arr = pa.array(v.tolist(), type=pa.string())
        arrays.append(arr)
        fields.append(base.field(c.name))
    meta = {**_ARROW_META[columns.model], "sensor_id": columns.sensor_id, "scan": str(columns.scan)}
    schema = pa.schema(fields, metadata=meta)
    batch = pa.RecordBatch.from_arrays(arrays, schema=schema)
    sink = pa.BufferOutputStream()
    writer = pa.ipc.RecordBatchStreamWriter(sink, schema, options=_IPC_OPTIONS)
    writer.write_batch(batch)
    writer.close()
    return sink.getvalue().to_pybytes()


_IPC_OPTIONS = pa.ipc.IpcWriteOptions()
_ARROW_META = {
    m: {k.decode(): v.decode() for k, v in arrow_schema(m).metadata.items()} for m in COLUMNAR
}


def decode_arrow(model: type[Message], payload: bytes) -> Columns:
    """A columnar message from an Arrow IPC stream of one batch; DecodeError if not one."""
    try:
        batch = pa.ipc.open_stream(payload).read_next_batch()
    except (pa.ArrowInvalid, OSError, StopIteration) as exc:
        raise DecodeError(
            "invalid_arrow", f"not an Arrow IPC stream of a batch: {exc}"[:300]
        ) from None
    schema = batch.schema
    meta = {k.decode(): v.decode() for k, v in (schema.metadata or {}).items()}
    if meta.get("message", model.__name__) != model.__name__:
        raise DecodeError("wrong_schema", f"an Arrow {meta['message']}, not {model.__name__}")
    try:
        version, scan = (
            int(meta.get("schema_version", "0")),
            int(meta["scan"]) if "scan" in meta else None,
        )
    except ValueError:
        raise DecodeError("schema", f"{model.__name__}: metadata not an integer") from None
    doc = {"schema_version": version, "sensor_id": meta.get("sensor_id"), "scan": scan}
    sensor_id, scan_no = _scalars(doc, model)
    if batch.num_rows > MAX_ROWS:
        raise DecodeError("too_large", f"{batch.num_rows} rows > {MAX_ROWS}")
    columns, types = _arrow_plan(model)
    data: dict[str, np.ndarray] = {}
    nulls: dict[str, np.ndarray] = {}
    for i, name in enumerate(schema.names):
        c = columns.get(name)
        if c is None:
            raise DecodeError("unknown_field", f"{model.__name__}.{name}: not a column")
        col = batch.column(i)
        if col.type != types[name]:
            numeric = pa.types.is_floating(col.type) or pa.types.is_integer(col.type)
            if not (numeric and c.kind in ("float", "int")):
                raise DecodeError("wrong_type", f"{name}: {col.type}, not {types[name]}")
            col = col.cast(types[name])
        if col.null_count:
            nulls[name] = col.is_null().to_numpy(zero_copy_only=False)
            if c.kind == "int":
                col = col.fill_null(-1)
        if c.kind in ("float", "int"):
            data[name] = col.to_numpy(zero_copy_only=False)
        elif c.kind == "str":
            data[name] = np.array(col.to_pylist(), dtype=object)
        else:
            rows = col.to_pylist()
            widths = {len(r) for r in rows if r is not None}
            if len(widths) > 1 or not widths <= {4, 9}:
                raise DecodeError("wrong_type", f"{name}: rows of 4 or 9 numbers")
            k = widths.pop() if widths else 4
            data[name] = np.array(
                [[math.nan] * k if r is None else r for r in rows], float
            ).reshape(-1, k)
    for c in columns.values():
        if c.name not in data and not c.nullable:
            raise DecodeError("missing_field", f"{model.__name__}.{c.name}: missing")
    return Columns.checked(model, sensor_id, scan_no, data, nulls)


@cache
def _arrow_plan(model: type[Message]) -> tuple[dict[str, Column], dict[str, pa.DataType]]:
    columns = {c.name: c for c in spec(ROWS[model])}
    return columns, {n: c.arrow_type() for n, c in columns.items()}


def of_rows(model: type[Message], sensor_id: str, scan: int, rows: Iterable[Message]) -> Columns:
    """Validated row messages (e.g. a row-wise RadarScan's plots) as columns, checked again
    (cheap) so that every columnar message in memory passed the same checks."""
    lists: dict[str, list[Any]] = {c.name: [] for c in spec(ROWS[model])}
    for r in rows:
        for name, values in lists.items():
            values.append(getattr(r, name))
    for c in spec(ROWS[model]):
        if c.kind == "matrix":
            lists[c.name] = [
                None if m is None else [x for row in m for x in row] for m in lists[c.name]
            ]
        if c.nullable and all(v is None for v in lists[c.name]):
            del lists[c.name]
    return _from_lists(model, sensor_id, scan, lists)


# one sample of a key ---------------------------------------------------------------------------


def decode_sample(
    model: type[Message], payload: bytes, encoding_text: str | None
) -> Message | Columns:
    """What a sample on a key of `model` holds. A scan key (`model` in FORM) takes the row-wise
    scan (version 1) and its columnar form (version 2): Arrow IPC
    (`application/vnd.apache.arrow.stream`) or JSON (`application/json;RadarScanColumns`), or
    plain or undeclared JSON told apart by its `schema_version`. Every other key is
    `codec.decode`'s, which refuses Arrow."""
    columnar = FORM.get(model)
    if columnar is None or encoding_text == codec.encoding(model):
        return codec.decode(model, payload, encoding_text)
    if len(payload) > codec.MAX_BATCH_BYTES:
        raise DecodeError("too_large", f"{len(payload)} bytes > {codec.MAX_BATCH_BYTES}")
    if encoding_text == ARROW_ENCODING:
        return decode_arrow(columnar, payload)
    if encoding_text == codec.encoding(columnar):
        return decode_json(columnar, payload)
    if encoding_text not in (None, "application/json", codec.DEFAULT_ENCODING):
        wanted = f"{codec.encoding(model)!r}, {codec.encoding(columnar)!r} or {ARROW_ENCODING!r}"
        raise DecodeError("wrong_encoding", f"encoding {encoding_text[:100]!r}, not {wanted}")
    if _version(payload) == COLUMNAR_VERSION:
        return decode_json(columnar, payload)
    return codec.decode(model, payload, encoding_text)


def _version(payload: bytes) -> object:
    try:
        doc = pydantic_core.from_json(payload, allow_inf_nan=True)
    except ValueError:
        return None
    return doc.get("schema_version") if isinstance(doc, dict) else None


def encode(columns: Columns, arrow: bool) -> tuple[bytes, str]:
    """A columnar message's payload and zenoh encoding: Arrow IPC or JSON."""
    if arrow:
        return encode_arrow(columns), ARROW_ENCODING
    return encode_json(columns), codec.encoding(columns.model)
