"""The one page envelope of every list the API answers, `{items, next_cursor}`, and the keyset pagination behind it.

A cursor is opaque to callers: base64url of a JSON list, the name of the list and order it was made for, then the
last row's sort key (the order's columns; the last is unique, the row id). The next page is the rows strictly past
that key, so pages stay consistent while rows are added or removed between requests (an offset would skip or repeat
rows). A cursor that is not one of ours, or was made for another list or order, is a 422 naming `cursor`.
"""
from __future__ import annotations

import base64
import binascii
import datetime as dt
import json
import math
from dataclasses import dataclass
from typing import Annotated, Any, Callable, Generic, Sequence, TypeVar

from fastapi import HTTPException, Query
from pydantic import BaseModel, Field
from sqlalchemy import Connection, Select, and_, bindparam, or_, tuple_
from sqlalchemy.orm import Session

T = TypeVar("T")

MAX_LIMIT = 1000
Limit = Annotated[int, Query(ge=1, le=MAX_LIMIT, description=f"page size: at most this many items (1 to {MAX_LIMIT})")]
Cursor = Annotated[str | None, Query(max_length=500, description="`next_cursor` of the previous page (omit for the "
                                                                  "first page)")]
_INT64 = 2**63 - 1


class Page(BaseModel, Generic[T]):
    """One page of a list: follow `next_cursor` until it is null to have every item, in a stable order."""
    items: list[T]
    next_cursor: str | None = Field(description="pass as `cursor` for the next page; null on the last page")


def bad_cursor(msg: str = "not a cursor from this API") -> HTTPException:
    return HTTPException(422, detail=[{"loc": ["query", "cursor"], "msg": msg, "type": "value_error"}])


def int_value(v: Any) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or abs(v) > _INT64:
        raise ValueError(v)
    return v


def number_value(v: Any) -> float | int:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
        raise ValueError(v)
    return v


def date_value(v: Any) -> dt.date:
    if not isinstance(v, str):
        raise ValueError(v)
    return dt.date.fromisoformat(v)


@dataclass(frozen=True)
class Key:
    """One column of a list's order. value: the row's value, as the cursor stores it (JSON); parse: a cursor's
    value back to one to compare the column with (ValueError when it cannot be one)."""
    column: Any
    value: Callable[[Any], Any]
    desc: bool = False
    parse: Callable[[Any], Any] = number_value


def id_key(column, desc: bool = False) -> Key:
    return Key(column, lambda row: row.id, desc, int_value)


@dataclass(frozen=True)
class Order:
    """How a list is ordered; `name` ties a cursor to it (a list and, where it has a choice, the order asked for)."""
    name: str
    keys: Sequence[Key]

    def encode(self, row) -> str:
        raw = json.dumps([self.name, *(k.value(row) for k in self.keys)], separators=(",", ":")).encode()
        return base64.urlsafe_b64encode(raw).decode().rstrip("=")

    def decode(self, cursor: str) -> list:
        try:
            got = json.loads(base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)))
        except (binascii.Error, ValueError, UnicodeDecodeError):
            raise bad_cursor() from None
        if not isinstance(got, list) or not got or not isinstance(got[0], str):
            raise bad_cursor()
        if got[0] != self.name:
            raise bad_cursor(f"the cursor was made for another list or order ({got[0][:100]}), not {self.name}")
        if len(got) != 1 + len(self.keys):
            raise bad_cursor()
        try:
            return [k.parse(v) for k, v in zip(self.keys, got[1:])]
        except (TypeError, ValueError):
            raise bad_cursor() from None

    def after(self, q: Select, cursor: str | None) -> Select:
        """`q` ordered, and past the cursor's row when there is one."""
        if cursor is not None:
            q = self._past(q, self.decode(cursor))
        return self._ordered(q)

    def _past(self, q: Select, values: Sequence) -> Select:
        """`q` past the row whose sort key is `values` (literal values, or bind parameters)."""
        if len({k.desc for k in self.keys}) == 1:  # one direction: a row comparison, which an index serves
            cols, vals = tuple_(*(k.column for k in self.keys)), tuple_(*values)
            return q.where(cols < vals if self.keys[0].desc else cols > vals)
        past = []  # mixed directions: past on the first key that differs
        for i, k in enumerate(self.keys):
            same = [self.keys[j].column == values[j] for j in range(i)]
            past.append(and_(*same, k.column < values[i] if k.desc else k.column > values[i]))
        return q.where(or_(*past))

    def _ordered(self, q: Select) -> Select:
        return q.order_by(*(k.column.desc() if k.desc else k.column.asc() for k in self.keys))

    def statement(self, q: Select, with_cursor: bool) -> Select:
        """`after` and the page's limit as one statement with bind parameters, for a hot list to build once (per
        combination of its filters) and run with `params(cursor, limit)`: no statement built, no cache key
        computed per request. `q`'s own filters take bind parameters too."""
        if with_cursor:
            q = self._past(q, [bindparam(f"after_{i}") for i in range(len(self.keys))])
        return self._ordered(q).limit(bindparam("page_limit"))

    def params(self, cursor: str | None, limit: int) -> dict:
        """The bind parameters of `statement(q, cursor is not None)`: a page of `limit` + 1 rows (see `cut`)."""
        values = self.decode(cursor) if cursor is not None else ()
        return {"page_limit": limit + 1, **{f"after_{i}": v for i, v in enumerate(values)}}

    def page(self, session: Session, q: Select, cursor: str | None, limit: int) -> tuple[list, str | None]:
        """Up to `limit` rows of `q` past the cursor, and the cursor of the next page (None on the last)."""
        rows = list(session.scalars(self.after(q, cursor).limit(limit + 1)))
        return self.cut(rows, limit)

    def page_built(self, conn: Connection, stmt: Select, params: dict, cursor: str | None,
                   limit: int) -> tuple[list, str | None]:
        """`page` for a Core statement from `statement` on a connection (`Db.core`): rows, not ORM objects
        (`params`: the bind parameters of its filters)."""
        return self.cut(conn.execute(stmt, {**params, **self.params(cursor, limit)}).all(), limit)

    def cut(self, rows: list, limit: int) -> tuple[list, str | None]:
        """The first `limit` of `rows` (fetched `limit + 1`, in this order) and the next page's cursor."""
        if len(rows) > limit:
            rows = rows[:limit]
            return rows, self.encode(rows[-1])
        return rows, None
