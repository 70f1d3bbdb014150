"""One table of everything known per image, and one filter language over it.

``sample_table`` joins the catalog, the computed labels, the user labels (one boolean ``tag_<name>`` column
per tag) and, when present, the registration status. ``select`` evaluates a filter expression over it, e.g.::

    cloud_cover < 30 and 12 <= time_of_day <= 17 and not tag_snow
    is_primary and registered and sun_altitude > 10
    "2024-03-01" <= date <= "2024-06-30"
    session in [3, 4, 5] and contains(camera, "iPhone") and notna(cloud_cover)

The same expression is ``ptl timelapse --where``, ``ptl_core.timelapse``'s filter argument and what the widgets
take, so a selection made in one place means the same everywhere. The language looks like Python (and like the
pandas expressions it replaces) but is not run as Python: ``parse_filter`` parses it with ``ast`` and refuses
every construct outside a short list (see ``select``), and the evaluator knows nothing but the table's columns.
A filter typed into a shared notebook or a served app therefore cannot reach modules, files or processes.
"""

from __future__ import annotations

import ast
import operator
import os
import re

import numpy as np
import pandas as pd

from .project import Project, as_project
from .user_labels import normalise_tag, parse_tags, read_user_labels


def tag_column(tag: str) -> str:
    """The boolean column name for a tag: ``'Snow day'`` -> ``'tag_snow_day'`` (tags normalised as stored)."""
    try:
        return f"tag_{normalise_tag(tag)}"
    except ValueError:  # no letters or digits: a column name that no stored tag can have
        return "tag_empty"


def tag_columns(user_labels: pd.DataFrame, image_ids: pd.Series) -> pd.DataFrame:
    """One boolean column per tag, aligned with ``image_ids``, plus ``tags`` and ``note``."""
    out = pd.DataFrame(index=image_ids.index)
    out["tags"] = ""
    out["note"] = ""
    if user_labels is None or user_labels.empty:
        return out
    ul = user_labels.drop_duplicates("image_id", keep="last").set_index("image_id")
    tags = image_ids.map(ul["tags"]).fillna("").astype(str)
    out["tags"] = tags.to_numpy()
    if "note" in ul:
        out["note"] = image_ids.map(ul["note"]).fillna("").astype(str).to_numpy()
    all_tags = sorted({t for cell in ul["tags"] for t in parse_tags(cell)})
    lists = tags.map(parse_tags)
    for t in all_tags:
        out[tag_column(t)] = lists.map(lambda lst, t=t: t in lst).to_numpy(bool)
    return out


def sample_table(project: Project | str | os.PathLike | pd.DataFrame) -> pd.DataFrame:
    """Catalog + labels + user-label tags (+ registration status) in one frame, one row per image.

    Also adds ``date`` (local calendar date as a string ``YYYY-MM-DD``) and ``year`` for date filters.
    A DataFrame argument is taken as a catalog (labels already merged or not).
    """
    if isinstance(project, pd.DataFrame):
        df = project.copy()
        proj = None
    else:
        proj = as_project(project)
        df = proj.read("catalog")
        if proj.has("labels"):
            labels = proj.read("labels").drop(columns=["session", "lat", "lon"], errors="ignore")
            df = df.merge(labels, on="image_id", how="left")
    if proj is not None:
        ul = read_user_labels(proj)  # clear message for a damaged file, which is left as is
    else:
        ul = None
    tags = tag_columns(ul, df["image_id"])
    for c in tags.columns:
        if c not in ("tags", "note") or c not in df:
            df[c] = tags[c].to_numpy()
    if proj is not None and proj.has("registration"):
        reg = proj.read("registration")[["image_id", "registered", "hops", "component"]]
        df = df.merge(reg, on="image_id", how="left")
        df["registered"] = df["registered"].fillna(False).astype(bool)
    elif "registered" not in df:
        df["registered"] = False
    if "time" in df:
        offset = pd.to_timedelta(df.get("utc_offset", pd.Series(0.0, index=df.index)).fillna(0.0), unit="min")
        local = pd.to_datetime(df["time"], utc=True).dt.tz_localize(None) + offset.to_numpy()
        df["date"] = local.dt.strftime("%Y-%m-%d")
        df["year"] = local.dt.year.astype("int64")
    return df


