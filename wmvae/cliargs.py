"""Dataclass configs as command-line options: each field's ``help`` metadata is its CLI help.

Nested dataclasses become dotted options (``--predictor.depth 4``). Only options the user
gives override the config; the rest keep the dataclass (or preset) values.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from typing import Any, get_type_hints


def _parse_list(text: str) -> list:
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = [json.loads(v) if v.strip().lstrip("-").replace(".", "", 1).isdigit() else v for v in text.split(",")]
    if not isinstance(value, list):
        value = [value]
    return value


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls: type, prefix: str = "", skip: tuple[str, ...] = ()) -> None:
    """Add ``--<prefix><field>`` for every field of ``cls`` (recursively), default SUPPRESS."""
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        name = f"{prefix}{f.name}"
        ftype = hints[f.name]
        if dataclasses.is_dataclass(ftype):
            add_dataclass_arguments(parser, ftype, prefix=f"{name}.")
            continue
        help_text = f.metadata.get("help", "")
        option = "--" + name.replace("_", "-")
        if ftype is bool:
            parser.add_argument(option, dest=name, type=lambda s: s.lower() in ("1", "true", "yes"), default=argparse.SUPPRESS, help=help_text, metavar="BOOL")
        elif ftype in (int, float, str):
            parser.add_argument(option, dest=name, type=ftype, default=argparse.SUPPRESS, help=help_text)
        elif ftype is list or getattr(ftype, "__origin__", None) is list:
            parser.add_argument(option, dest=name, type=_parse_list, default=argparse.SUPPRESS, help=help_text + " (comma-separated or JSON list)")


def apply_overrides(config: Any, args: argparse.Namespace, prefix: str = "") -> Any:
    """Return a copy of ``config`` with every option present in ``args`` applied."""
    given = {k[len(prefix):]: v for k, v in vars(args).items() if k.startswith(prefix)}
    return _replace(config, given)


def _replace(obj: Any, given: dict[str, Any]) -> Any:
    changes: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            sub = {k[len(f.name) + 1:]: v for k, v in given.items() if k.startswith(f.name + ".")}
            if sub:
                changes[f.name] = _replace(value, sub)
        elif f.name in given:
            changes[f.name] = given[f.name]
    # dataclasses.replace re-runs __post_init__, so cross-field checks see the overrides.
    return dataclasses.replace(obj, **changes) if changes else obj
