"""Frozen-dataclass configs: per-field docstrings read from source, flattening to dotted keys.

Every config field carries a one-line docstring (a string literal right under the field, as
in `envs_mjx.env.EnvConfig`). `field_docs` reads them from the class source, `flatten`
turns a nested config into `{"td3.batch_size": 256, ...}` for the key=value CLI, and
`unflatten` builds the config back from such a dict.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import textwrap


@functools.cache
def field_docs(cls) -> dict[str, str]:
    """Field name -> the docstring written under it in `cls`'s source ("" if none)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body
        for node, nxt in zip(body, body[1:] + [None]):
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                doc = ""
                if (
                    isinstance(nxt, ast.Expr)
                    and isinstance(nxt.value, ast.Constant)
                    and isinstance(nxt.value.value, str)
                ):
                    doc = " ".join(nxt.value.value.split())
                docs[node.target.id] = doc
    return docs


def flatten(cfg, prefix: str = "") -> tuple[dict, dict]:
    """(dotted key -> value, dotted key -> doc) over a nested dataclass config."""
    values, docs = {}, {}
    own_docs = field_docs(type(cfg))
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        key = prefix + f.name
        if dataclasses.is_dataclass(value):
            sub_values, sub_docs = flatten(value, key + ".")
            values.update(sub_values)
            docs.update(sub_docs)
        else:
            values[key] = value
            docs[key] = own_docs.get(f.name, "")
    return values, docs


def unflatten(cfg, values: dict):
    """`cfg` with every dotted key of `values` replaced (keys must exist in `cfg`)."""
    changes = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            sub = {
                k[len(f.name) + 1 :]: v
                for k, v in values.items()
                if k.startswith(f.name + ".")
            }
            if sub:
                changes[f.name] = unflatten(value, sub)
        elif f.name in values:
            changes[f.name] = values[f.name]
    return dataclasses.replace(cfg, **changes)


def to_dict(cfg) -> dict:
    """A JSON-ready nested dict (tuples become lists)."""
    return dataclasses.asdict(cfg)


def from_dict(cls, data: dict):
    """Rebuilds a nested config written by `to_dict` (lists become tuples)."""
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value = data[f.name]
        default = cls.__dataclass_fields__[f.name].default
        factory = cls.__dataclass_fields__[f.name].default_factory
        template = (
            default
            if default is not dataclasses.MISSING
            else (factory() if factory is not dataclasses.MISSING else None)
        )
        if dataclasses.is_dataclass(template):
            value = from_dict(type(template), value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[f.name] = value
    return cls(**kwargs)