class FilterError(ValueError):
    """A filter expression could not be evaluated (the message names the offending part and lists the columns)."""


# -- the filter language -----------------------------------------------------------------------------------
#
# An expression is parsed with ``ast`` and evaluated node by node over the table's columns. Only the node types
# below are known; anything else (attribute access, subscripts, lambdas, comprehensions, ``@name`` locals, calls
# to anything but FUNCTIONS) is refused with a FilterError naming it, before any of it runs. Nothing is looked up
# in a namespace but the table's columns, so no expression can reach Python objects, modules or the file system.

MAX_FILTER_LENGTH = 2000
MAX_FILTER_NODES = 500

_COMPARE = {ast.Eq: operator.eq, ast.NotEq: operator.ne, ast.Lt: operator.lt, ast.LtE: operator.le,
            ast.Gt: operator.gt, ast.GtE: operator.ge}
_ARITH = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv,
          ast.FloorDiv: operator.floordiv, ast.Mod: operator.mod, ast.Pow: operator.pow}
_NODES = (ast.Expression, ast.BoolOp, ast.And, ast.Or, ast.UnaryOp, ast.Not, ast.USub, ast.UAdd, ast.BinOp,
          ast.Compare, ast.In, ast.NotIn, ast.Name, ast.Load, ast.Constant, ast.List, ast.Tuple, ast.Call,
          *_COMPARE, *_ARITH)
FUNCTIONS = {
    "between": "between(x, low, high): low <= x <= high",
    "contains": "contains(text_column, 'text'): the text occurs in it (literal, case-sensitive)",
    "startswith": "startswith(text_column, 'text')",
    "endswith": "endswith(text_column, 'text')",
    "isna": "isna(x): the value is unknown (NaN, empty)",
    "notna": "notna(x): the value is known",
}
_WHAT = {ast.Attribute: "attribute access", ast.Subscript: "indexing", ast.Lambda: "lambda",
         ast.IfExp: "if-else", ast.Dict: "a dict", ast.Set: "a set", ast.ListComp: "a comprehension",
         ast.GeneratorExp: "a generator", ast.SetComp: "a comprehension", ast.DictComp: "a comprehension",
         ast.NamedExpr: "assignment (:=)", ast.Starred: "*unpacking", ast.JoinedStr: "an f-string",
         ast.Await: "await", ast.Yield: "yield", ast.keyword: "a keyword argument"}


def _part(expr: str, node: ast.AST) -> str:
    return ast.get_source_segment(expr, node) or type(node).__name__


