"""Typed, frozen configuration dataclasses parsed from TOML tables.

Every option is a dataclass field with a default and a comment (its `help` metadata) that gives the unit.
Values are parsed, never evaluated: ints become floats where a float is expected, lists become tuples,
strings are checked against enumerations. Unknown keys are an error that lists the known ones.
"""

from __future__ import annotations

import dataclasses
import enum
import re
import types
import typing
from pathlib import Path
from typing import Any

from .errors import ConfigError


def option(default: Any, help: str, **kw):
    """A config field with its default and a one-line description (unit included)."""
    if isinstance(default, (list, dict, set)):
        raise TypeError("use a tuple for sequence defaults so the config stays frozen and hashable")
    return dataclasses.field(default=default, metadata={"help": help, **kw})


def group(cls: type, help: str = ""):
    """A field holding a whole options dataclass of a maths package (e.g. adjustment.options.AdjustmentOptions)
    whose fields are options of the same table: the stage config contains the maths options instead of
    inheriting them. Its fields with metadata hidden=True are not options of the table."""
    return dataclasses.field(default_factory=cls, metadata={"group": True, "help": help})


def _is_group(f) -> bool:
    return bool(f.metadata.get("group"))


def _table_fields(cls) -> list:
    """The options of a table: the config's own fields and its groups' fields (flattened, hidden ones left out)."""
    out = []
    for f in dataclasses.fields(cls):
        if _is_group(f):
            out += [g for g in _table_fields(f.type if isinstance(f.type, type) else typing.get_type_hints(cls)[f.name])
                    if not g.metadata.get("hidden")]
        else:
            out.append(f)
    return out


def line_of_key(text: str, table: str | None, key: str | None) -> int | None:
    """1-based line of `key` inside `[table]` of a TOML text (or of the table header), for messages."""
    lines = text.splitlines()
    in_table = table is None
    header = re.compile(r"^\s*\[\s*([^\]]+?)\s*\]\s*(#.*)?$")
    for i, line in enumerate(lines, 1):
        m = header.match(line)
        if m:
            in_table = m.group(1) == table
            if in_table and key is None:
                return i
            continue
        if in_table and key is not None and re.match(rf"^\s*\"?{re.escape(key)}\"?\s*=", line):
            return i
    return None


def _convert(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(value, a, where)
            except ConfigError as e:
                errors.append(e.problem)
        raise ConfigError(f"{where}: {errors[0] if errors else 'bad value'}")
    if tp is Any:
        return value
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            known = ", ".join(repr(m.value) for m in tp)
            raise ConfigError(f"{where}: {value!r} is not one of {known}") from None
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], where) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(v, a, where) for v, a in zip(value, args))
    raise ConfigError(f"{where}: unsupported option type {tp!r}")


def parse_config(cls, table: dict | None, source: str | Path = "<config>", table_name: str | None = None,
                 text: str | None = None):
    """Build the frozen dataclass `cls` from a TOML table; unknown keys and bad values raise ConfigError."""
    table = dict(table or {})
    hints = typing.get_type_hints(cls)
    known = [f.name for f in _table_fields(cls)]
    prefix = f"[{table_name}] " if table_name else ""
    for key in table:
        if key not in known:
            line = line_of_key(text, table_name, key) if text else None
            raise ConfigError(f"{prefix}unknown option {key!r}; known options: {', '.join(known)}",
                              source, line)
    groups = {f.name: hints[f.name] for f in dataclasses.fields(cls) if _is_group(f)}
    own = {f.name for f in dataclasses.fields(cls) if not _is_group(f)}
    values: dict = {}
    parts: dict[str, dict] = {g: {} for g in groups}
    for key, value in table.items():
        line = line_of_key(text, table_name, key) if text else None
        target = next((g for g, gcls in groups.items() if key not in own and
                       key in {f.name for f in dataclasses.fields(gcls)}), None)
        tp = typing.get_type_hints(groups[target])[key] if target else hints[key]
        try:
            v = _convert(value, tp, f"{prefix}{key}")
        except ConfigError as e:
            raise ConfigError(e.problem, source, line) from None
        (parts[target] if target else values)[key] = v
    try:
        prepare = getattr(cls, "group_values", None)
        for g, gcls in groups.items():
            gv = prepare(g, dict(parts[g])) if prepare is not None else parts[g]
            values[g] = gcls(**gv)
        conf = cls(**values)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{prefix}{e}", source, line_of_key(text, table_name, None) if text else None) from None
    check = getattr(conf, "validate", None)
    if check is not None:
        try:
            check()
        except ValueError as e:
            raise ConfigError(f"{prefix}{e}", source) from None
    return conf


def config_to_dict(conf) -> dict:
    """Plain JSON-able dict of a config dataclass (enums as values, tuples as lists), for hashing and reports."""

    def plain(v):
        if isinstance(v, enum.Enum):
            return v.value
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, Path):
            return str(v)
        return v

    out = {}
    for f in dataclasses.fields(conf):
        if _is_group(f):
            sub = getattr(conf, f.name)
            out.update({g.name: plain(getattr(sub, g.name)) for g in dataclasses.fields(sub)
                        if not g.metadata.get("hidden")})
        else:
            out[f.name] = plain(getattr(conf, f.name))
    return out


def config_key_dict(conf) -> dict:
    """The options that change results, for cache keys: config_to_dict without the fields whose metadata says
    affects_results=False (speed only, e.g. thread counts)."""
    out = config_to_dict(conf)
    for f in _table_fields(type(conf)):
        if f.metadata.get("affects_results") is False:
            out.pop(f.name, None)
    return out


def describe_config(cls) -> list[tuple[str, Any, str]]:
    """(name, default, help) of every option, for `--help`-style listings and the docs."""
    return [(f.name, f.default, f.metadata.get("help", "")) for f in _table_fields(cls)]


def _shown(v) -> str:
    if isinstance(v, enum.Enum):
        return repr(v.value).replace("'", '"')
    if v is None:
        return "(empty)"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, tuple):
        return "[" + ", ".join(_shown(x) for x in v) + "]"
    return repr(v)


def options_reference(tables: dict[str, type | dict[str, str]], hidden: frozenset[str] = frozenset(),
                      markdown: bool = True) -> str:
    """Reference of every table of the project file: option, default, help (units in the help), as Markdown
    (docs/options.md) or plain text.

    `tables` maps a table name to its config class, or to {key: help} for tables without one."""
    out = ["# Project options", "", "Every table and option of `project.toml` (docs/options.md is the output of "
           "`filmtri options --markdown`). An option left out takes its default.", ""] if markdown else []
    for name, cls in tables.items():
        out += [f"## [{name}]", ""] if markdown else [f"[{name}]"]
        doc = " ".join((cls.__doc__ or "").strip().split("\n\n")[0].split()) if isinstance(cls, type) else ""
        if doc and markdown:
            out += [doc, ""]
        if markdown:
            out += ["| option | default | meaning |", "|---|---|---|"]
        rows = describe_config(cls) if isinstance(cls, type) else [(k, None, h) for k, h in cls.items()]
        for key, default, text in rows:
            if key in hidden:
                continue
            dflt = _shown(default) if isinstance(cls, type) else ""
            if markdown:
                shown = f"`{dflt}`" if dflt else ""
                out.append(f"| `{key}` | {shown} | {text.replace('|', '/')} |")
            else:
                out.append(f"  {key + (' = ' + dflt if dflt else ''):<40} {text}")
        out.append("")
    return "\n".join(out)
