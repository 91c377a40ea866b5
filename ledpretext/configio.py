"""Nested config dataclasses to and from plain JSON-able dicts (checkpoints, job store, web forms)."""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import io
import textwrap
import threading
import tokenize
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from ledpretext.errors import ConfigError

T = TypeVar("T")


def to_dict(obj: Any) -> Any:
    """A dataclass (nested) as JSON-able values: Paths become strings, tuples lists."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, tuple | list):
        return [to_dict(x) for x in obj]
    if isinstance(obj, dict):
        return {str(k): to_dict(v) for k, v in obj.items()}
    return obj


def flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    """A nested `to_dict` value as {"optim.epochs": 12, ...}: one dotted path per leaf."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out |= flatten(value, f"{prefix}{key}.")
        else:
            out[f"{prefix}{key}"] = value
    return out


def from_dict(cls: type[T], data: Any, prefix: str = "") -> T:
    """Build `cls` from `to_dict` output; unknown keys and bad types raise ConfigError naming the field."""
    if not isinstance(data, dict):
        raise ConfigError(f"expected an object, got {type(data).__name__}", field=prefix or None)
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(data) - names
    if unknown:
        field = f"{prefix}{sorted(unknown)[0]}"
        raise ConfigError(f"unknown field (known: {', '.join(sorted(names))})", field=field)
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _convert(hints[name], value, f"{prefix}{name}")
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(str(exc), field=prefix.rstrip(".") or None) from exc
    except ConfigError as exc:  # a __post_init__ check names its field relative to `cls`
        field = f"{prefix}{exc.field}" if exc.field else prefix.rstrip(".") or None
        raise ConfigError(exc.problem.removeprefix(f"{exc.field}: "), field=field) from exc


def _convert(tp: Any, value: Any, field: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Annotated:
        return _convert(args[0], value, field)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value, field)
            except ConfigError as exc:
                errors.append(exc)
        raise errors[0] if errors else ConfigError("bad value", field=field)
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"must be one of {list(args)}, got {value!r}", field=field)
        return value
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, prefix=f"{field}.")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"expected a list, got {value!r}", field=field)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], x, field) for x in value)
        if len(args) != len(value):
            raise ConfigError(f"expected {len(args)} values, got {len(value)}", field=field)
        return tuple(_convert(a, x, field) for a, x in zip(args, value, strict=True))
    if origin in (list, dict):
        return value
    if tp is Path:
        if not isinstance(value, str | Path):
            raise ConfigError(f"expected a path, got {value!r}", field=field)
        return Path(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"expected true/false, got {value!r}", field=field)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"expected an integer, got {value!r}", field=field)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"expected a number, got {value!r}", field=field)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"expected a string, got {value!r}", field=field)
        return value
    return value


_PARSE_LOCK = threading.Lock()


def field_docs(cls: type) -> dict[str, str]:
    """Each field's comment in `cls`'s source: the one on its line(s), else the block above it.

    The config dataclasses document every default in a comment (not a docstring), as nanoGPT's
    config does; a generated form (the dashboard's Train form) shows these as its help texts.
    """
    # CPython 3.11's parser is not safe to run from two threads at once ("AST constructor
    # recursion depth mismatch"): a server answering two form requests together would hit it.
    with _PARSE_LOCK:
        return dict(_field_docs(cls))


@functools.lru_cache(maxsize=64)
def _field_docs(cls: type) -> dict[str, str]:
    try:
        lines, _ = inspect.getsourcelines(cls)
    except (OSError, TypeError):
        return {}
    source = textwrap.dedent("".join(lines))
    comments: dict[int, str] = {}  # line (1-based in `source`) -> comment text
    code_lines: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
        elif tok.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT):
            code_lines.update(range(tok.start[0], tok.end[0] + 1))
    out: dict[str, str] = {}
    body = ast.parse(source).body[0]
    # A comment block above a field also covers the fields of the same type right below it.
    block, block_end, block_type = "", -1, ""
    for node in getattr(body, "body", []):
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            block_end = -1
            continue
        annotation = ast.dump(node.annotation)
        end = node.end_lineno or node.lineno
        inline = [comments[n] for n in range(node.lineno, end + 1) if n in comments]
        above = []
        n = node.lineno - 1
        while n in comments and n not in code_lines:  # a comment block of its own lines
            above.insert(0, comments[n])
            n -= 1
        if above:
            block, block_type = " ".join(above), annotation
        elif node.lineno != block_end + 1 or annotation != block_type:
            block = ""
        block_end = end
        text = " ".join(inline) or block
        if text:
            out[node.target.id] = text
    return out