class _Evaluator:
    """Evaluates one parsed filter over ``frame``'s columns (see the module docstring for the language)."""

    def __init__(self, expr: str, frame: pd.DataFrame):
        self.expr = expr
        self.frame = frame

    def fail(self, node: ast.AST, why: str) -> FilterError:
        return FilterError(f"filter {self.expr!r}: {why} in {_part(self.expr, node)!r}")

    def check(self, tree: ast.AST) -> None:
        """Refuse every node type outside the language before evaluating anything."""
        nodes = list(ast.walk(tree))
        if len(nodes) > MAX_FILTER_NODES:
            raise FilterError(f"filter is too long ({len(nodes)} parts, at most {MAX_FILTER_NODES})")
        # constructs outside the language first (they name the problem best), then the calls
        for node in sorted(nodes, key=lambda n: isinstance(n, ast.Call)):
            if not isinstance(node, _NODES):
                what = _WHAT.get(type(node), type(node).__name__)
                hint = " (use contains(x, 'text'), isna(x), between(x, a, b))" \
                    if isinstance(node, ast.Attribute) else ""
                raise self.fail(node, f"{what} is not allowed{hint}")
            if isinstance(node, ast.Constant) and not isinstance(node.value, (bool, int, float, str)):
                raise self.fail(node, f"constant {node.value!r} is not a number, text or True/False")
            if isinstance(node, ast.Call):
                if isinstance(node.func, ast.Attribute):
                    raise self.fail(node, "attribute access is not allowed (use contains(x, 'text'), "
                                          "startswith(x, 'text'), isna(x), between(x, a, b))")
                if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
                    name = node.func.id if isinstance(node.func, ast.Name) else _part(self.expr, node.func)
                    raise self.fail(node, f"function {name!r} is not allowed (known: {', '.join(FUNCTIONS)})")
                if node.keywords:
                    raise self.fail(node, "keyword arguments are not allowed")

    def value(self, node: ast.AST):
        method = getattr(self, "_" + type(node).__name__.lower())
        return method(node)

    # -- leaves
    def _expression(self, node: ast.Expression):
        return self.value(node.body)

    def _constant(self, node: ast.Constant):
        return node.value

    def _name(self, node: ast.Name):
        if node.id in self.frame.columns:
            return self.frame[node.id]
        if re.fullmatch(r"tag_[0-9a-z_]+", node.id):
            # a tag nobody used yet: no photo has it
            return pd.Series(False, index=self.frame.index)
        cols = ", ".join(str(c) for c in self.frame.columns)
        raise FilterError(f"cannot evaluate filter {self.expr!r}: unknown column {node.id!r}. Columns: {cols}")

    def _list(self, node: ast.List | ast.Tuple):
        out = []
        for elt in node.elts:
            if not isinstance(elt, ast.Constant) and not (isinstance(elt, ast.UnaryOp)
                                                          and isinstance(elt.operand, ast.Constant)):
                raise self.fail(elt, "a list may hold only numbers, text and True/False")
            out.append(self.value(elt))
        return out

    _tuple = _list

    # -- logic
    def boolean(self, node: ast.AST) -> pd.Series:
        v = self.value(node)
        if isinstance(v, (bool, np.bool_)):
            return pd.Series(bool(v), index=self.frame.index)
        if isinstance(v, pd.Series):
            if v.dtype == bool:
                return v
            if v.dtype == object or str(v.dtype) == "boolean":
                known = v.dropna()
                if known.map(lambda x: isinstance(x, (bool, np.bool_))).all():
                    return v.map(lambda x: bool(x) if isinstance(x, (bool, np.bool_)) else False).astype(bool)
        raise self.fail(node, "this is not True/False per row (compare it, e.g. x > 0)")

    def _boolop(self, node: ast.BoolOp):
        parts = [self.boolean(v) for v in node.values]
        combine = operator.and_ if isinstance(node.op, ast.And) else operator.or_
        out = parts[0]
        for p in parts[1:]:
            out = combine(out, p)
        return out

    def _unaryop(self, node: ast.UnaryOp):
        if isinstance(node.op, ast.Not):
            return ~self.boolean(node.operand)
        v = self.number(node.operand)
        return -v if isinstance(node.op, ast.USub) else v

    # -- numbers and comparisons
    def number(self, node: ast.AST):
        v = self.value(node)
        if isinstance(v, bool) or isinstance(v, str) or isinstance(v, list):
            raise self.fail(node, "arithmetic needs numbers")
        if isinstance(v, pd.Series) and not (pd.api.types.is_numeric_dtype(v) and v.dtype != bool):
            raise self.fail(node, f"arithmetic needs numbers, not {v.dtype} values")
        # numbers as float64: no unbounded Python integers (9 ** 9 ** 9)
        return v.astype(np.float64) if isinstance(v, pd.Series) else np.float64(v)

    def _binop(self, node: ast.BinOp):
        a, b = self.number(node.left), self.number(node.right)
        with np.errstate(all="ignore"):
            return _ARITH[type(node.op)](a, b)

    def _compare(self, node: ast.Compare):
        out = None
        left_node, left = node.left, self.value(node.left)
        for op, right_node in zip(node.ops, node.comparators, strict=True):
            right = self.value(right_node)
            if isinstance(op, (ast.In, ast.NotIn)):
                if not isinstance(right, list) or not isinstance(left, pd.Series):
                    raise self.fail(node, "`in` takes a column on the left and a list like [1, 2] on the right")
                res = left.isin(right)
                if isinstance(op, ast.NotIn):
                    res = ~res
            else:
                if isinstance(left, list) or isinstance(right, list):
                    raise self.fail(node, "a list can only follow `in` or `not in`")
                try:
                    res = _COMPARE[type(op)](left, right)
                except (TypeError, ValueError) as exc:
                    raise self.fail(node, f"cannot compare {_part(self.expr, left_node)!r} with "
                                          f"{_part(self.expr, right_node)!r} ({exc})") from None
            if not isinstance(res, pd.Series):
                res = pd.Series(bool(res), index=self.frame.index)
            out = res if out is None else out & res
            left_node, left = right_node, right
        return out.fillna(False).astype(bool) if out.dtype != bool else out

    # -- functions
    def _call(self, node: ast.Call):
        name = node.func.id
        args = node.args
        want = {"between": 3, "isna": 1, "notna": 1}.get(name, 2)
        if len(args) != want:
            raise self.fail(node, f"{FUNCTIONS[name]} takes {want} argument(s)")
        first = self.value(args[0])
        if not isinstance(first, pd.Series):
            raise self.fail(node, f"the first argument of {name} must be a column")
        if name in ("isna", "notna"):
            missing = first.isna()
            if pd.api.types.is_string_dtype(first) or first.dtype == object:
                missing |= first.astype(str).where(first.notna(), "") == ""  # empty text is unknown too
            return missing.astype(bool) if name == "isna" else ~missing.astype(bool)
        if name == "between":
            lo, hi = self.value(args[1]), self.value(args[2])
            try:
                return (first >= lo) & (first <= hi)
            except TypeError as exc:
                raise self.fail(node, f"cannot compare ({exc})") from None
        text = self.value(args[1])
        if not isinstance(text, str):
            raise self.fail(node, f"{name} looks for text: give it in quotes")
        strings = first.astype(str).where(first.notna(), "")
        if name == "contains":
            return strings.str.contains(text, regex=False)
        return getattr(strings.str, name)(text)


