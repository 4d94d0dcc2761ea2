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
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cache, lru_cache
from types import NoneType, UnionType
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import annotated_types as at
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pydantic_core
from pydantic import Field, StringConstraints, TypeAdapter, ValidationError, create_model
from pydantic.fields import FieldInfo

from errxfer.schemas import codec
from errxfer.schemas.codec import DecodeError
from errxfer.schemas.messages import (
    INT64_MAX,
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
_PLANS = 1024  # plans kept per column set a message has (a sender chooses the set: bounded)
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


RowMajor = (
    tuple[float, float, float, float]
    | tuple[float, float, float, float, float, float, float, float, float]
)  # a 2x2 or 3x3 matrix column's value per plot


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
        text = f"one value per plot: {c.description or c.name}"
        column: Any
        if c.kind == "matrix":  # the wire's row-major form, as Arrow's list<double> has it
            column = list[RowMajor]
            text += "; each row-major, 4 or 9 numbers"
        else:  # each value with the row field's own bounds
            meta = row.model_fields[c.name].metadata
            item = Annotated[(c.annotation, *meta)] if meta else c.annotation
            column = list[item]  # type: ignore[valid-type]
        if c.nullable:
            fields[c.name] = (column | None, Field(default=None, description=text))
        else:
            fields[c.name] = (column, Field(max_length=MAX_ROWS, description=text))
    return create_model(name, __base__=Message, __doc__=doc, **fields)


_FORMS = (
    " As JSON (`application/json;{name}`), or as an Arrow IPC stream of one record batch"
    " (`application/vnd.apache.arrow.stream`; several batches are read as one) of the columns of"
    " `schemas/arrow/{name}.arrow`, with"
    " `sensor_id` and `scan` (decimal) as strings in the schema's metadata. A column of an"
    " optional field may be left out, or null in any row."
)
RadarScanColumns = _model(
    RadarPlot,
    "RadarScanColumns",
    "Every plot of one scan of one sensor, one column per field of RadarPlot, on"
    " `radar_scan/{sensor_id}`." + _FORMS.format(name="RadarScanColumns"),
)
CorrectedScanColumns = _model(
    CorrectedPlot,
    "CorrectedScanColumns",
    "The corrected plots of one scan of one sensor, one column per field of CorrectedPlot, on"
    " `corrected_scan/{sensor_id}`, in the form the scan came in."
    + _FORMS.format(name="CorrectedScanColumns"),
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
        block: np.ndarray | None = None,
        valid: frozenset[str] = frozenset(),
    ) -> Columns:
        """The rows of data that the row model would take; the others refused, with the row
        model's reason (the first that applies: missing, not finite, out of range, identifier,
        repeated). `nulls`: the rows each column has no value in. The numbers are judged at
        once: every float column (each entry of a matrix) is a row of one block m, good where
        lo <= m <= hi with each column's bounds made closed (x > a as x >= nextafter(a, +inf),
        true of the same floats), which NaN never is and an infinity is not either (the widest
        bounds are the finite floats'). The reasons are sought only when something fails.
        `block`: that block already (`stack_rows`; data's float columns views of its rows),
        when the caller wrote the columns into it, to spare the copy. `valid`: the plot_id and
        string columns the caller took from a message checked so already, or made of values
        that cannot break the model (an enum's): not judged again (the float block always
        is). A nullable column null in every row is one left out (a 2-D radar's elevation
        written from the full Arrow schema): dropped, so that it does not make a 3-D radar."""
        if nulls and any(len(m) and m.all() for m in nulls.values()):
            empty = {k for k, m in nulls.items() if len(m) and m.all() and k in _nullable(model)}
            if empty:
                data = {k: v for k, v in data.items() if k not in empty}
                nulls = {k: m for k, m in nulls.items() if k not in empty}
                block = None
        if model is RadarScanColumns and (
            ("elevation_rad" in data) != ("sigma_elevation_rad" in data)
        ):
            raise DecodeError(
                "missing_field", "give elevation_rad and sigma_elevation_rad together"
            )
        refused = tuple(refused)
        if model is RadarScanColumns and "elevation_rad" in data and nulls:
            refused += _flat_rows(data, nulls)
        plan = _plan(model)
        names, strings = _judged(model, tuple(data), valid)
        m = _stack(data, names) if block is None else block
        bounds = _bounds(model, names, len(m))
        inside = (m >= bounds.lo) & (m <= bounds.hi)
        good = np.count_nonzero(inside) == inside.size  # (`all` costs more on a few rows)
        if not good and nulls:
            good = bool((inside | (_nulls(data, names, nulls, m.shape) & bounds.nullable)).all())
        ids = data["plot_id"]
        n = len(ids)
        if (
            good
            and not refused
            and ("plot_id" in valid or not (n and ids.min() < 0))
            and all(_bad_strings(c, data[c.name]) is None for c in strings)
            and not (model is RadarScanColumns and _repeats(ids))
        ):
            return cls(model, sensor_id, scan, data)
        checks: list[tuple[np.ndarray, str, str]] = []  # (rows, reason, detail), in order
        for r in refused:
            one = np.zeros(n, dtype=bool)
            one[r.row] = True
            checks.append((one, r.reason, r.detail))
        if not good:
            null = _nulls(data, names, nulls, m.shape)
            finite = np.isfinite(m)
            for mask, why in (
                (null & ~bounds.nullable, "missing_field"),
                (~finite & ~null, "not_finite"),
                (~inside & finite & ~null, "out_of_range"),
            ):
                for j in np.flatnonzero(mask.any(axis=1)):
                    c = plan.columns[bounds.index[j]]
                    checks.append((mask[j], why, f"{c.name}: {_what(c, why)}"))
        if (ids < 0).any():
            checks.append((ids < 0, "out_of_range", "plot_id: < 0"))
        for c in strings:
            bad = _bad_strings(c, data[c.name])
            if bad is not None:
                checks.append((bad, _string_reason(c), f"{c.name}: not allowed"))
        if model is RadarScanColumns and _repeats(ids):
            _, first = np.unique(ids, return_index=True)
            again = np.ones(n, dtype=bool)
            again[first] = False
            checks.append((again, "duplicate", "plot_id repeats within the scan"))
        reason, detail = filled(n, ""), filled(n, "")
        for mask, why, what in checks:
            new = mask & (reason == "")
            reason[new], detail[new] = why, what
        bad = reason != ""
        plot_ids = ids.tolist()
        out = tuple(
            RowRefusal(int(i), plot_ids[i] if plot_ids[i] >= 0 else None, reason[i], detail[i])
            for i in np.flatnonzero(bad)
        )
        good_rows = ~bad
        kept = {k: v[good_rows] for k, v in data.items()}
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
        return np.full(n, math.nan) if _kinds(self.model)[name] == "float" else constant(n, None)

    @classmethod
    def of(cls, model: type[Message], row: Message) -> Columns:
        """One validated row message (a plot that came alone) as a one-row message
        (`of_many`)."""
        return cls.of_many(model, [row])

    @classmethod
    def of_many(cls, model: type[Message], rows: Sequence[Message]) -> Columns:
        """Validated row messages of one sensor's scan (plots that came one by one) as one
        message, not checked again: their required numbers one array (the columns its rows),
        the others one each. An optional number the first row leaves out is left out: the
        rows give the same optional numbers (the caller's grouping); a string may be None."""
        dicts = [r.__dict__ for r in rows]
        n = len(dicts)
        numbers, rest = _one_row_plan(model)
        flat = [d[k] for k in numbers for d in dicts]  # column by column
        table = np.fromiter(flat, np.float64, len(flat)).reshape(len(numbers), n)
        data = dict(zip(numbers, table, strict=True))  # (its rows: views)
        first = dicts[0]
        for c in rest:
            name = c.name
            if c.kind == "str":
                values = [d[name] for d in dicts]
                if values.count(None) != n:
                    data[name] = np.array(values, dtype=object)
            elif first[name] is None:
                continue
            elif c.kind == "matrix":
                data[name] = np.array([[x for r in d[name] for x in r] for d in dicts])
            else:
                data[name] = np.array([d[name] for d in dicts])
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
        """Each row's JSON, as the row model's `model_dump_json` writes it (the per-plot wire),
        byte for byte: a row a `%` of a template of the fields (`_row_template`), its values
        written by the same serializer in a few calls for all rows: the numbers of every float
        and matrix column in one list, written at once (NaN, a null value, as null) and split
        at its commas (a number holds none), each column's n values then a slot of the
        template; a string as written before (`_json_strings`)."""
        n = len(self)
        if not n:
            return []
        data = self.data
        row = _row_template(self.model, tuple(data), _side(self))
        numbers: list[float] = []
        for name in row.numbers:
            v = data[name]
            numbers += (v if v.ndim == 1 else v.T.ravel()).tolist()
        written = pydantic_core.to_json(numbers, inf_nan_mode="null")[1:-1].split(b",")
        pool = [written[k : k + n] for k in range(0, len(written), n)]  # a slot each
        known = _json_strings.get  # (looked up inline: a call per string costs more)
        for name, kind in row.others:
            v = data[name]
            if kind == "str" and n > 1 and v.strides == (0,):  # one value held once (`constant`)
                one = v[0]
                pool.append([known(one) or _json_string(one)] * n)
                continue
            values = v.tolist()
            if kind == "str":
                pool.append([known(s) or _json_string(s) for s in values])
            else:
                pool.append(pydantic_core.to_json(values)[1:-1].split(b","))
        head = b"".join((b'{"schema_version":', str(SCHEMA_VERSION).encode(), b',"sensor_id":'))
        head += pydantic_core.to_json(self.sensor_id) + b',"scan":' + str(self.scan).encode()
        template = head.replace(b"%", b"%%") + row.template
        return [template % values for values in zip(*[pool[i] for i in row.order], strict=True)]

    def row_wise_payload(self) -> bytes:
        """The JSON of the row-wise scan (version 1: `RadarScan`, `CorrectedScan`), as
        `pydantic_core.to_json` writes its document: the rows' JSON in a list."""
        head = f'{{"schema_version":{SCHEMA_VERSION},"sensor_id":'.encode()
        head += pydantic_core.to_json(self.sensor_id) + f',"scan":{self.scan},"plots":['.encode()
        return b"".join((head, b",".join(self.row_payloads()), b"]}"))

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
    """A columnar model's checks: its float and matrix columns (at most one matrix), its
    string columns."""

    columns: tuple[Column, ...]
    names: tuple[str, ...]
    strings: tuple[Column, ...]


def _flat_rows(
    data: Mapping[str, np.ndarray], nulls: Mapping[str, np.ndarray]
) -> tuple[RowRefusal, ...]:
    """The rows of a 3-D radar's scan (it has elevations) without an elevation or its sigma:
    each refused alone, as a 2-D plot of a 3-D radar is on radar/ (else its NaN elevation
    would fail its scan's correction, its neighbours with it)."""
    n = len(data["plot_id"])
    flat = np.zeros(n, dtype=bool)
    for name in ("elevation_rad", "sigma_elevation_rad"):
        if name in nulls:
            flat |= nulls[name]
    ids = data["plot_id"].tolist()
    return tuple(
        RowRefusal(
            int(i),
            ids[i] if ids[i] >= 0 else None,
            "dimension_mismatch",
            "a 2-D plot in a 3-D radar's scan",
        )
        for i in np.flatnonzero(flat)
    )


@cache
def _nullable(model: type[Message]) -> frozenset[str]:
    """The columns of a columnar message that may be null (or left out)."""
    return frozenset(c.name for c in spec(ROWS[model]) if c.nullable)


@cache
def _plan(model: type[Message]) -> _Plan:
    cols = tuple(c for c in spec(ROWS[model]) if c.kind in ("float", "matrix"))
    assert sum(c.kind == "matrix" for c in cols) <= 1
    strings = tuple(c for c in spec(ROWS[model]) if c.kind == "str")
    return _Plan(cols, tuple(c.name for c in cols), strings)


@lru_cache(maxsize=_PLANS)
def _judged(
    model: type[Message], keys: tuple[str, ...], valid: frozenset[str]
) -> tuple[tuple[str, ...], tuple[Column, ...]]:
    """Of a message with the columns `keys`: its float and matrix columns (the plan's order),
    and its string columns to judge (those not `valid`)."""
    plan = _plan(model)
    return tuple(k for k in plan.names if k in keys), tuple(
        c for c in plan.strings if c.name in keys and c.name not in valid
    )


def _repeats(ids: np.ndarray) -> bool:
    """Whether a plot id repeats (not when they increase, the usual order: checked first)."""
    if len(ids) < 2 or bool((ids[1:] > ids[:-1]).all()):
        return False
    return len(set(ids.tolist())) < len(ids)


@dataclass(frozen=True)
class _Bounds:
    """The rows of a stacked float block (`_stack`): each row's column (its index in the plan)
    and, as column vectors, its closed bounds lo <= x <= hi and whether it may be null."""

    index: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    nullable: np.ndarray


@lru_cache(maxsize=_PLANS)
def _bounds(model: type[Message], names: tuple[str, ...], rows: int) -> _Bounds:
    """The bounds of the block of the float columns `names` (in the plan's order), `rows`
    rows: a matrix column takes the rows the others leave. x > gt is x >= nextafter(gt, +inf)
    and x < lt is x <= nextafter(lt, -inf) for every float x; the defaults (±inf) then bound
    to the finite floats."""
    plan = _plan(model)
    where = {n: i for i, n in enumerate(plan.names)}
    width = rows - len(names) + 1
    idx = np.concatenate(
        [np.full(width if plan.columns[where[n]].kind == "matrix" else 1, where[n]) for n in names]
        or [np.zeros(0, dtype=int)]
    ).astype(int)
    cols = [plan.columns[i] for i in idx.tolist()]
    lo = [max(c.ge, math.nextafter(c.gt, math.inf)) for c in cols]
    hi = [min(c.le, math.nextafter(c.lt, -math.inf)) for c in cols]
    nullable = [c.nullable for c in cols]
    return _Bounds(idx, np.array(lo)[:, None], np.array(hi)[:, None], np.array(nullable)[:, None])


def stack_rows(model: type[Message], widths: Mapping[str, int]) -> dict[str, tuple[int, int]]:
    """The rows (start, stop) of each float column in the block `Columns.checked` judges, of
    a message with the float columns of `widths` (a matrix column's entries a row each): the
    model's order."""
    rows, row = {}, 0
    for k in _plan(model).names:
        if k in widths:
            rows[k] = (row, row + widths[k])
            row += widths[k]
    return rows


def filled(n: int, value: Any) -> np.ndarray:
    """A column of n rows of one object (a string, None): `np.full` of an object is many times
    slower."""
    column = np.empty(n, dtype=object)
    column.fill(value)
    return column


def constant(n: int, value: Any) -> np.ndarray:
    """A column of n rows of one object (a string, None), held once: its one slot seen n
    times (stride 0, as `np.broadcast_to` makes it, at a seventh of the cost and as cheap as
    `filled` on one row), so that a writer sees it is one value (`_strings`) and writes it
    once instead of n times. To be read, not written into (a write would change every row):
    a message's columns are."""
    return np.ndarray((n,), object, np.array(value, dtype=object), 0, (0,))


def _stack(data: Mapping[str, np.ndarray], names: tuple[str, ...]) -> np.ndarray:
    """The float columns `names` as one block, a row each (a matrix column a row per entry)."""
    rows: list[np.ndarray] = []
    for k in names:
        v = data[k]
        if v.ndim == 1:
            rows.append(v)
        else:
            rows.extend(v.T)
    if not rows:
        return np.zeros((0, len(data["plot_id"])))
    return np.array(rows, dtype=np.float64)


def _nulls(
    data: Mapping[str, np.ndarray],
    names: tuple[str, ...],
    nulls: Mapping[str, np.ndarray],
    shape: tuple[int, ...],
) -> np.ndarray:
    """The block's null entries (`_stack`'s rows): a column's null rows in each of its rows."""
    null = np.zeros(shape, dtype=bool)
    if nulls:
        row = 0
        for k in names:
            w = _width(data[k])
            if k in nulls:
                null[row : row + w] = nulls[k]
            row += w
    return null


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
    keys = first.data.keys()
    if all(p.data.keys() == keys for p in parts):  # the usual case: a column an array each
        data = {k: np.concatenate([p.data[k] for p in parts]) for k in keys}
        return Columns(first.model, first.sensor_id, first.scan, data)
    data = {}
    for c in spec(ROWS[first.model]):
        arrays = [p.data.get(c.name) for p in parts]
        if all(a is None for a in arrays):
            continue
        if any(a is None for a in arrays):
            arrays = [p.column(c.name) for p in parts]
        data[c.name] = np.concatenate(arrays)  # type: ignore[arg-type]
    return Columns(first.model, first.sensor_id, first.scan, data)


def _side(columns: Columns) -> int:
    """The side k of a message's matrix column (each row k x k; 0 without one)."""
    for name in _matrices(columns.model):
        v = columns.data.get(name)
        if v is not None:
            return math.isqrt(v.shape[1])
    return 0


@cache
def _matrices(model: type[Message]) -> tuple[str, ...]:
    return tuple(c.name for c in spec(ROWS[model]) if c.kind == "matrix")


@dataclass(frozen=True)
class _RowTemplate:
    """A row's JSON after its scalars, with a `%s` for each value of a present column (a k x k
    matrix's k*k, row-major) and null for an absent one; the present float and
    matrix columns (`numbers`), whose values fill the first slots of a pool, a slot per
    number of a row; the other present columns (name, kind), a slot each after those; and
    the pool's slot that fills each `%s` in turn (`order`)."""

    template: bytes
    numbers: tuple[str, ...]
    others: tuple[tuple[str, Kind], ...]
    order: tuple[int, ...]


@lru_cache(maxsize=_PLANS)
def _row_template(model: type[Message], names: tuple[str, ...], side: int) -> _RowTemplate:
    """The template of a row of a message with the columns `names` (`_RowTemplate`)."""
    parts: list[str] = []
    numbers: list[str] = []
    others: list[tuple[str, Kind]] = []
    slots: list[tuple[int, int]] = []  # per `%s`: (0, k) the k-th number, (1, k) the k-th other
    for c in spec(ROWS[model]):
        if c.name not in names:
            value = "null"
        elif c.kind == "matrix":
            value = "[" + ",".join(["[" + ",".join(["%s"] * side) + "]"] * side) + "]"
            slots += [(0, len(slots) - len(others) + k) for k in range(side * side)]
            numbers.append(c.name)
        elif c.kind == "float":
            value = "%s"
            slots.append((0, len(slots) - len(others)))
            numbers.append(c.name)
        else:
            value = "%s"
            slots.append((1, len(others)))
            others.append((c.name, c.kind))
        parts.append(f',"{c.name}":{value}')
    width = len(slots) - len(others)  # slots of numbers
    order = tuple(k if kind == 0 else width + k for kind, k in slots)
    template = ("".join(parts) + "}").encode()
    return _RowTemplate(template, tuple(numbers), tuple(others), order)


_JSON_STRINGS = 4096  # strings whose JSON is kept (ids, statuses, a scan's reasons)
_json_strings: dict[str | None, bytes] = {None: b"null"}  # strings written, their JSON


def _json_string(s: str | None) -> bytes:
    """A string's JSON as pydantic writes it (null for None), from those written before (the
    same few, mostly: kept, all forgotten when there are too many)."""
    written = _json_strings.get(s)
    if written is None:
        written = pydantic_core.to_json(s)
        if len(_json_strings) >= _JSON_STRINGS:
            _json_strings.clear()
            _json_strings[None] = b"null"
        _json_strings[s] = written
    return written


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


_good_strings: dict[str, set[str | None]] = {}  # strings that passed, per column (bounded)


def _bad_strings(c: Column, values: np.ndarray) -> np.ndarray | None:
    """Rows whose string breaks the column's pattern, choices or length (None passes); None
    when every row passes (the usual case: a set lookup of strings seen before)."""
    good = _good_strings.get(c.name)
    if good is None:
        good = _good_strings[c.name] = {None}
    listed = values.tolist()
    if good.issuperset(listed):
        return None
    seen = set(listed)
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
    return np.array([s in bad_ones for s in listed], dtype=bool)


# JSON -------------------------------------------------------------------------------------------

_JSON_TYPES = {"float": (float, int), "int": (int,), "str": (str,), "matrix": (list,)}


def _scalars(doc: dict[str, Any], model: type[Message]) -> tuple[str, int]:
    """A columnar message's sensor_id and scan, validated strictly (a sensor_id that passed
    before, and a scan that is an int >= 0, at once). A `schema_version` left out is the
    model's default, 2, as its JSON Schema says: the encoding (or Arrow) declared the form."""
    if doc.get("schema_version", COLUMNAR_VERSION) != COLUMNAR_VERSION:
        raise DecodeError("unknown_schema_version", f"{model.__name__}.schema_version must be 2")
    sensor_id, scan = doc.get("sensor_id"), doc.get("scan")
    if (
        type(sensor_id) is str
        and sensor_id in _good_sensors
        and type(scan) is int
        and 0 <= scan <= INT64_MAX
    ):
        return sensor_id, scan
    try:
        sensor_id = _IDENTIFIER.validate_python(doc.get("sensor_id"), strict=True)
        scan = _COUNT.validate_python(doc.get("scan"), strict=True)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        raise DecodeError("schema", f"{model.__name__}: {err['msg']}") from None
    if len(_good_sensors) < 100_000:
        _good_sensors.add(sensor_id)
    return sensor_id, scan


_good_sensors: set[str] = set()  # sensor ids that passed (bounded)


def decode_json(model: type[Message], payload: bytes, doc: Any = None) -> Columns:
    """A columnar message from its JSON (`doc`: the payload parsed already); DecodeError when
    it is not one."""
    if doc is None:
        try:
            doc = pydantic_core.from_json(payload, allow_inf_nan=True)
        except ValueError as exc:
            raise DecodeError("invalid_json", str(exc)[:300]) from None
    if not isinstance(doc, dict):
        raise DecodeError("not_an_object", f"{model.__name__}: not a JSON object")
    columns = spec(ROWS[model])
    unknown = sorted(doc.keys() - _fields(model))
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


@cache
def _fields(model: type[Message]) -> frozenset[str]:
    """The fields of a columnar message: its scalars and its columns."""
    return frozenset(("schema_version", *SCALARS, *(c.name for c in spec(ROWS[model]))))


@lru_cache(maxsize=_PLANS)
def _list_plan(
    model: type[Message], names: tuple[str, ...]
) -> tuple[tuple[Column, ...], tuple[tuple[TypeAdapter[Any], tuple[Column, ...]], ...]]:
    """Of a message with the columns `names`: those columns (the model's order), and those of
    each kind with the kind's validator."""
    present = tuple(c for c in spec(ROWS[model]) if c.name in names)
    kinds = tuple(
        (adapter, tuple(c for c in present if c.kind == kind))
        for kind, adapter in _ELEMENTS.items()
    )
    return present, tuple((adapter, cs) for adapter, cs in kinds if cs)


def _from_lists(
    model: type[Message], sensor_id: str, scan: int, lists: dict[str, list[Any]]
) -> Columns:
    """Columns from one list per present column: the types checked strictly, as the row model
    does (a number for a float, an integer for an int), every column of a kind at once, a
    value of a wrong type refused with its row; the float columns one block (None NaN)."""
    lengths = {len(v) for v in lists.values()}
    if len(lengths) != 1:
        raise DecodeError("column_length", f"{model.__name__}: columns of lengths {lengths}")
    (n,) = lengths
    if n > MAX_ROWS:
        raise DecodeError("too_large", f"{n} rows > {MAX_ROWS}")
    present, of_kinds = _list_plan(model, tuple(lists))
    wrong: list[tuple[int, RowRefusal]] = []  # (column, refusal): the first column first
    for adapter, of_kind in of_kinds:
        try:
            adapter.validate_python([lists[c.name] for c in of_kind], strict=True)
        except ValidationError as exc:
            for err in exc.errors(include_url=False):
                j, i = err["loc"][:2]
                assert isinstance(j, int)
                assert isinstance(i, int)
                c = of_kind[j]
                v = lists[c.name] = list(lists[c.name])
                if v[i] is not None:
                    v[i] = None
                    what = RowRefusal(i, None, "wrong_type", f"{c.name}: {err['msg']}")
                    wrong.append((present.index(c), what))
    data: dict[str, np.ndarray] = {}
    nulls: dict[str, np.ndarray] = {}
    floats = [c.name for c in present if c.kind == "float"]
    if floats:
        block = np.array([lists[k] for k in floats], dtype=np.float64).reshape(len(floats), n)
        data.update(zip(floats, block, strict=True))
        if np.isnan(block).any():
            for name in floats:
                if None in lists[name]:
                    nulls[name] = np.array([x is None for x in lists[name]], dtype=bool)
    for c in present:
        v = lists[c.name]
        if c.kind == "int":
            arr = np.array(v)
            if arr.dtype != np.int64:  # a null, or a number no int64 holds: its row refused
                wide = {
                    i
                    for i, x in enumerate(v)
                    if x is not None and not -INT64_MAX - 1 <= x <= INT64_MAX
                }
                wrong += [
                    (
                        present.index(c),
                        RowRefusal(
                            i, None, "out_of_range", f"{c.name}: {_what(c, 'out_of_range')}"
                        ),
                    )
                    for i in sorted(wide)
                ]
                nulls[c.name] = np.array([x is None for x in v], dtype=bool)
                arr = np.array(
                    [-1 if x is None or i in wide else x for i, x in enumerate(v)], dtype=np.int64
                )
            data[c.name] = arr
        elif c.kind == "str":
            data[c.name] = np.array(v, dtype=object)
        elif c.kind == "matrix":
            widths = {len(r) for r in v if r is not None}
            if len(widths) > 1 or not widths <= {4, 9}:
                raise DecodeError("wrong_type", f"{c.name}: rows of 4 or 9 numbers")
            k = widths.pop() if widths else 4
            arr = np.array([[math.nan] * k if r is None else r for r in v], float).reshape(-1, k)
            if None in v:
                nulls[c.name] = np.array([x is None for x in v], dtype=bool)
            data[c.name] = arr
    data = {c.name: data[c.name] for c in present}  # the model's column order
    refused = [r for _, r in sorted(wrong, key=lambda w: w[0])]
    return Columns.checked(
        model, sensor_id, scan, data, {k: m for k, m in nulls.items() if m.any()}, refused
    )


_ELEMENTS: dict[str, TypeAdapter[Any]] = {
    "float": TypeAdapter(list[list[float | None]]),
    "int": TypeAdapter(list[list[int | None]]),
    "str": TypeAdapter(list[list[str | None]]),
    "matrix": TypeAdapter(list[list[list[float] | None]]),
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
    """One IPC stream: the message's schema (with its `sensor_id` and `scan`) and one batch,
    each column made from its array as it is (a nullable float's NaN a null), then the end of
    the stream: what `RecordBatchStreamWriter` writes, byte for byte."""
    data = columns.data
    keys = tuple(data)
    plan = _arrow_out(columns.model, keys)
    arrays = []
    for name, kind, nullable in plan.columns:
        v = data[name]
        if kind == "float":
            arrays.append(pa.array(v, from_pandas=nullable))
        elif kind == "int":
            arrays.append(pa.array(v, type=_INT64))
        elif kind == "str":
            arrays.append(_strings(v))
        else:
            offsets = _list_offsets(len(v), v.shape[1])
            arrays.append(pa.ListArray.from_arrays(offsets, pa.array(v.ravel())))
    batch = pa.RecordBatch.from_arrays(arrays, schema=plan.schema)
    head = _schema_message(columns.model, keys, columns.sensor_id, columns.scan)
    return b"".join((head, batch.serialize(), _END_OF_STREAM))


def _strings(v: np.ndarray) -> pa.Array:
    """A string column as Arrow: one value held once (`constant`) repeated by Arrow, without
    reading each row's object (the same array, byte for byte); else each row's."""
    if v.strides == (0,) and len(v):
        return pa.repeat(_string_scalar(v[0]), len(v))
    return pa.array(v, type=_STRING)


_INT64, _STRING = pa.int64(), pa.string()  # (a type made per call costs a wrapper each)


@lru_cache(maxsize=64)
def _list_offsets(rows: int, k: int) -> pa.Array:
    """The offsets 0, k, 2k, ... of a list column of `rows` rows of k numbers each, as Arrow
    int32, kept: a scan's matrix column has the same few (rows, k) scan after scan."""
    return pa.array(np.arange(0, rows * k + 1, max(k, 1), dtype=np.int32), type=pa.int32())


@lru_cache(maxsize=_JSON_STRINGS)
def _string_scalar(value: str | None) -> pa.Scalar:
    """A string (or null) as an Arrow scalar, kept: a column of one value is mostly a status,
    a reason or a reference's id, the same few in scan after scan (a scalar costs about as
    much to make as the column it is repeated into)."""
    return pa.scalar(value, _STRING)


_END_OF_STREAM = b"\xff\xff\xff\xff\x00\x00\x00\x00"  # a continuation marker, length 0


@lru_cache(maxsize=64)
def _schema_message(
    model: type[Message], keys: tuple[str, ...], sensor_id: str, scan: int
) -> bytes:
    """The schema message of a stream of these columns of one sensor's scan (kept for the few
    latest scans: the parts of a scan that is written as its plots come share it)."""
    plan = _arrow_out(model, keys)
    meta = {**plan.meta, "sensor_id": sensor_id, "scan": str(scan)}
    return plan.schema.with_metadata(meta).serialize().to_pybytes()


@dataclass(frozen=True)
class _ArrowOut:
    """How to write a message's columns: each (name, kind, nullable), the schema
    of those fields (the contract's, with its metadata), the metadata as text."""

    columns: tuple[tuple[str, Kind, bool], ...]
    schema: pa.Schema
    meta: dict[str, str]


@lru_cache(maxsize=_PLANS)
def _arrow_out(model: type[Message], keys: tuple[str, ...]) -> _ArrowOut:
    """The plan of a message whose columns are `keys` (in any order: written in the model's)."""
    names = tuple(k for k in _kinds(model) if k in keys)
    base = arrow_schema(model)
    kinds = {c.name: c for c in spec(ROWS[model])}
    meta = {k.decode(): v.decode() for k, v in base.metadata.items()}
    return _ArrowOut(
        tuple((n, kinds[n].kind, kinds[n].nullable) for n in names),
        pa.schema([base.field(n) for n in names], metadata=meta),
        meta,
    )


def decode_arrow(model: type[Message], payload: bytes) -> Columns:
    """A columnar message from an Arrow IPC stream of one batch; DecodeError if not one. The
    float columns come out as one block (`to_tensor`), the others one by one."""
    batch = _arrow_batch(payload)
    schema = batch.schema
    meta = schema.metadata or {}
    message = meta.get(b"message")
    if message is not None and message != model.__name__.encode():
        what = message.decode(errors="replace")[:100]
        raise DecodeError("wrong_schema", f"an Arrow {what}, not {model.__name__}")
    try:
        version = int(meta.get(b"schema_version", b"%d" % COLUMNAR_VERSION).decode())
        scan = int(meta[b"scan"].decode()) if b"scan" in meta else None
    except ValueError:
        raise DecodeError("schema", f"{model.__name__}: metadata not an integer") from None
    sensor = meta.get(b"sensor_id")
    sensor_id = sensor if sensor is None else sensor.decode(errors="replace")  # then refused
    doc = {"schema_version": version, "sensor_id": sensor_id}
    doc["scan"] = scan
    sensor_id, scan_no = _scalars(doc, model)
    if batch.num_rows > MAX_ROWS:
        raise DecodeError("too_large", f"{batch.num_rows} rows > {MAX_ROWS}")
    names = tuple(schema.names)
    plan = _arrow_plan(model, names) if set(names) <= _kinds(model).keys() else None
    if plan is None or not (schema.equals(plan.schema) or schema.equals(plan.nullable)):
        batch = _arrow_typed(model, batch)
        plan = _arrow_plan(model, names)
    if plan.missing is not None:
        raise DecodeError("missing_field", f"{model.__name__}.{plan.missing}: missing")
    floats = batch.select(plan.floats)
    nulls: dict[str, np.ndarray] = {}
    try:
        tensor = floats.to_tensor(row_major=False)
    except pa.ArrowTypeError:  # a null: NaN in the block, and the column's null rows
        tensor = floats.to_tensor(null_to_nan=True, row_major=False)
        for name, col in zip(plan.float_names, floats.columns, strict=True):
            if col.null_count:
                nulls[name] = col.is_null().to_numpy(zero_copy_only=False)
    block = tensor.to_numpy().T  # a row per float column
    data: dict[str, np.ndarray] = dict(zip(plan.float_names, block, strict=True))
    for i, c in plan.others:
        col = batch.column(i)
        if col.null_count:
            nulls[c.name] = col.is_null().to_numpy(zero_copy_only=False)
        if c.kind == "int":
            data[c.name] = (col.fill_null(-1) if col.null_count else col).to_numpy()
        elif c.kind == "str":
            data[c.name] = col.to_numpy(zero_copy_only=False)
        else:
            data[c.name] = _arrow_matrix(c, col)
    stacked = block if plan.stacked else None  # as `checked` stacks them: not copied again
    return Columns.checked(model, sensor_id, scan_no, data, nulls, block=stacked)


def _arrow_batch(payload: bytes) -> pa.RecordBatch:
    """The rows of an IPC stream as one batch, checked (`_checked`). The usual stream, its
    schema message and one batch message (and the end marker), is read message by message, each
    only when of the type it must be (pyarrow takes any message for a schema without looking,
    and a forged type crashes the process); any other (several batches, a dictionary) by the
    stream reader, its batches joined (a writer makes one of each chunk of a table)."""
    try:
        stream = pa.BufferReader(payload)
        head = pa.ipc.read_message(stream)
        if head.type == "schema":
            schema = pa.ipc.read_schema(head)
            body = pa.ipc.read_message(stream)
            if body.type == "record batch" and len(payload) - stream.tell() <= len(_END_OF_STREAM):
                return _checked(pa.ipc.read_record_batch(_uncompressed(body), schema))
    except (pa.ArrowException, OSError, EOFError, UnicodeDecodeError):
        pass
    try:
        for message in pa.ipc.MessageReader.open_stream(payload):
            _uncompressed(message)
        batches = list(pa.ipc.open_stream(payload))
        if len(batches) > 1:
            table = pa.Table.from_batches(batches)
            batches = [
                pa.RecordBatch.from_arrays(
                    [c.combine_chunks() for c in table.columns], schema=table.schema
                )
            ]
        if batches:
            return _checked(batches[0])
        why = "a schema and no batch"
    except (pa.ArrowException, OSError, EOFError, UnicodeDecodeError) as exc:
        why = str(exc)
    raise DecodeError("invalid_arrow", f"not an Arrow IPC stream of a batch: {why}"[:300])


_U32, _I32, _U16 = (struct.Struct(f).unpack_from for f in ("<I", "<i", "<H"))  # flatbuffers'


def _uncompressed(message: pa.ipc.Message) -> pa.ipc.Message:
    """The message, unless its body is compressed (a record batch's or dictionary's flatbuffer
    header has a `compression`, field 3 of RecordBatch): each compressed buffer declares its
    decoded length, which pyarrow allocates as declared (40 KB of zstd held 10 million rows,
    460 MB and 1.3 s of CPU before the rows were counted). pyarrow verified the flatbuffer."""
    kind = message.type
    if kind != "record batch" and kind != "dictionary":
        return message
    m = message.metadata.to_pybytes()  # (a few hundred bytes)

    def field(t: int, i: int) -> int:  # where table t's field i is (t itself: absent)
        vtable = t - _I32(m, t)[0]
        return t + (_U16(m, vtable + 4 + 2 * i)[0] if 6 + 2 * i <= _U16(m, vtable)[0] else 0)

    header = field(_U32(m, 0)[0], 2)  # Message.header (the root table at its offset)
    batch = header + _U32(m, header)[0]
    if kind == "dictionary":
        data = field(batch, 1)  # DictionaryBatch.data
        batch = data + _U32(m, data)[0]
    if field(batch, 3) != batch:
        raise DecodeError("invalid_arrow", "a compressed Arrow body is not taken")
    return message


def _checked(batch: pa.RecordBatch) -> pa.RecordBatch:
    """A batch whose buffers hold what its messages say (`validate(full=True)`: pyarrow reads
    a batch's offsets and lengths as the stream gives them, and a stream that lies about them
    would be read out of bounds) and whose column names are text."""
    batch.validate(full=True)
    _ = batch.schema.names  # UnicodeDecodeError unless UTF-8
    return batch


def _arrow_matrix(c: Column, col: pa.ListArray) -> np.ndarray:
    """A matrix column (N, k), k 4 or 9 (a null row NaN)."""
    if not col.null_count and len(col):
        widths = np.diff(col.offsets.to_numpy())
        k = int(widths[0])
        if k in (4, 9) and bool((widths == k).all()):
            return col.flatten().to_numpy().reshape(-1, k)
    rows = col.to_pylist()
    sizes = {len(r) for r in rows if r is not None}
    if len(sizes) > 1 or not sizes <= {4, 9}:
        raise DecodeError("wrong_type", f"{c.name}: rows of 4 or 9 numbers")
    k = sizes.pop() if sizes else 4
    return np.array([[math.nan] * k if r is None else r for r in rows], float).reshape(-1, k)


@dataclass(frozen=True)
class _ArrowPlan:
    """How to read a batch whose columns are `names` (each a known column): its schema as the
    contract's fields (`schema`) or all nullable (`nullable`, a writer's default) without
    metadata, the float columns' indices (read as one block) and names, the others by index,
    and the first column the row model needs that is not there; whether the block is the one
    `Columns.checked` judges (`stacked`: the float columns in the model's order, no matrix)."""

    schema: pa.Schema
    nullable: pa.Schema
    floats: list[int]
    float_names: tuple[str, ...]
    others: tuple[tuple[int, Column], ...]
    missing: str | None
    stacked: bool


@lru_cache(maxsize=_PLANS)
def _arrow_plan(model: type[Message], names: tuple[str, ...]) -> _ArrowPlan:
    """The plan of a batch with columns `names` (each a column)."""
    columns = {c.name: c for c in spec(ROWS[model])}
    fields = [pa.field(n, columns[n].arrow_type(), nullable=columns[n].nullable) for n in names]
    floats = [i for i, n in enumerate(names) if columns[n].kind == "float"]
    others = tuple((i, columns[n]) for i, n in enumerate(names) if columns[n].kind != "float")
    missing = [c.name for c in columns.values() if c.name not in names and not c.nullable]
    float_names = tuple(names[i] for i in floats)
    in_model_order = float_names == tuple(n for n in _plan(model).names if n in float_names)
    return _ArrowPlan(
        pa.schema(fields),
        pa.schema([f.with_nullable(True) for f in fields]),
        floats,
        float_names,
        others,
        missing[0] if missing else None,
        in_model_order and not any(columns[n].kind == "matrix" for n in names),
    )


def _is_text(t: pa.DataType) -> bool:
    """Arrow's forms of text: string, large_string (pandas', polars'), string_view (polars'),
    and a dictionary of one of them (a pandas category)."""
    if pa.types.is_dictionary(t):
        return _is_text(t.value_type)
    return pa.types.is_string(t) or pa.types.is_large_string(t) or pa.types.is_string_view(t)


def _text_bytes(col: pa.Array) -> int:
    """The bytes a text column holds once cast to string. A dictionary's value, or a string
    view's bytes, may be every row's: 600 KB of a dictionary's one value of 100 KB took 2 GB
    and 3.8 s once cast, a payload of 4 MB would take 40 GB."""
    if pa.types.is_dictionary(col.type):
        if (size := _text_bytes(col.dictionary)) > codec.MAX_BATCH_BYTES:
            return size
        lengths = pc.binary_length(col.dictionary.cast(pa.large_string()))
        return int(pc.sum(lengths.take(col.indices)).as_py() or 0)
    if pa.types.is_string_view(col.type):  # a view: 16 bytes, its length the first 4
        lengths = np.frombuffer(col.buffers()[1], np.int32)[::4][col.offset : col.offset + len(col)]
        if col.null_count:  # (a null's view says nothing)
            lengths = lengths[col.is_valid().to_numpy(zero_copy_only=False)]
        return int(lengths.sum(dtype=np.int64))
    return col.nbytes


def _arrow_typed(model: type[Message], batch: pa.RecordBatch) -> pa.RecordBatch:
    """The batch with every column of its column's type (a number cast to the column's number
    type, a text to string: the forms the writers of Arrow use); DecodeError for a column that
    is not one, or of a type that is not its own."""
    columns = {c.name: c for c in spec(ROWS[model])}
    arrays = []
    for i, name in enumerate(batch.schema.names):
        c = columns.get(name)
        if c is None:
            raise DecodeError("unknown_field", f"{model.__name__}.{name}: not a column")
        col, want = batch.column(i), c.arrow_type()
        if col.type != want:
            numeric = pa.types.is_floating(col.type) or pa.types.is_integer(col.type)
            text = _is_text(col.type) and c.kind == "str"
            if not (numeric and c.kind in ("float", "int")) and not text:
                raise DecodeError("wrong_type", f"{name}: {col.type}, not {want}")
            if text and (size := _text_bytes(col)) > codec.MAX_BATCH_BYTES:
                raise DecodeError("too_large", f"{name}: {size} bytes of text once cast")
            try:
                col = col.cast(want)  # safe: a value the column's type cannot hold is refused
            except pa.ArrowInvalid as exc:
                raise DecodeError("wrong_type", f"{name}: {exc}"[:300]) from None
        arrays.append(col)
    return pa.RecordBatch.from_arrays(arrays, names=batch.schema.names)


def of_rows(model: type[Message], sensor_id: str, scan: int, rows: Iterable[Message]) -> Columns:
    """Validated row messages (e.g. a row-wise RadarScan's plots) as columns, checked again
    (cheap) so that every columnar message in memory passed the same checks."""
    values = [r.__dict__ for r in rows]
    lists: dict[str, list[Any]] = {}
    for c in spec(ROWS[model]):
        column = [v[c.name] for v in values]
        if c.nullable and column.count(None) == len(column):
            continue
        if c.kind == "matrix":
            column = [None if m is None else [x for row in m for x in row] for m in column]
        lists[c.name] = column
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
    if columnar is None:
        return codec.decode(model, payload, encoding_text)
    if encoding_text == codec.encoding(model):
        return _row_wise(model, payload, encoding_text)
    if len(payload) > codec.MAX_BATCH_BYTES:
        raise DecodeError("too_large", f"{len(payload)} bytes > {codec.MAX_BATCH_BYTES}")
    if encoding_text == ARROW_ENCODING:
        return decode_arrow(columnar, payload)
    if encoding_text == codec.encoding(columnar):
        return decode_json(columnar, payload)
    if encoding_text not in (None, "application/json", codec.DEFAULT_ENCODING):
        wanted = f"{codec.encoding(model)!r}, {codec.encoding(columnar)!r} or {ARROW_ENCODING!r}"
        raise DecodeError("wrong_encoding", f"encoding {encoding_text[:100]!r}, not {wanted}")
    try:  # parsed once: a columnar document goes on as it is
        doc = pydantic_core.from_json(payload, allow_inf_nan=True)
    except ValueError:
        doc = None
    if isinstance(doc, dict) and doc.get("schema_version") == COLUMNAR_VERSION:
        return decode_json(columnar, payload, doc)
    return _row_wise(model, payload, encoding_text)


def _row_wise(model: type[Message], payload: bytes, encoding_text: str | None) -> Message | Columns:
    """A row-wise scan (`model` in FORM): the message; or, when the fault is some of its plots
    alone, its columns with those plots refused (each with the reason it would have on its own,
    a plot of another sensor or scan `schema`) and the others kept, as in the columnar forms:
    a bad plot costs itself, not its scan. `schema_version` 1 says that it came as rows."""
    try:
        return codec.decode(model, payload, encoding_text)
    except DecodeError as whole:
        if whole.reason in ("too_large", "wrong_encoding", "invalid_json"):
            raise
        try:
            doc = pydantic_core.from_json(payload, allow_inf_nan=True)
            rows = doc["plots"]
            empty = pydantic_core.to_json({**doc, "plots": []})
        except (ValueError, TypeError, KeyError):
            raise whole from None
        if not isinstance(rows, list) or len(rows) > MAX_ROWS:
            raise whole from None
        scan: Any = codec.decode(model, empty)  # a fault of the scan's own: refused whole
        row_model = ROWS[FORM[model]]
        sensor_id, scan_no = scan.sensor_id, scan.scan
        plots, refused = [], []
        for i, row in enumerate(rows):
            plot_id = row.get("plot_id") if isinstance(row, dict) else None
            plot_id = plot_id if type(plot_id) is int and plot_id >= 0 else None
            try:
                plot: Any = codec.decode(
                    row_model, pydantic_core.to_json(row, inf_nan_mode="constants")
                )
            except DecodeError as exc:
                refused.append(RowRefusal(i, plot_id, exc.reason, exc.detail))
                continue
            if (plot.sensor_id, plot.scan) != (sensor_id, scan_no):
                detail = f"not of sensor {sensor_id} scan {scan_no}"
                refused.append(RowRefusal(i, plot_id, "schema", detail))
                continue
            plots.append(plot)
        batch = of_rows(FORM[model], sensor_id, scan_no, plots)  # repeated plot ids refused
        if not refused and not batch.refused:
            raise whole from None
        return replace(batch, refused=(*refused, *batch.refused), schema_version=SCHEMA_VERSION)


def encode(columns: Columns, arrow: bool) -> tuple[bytes, str]:
    """A columnar message's payload and zenoh encoding: Arrow IPC or JSON."""
    if arrow:
        return encode_arrow(columns), ARROW_ENCODING
    return encode_json(columns), codec.encoding(columns.model)