def parse_filter(where: str) -> ast.Expression:
    """Parse and check a filter expression without evaluating it (FilterError naming what is not allowed)."""
    expr = str(where)
    if len(expr) > MAX_FILTER_LENGTH:
        raise FilterError(f"filter is too long ({len(expr)} characters, at most {MAX_FILTER_LENGTH})")
    if "@" in expr:
        raise FilterError(f"filter {expr!r}: '@name' (a Python variable) is not allowed; use column names")
    try:
        tree = ast.parse(expr.strip(), mode="eval")
    except SyntaxError as exc:
        where_at = f" at {exc.text.strip()[max(0, (exc.offset or 1) - 1):][:20]!r}" if exc.text else ""
        raise FilterError(f"filter {expr!r} is not a valid expression ({exc.msg}{where_at})") from None
    except (ValueError, RecursionError, MemoryError) as exc:
        raise FilterError(f"filter {expr!r} cannot be parsed ({exc.__class__.__name__})") from None
    _Evaluator(expr.strip(), pd.DataFrame()).check(tree)
    return tree


def select(df: pd.DataFrame, where: str | None) -> pd.DataFrame:
    """Rows of ``df`` matching the filter expression ``where`` (all rows when empty).

    The language (``ptl timelapse --where``, the widgets' ``select``): column names; numbers, 'text', True and
    False; comparisons, chained too (``12 <= time_of_day <= 17``); ``and``, ``or``, ``not``; ``+ - * / // % **``;
    ``x in [1, 2]`` and ``not in``; the functions ``between(x, lo, hi)``, ``contains(col, 'text')``,
    ``startswith``, ``endswith``, ``isna(x)`` and ``notna(x)``. Anything else (attribute access, indexing,
    ``@variables``, other calls) raises FilterError naming it; nothing in the text is ever run as Python.
    Unknown ``tag_<name>`` columns are taken as all False, so filtering on a tag nobody used yet selects nothing
    instead of failing.
    """
    if where is None or not str(where).strip():
        return df
    tree = parse_filter(where)
    try:
        mask = _Evaluator(str(where).strip(), df).boolean(tree.body)
    except FilterError:
        raise
    except RecursionError:
        raise FilterError(f"filter {where!r} is nested too deeply") from None
    return df[mask.to_numpy(dtype=bool)]


def select_sessions(df: pd.DataFrame, where: str | None) -> np.ndarray:
    """Sorted session numbers with at least one image matching ``where``."""
    return np.unique(select(df, where)["session"].to_numpy())
