"""YAML files read the one way: one clear line for a missing file, bad YAML (with its line), a top level that
is not a mapping; pydantic errors named by key and line (``line_of``). Dates stay text, so that a bad date
is reported as one. A file may start from another (``extends:``, :func:`read_yaml_extending`). Used by the
configuration tree, model and training configs and synth's ranges."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from orchard_yield.errors import InputError

M = TypeVar("M", bound=BaseModel)


def line_of(node: Any, loc: tuple) -> int | None:
    """The YAML line of the value at a pydantic error location."""
    import yaml

    line = node.start_mark.line + 1 if node is not None else None
    for key in loc:
        if isinstance(node, yaml.MappingNode):
            nxt = None
            for k, v in node.value:
                if k.value == key:
                    nxt, line = v, k.start_mark.line + 1
                    break
            if nxt is None:
                break
            node = nxt
        elif isinstance(node, yaml.SequenceNode) and isinstance(key, int) and key < len(node.value):
            node = node.value[key]
            line = node.start_mark.line + 1
        else:
            break
    return line


def read_yaml(path: str | os.PathLike, what: str = "file", hint: str | None = None) -> dict[str, Any]:
    """A YAML mapping, or one clear line (missing file, bad YAML with its line, not a mapping)."""
    return read_yaml_node(Path(path), what, hint)[0]


def read_yaml_node(path: Path, what: str = "file", hint: str | None = None) -> tuple[dict[str, Any], Any]:
    """(mapping, its YAML node tree for line numbers); dates stay text."""
    import yaml

    if not path.is_file():
        raise InputError(f"{what} {path} does not exist", hint)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{what} {path} is not UTF-8 text") from None
    class _Loader(yaml.SafeLoader):
        """SafeLoader that leaves dates as text: a bad date is then reported as one, not a crash."""

    _Loader.yaml_implicit_resolvers = {
        k: [r for r in v if r[0] != "tag:yaml.org,2002:timestamp"] for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()
    }
    try:
        node = yaml.compose(text)
        data = yaml.load(text, Loader=_Loader)  # noqa: S506 (a SafeLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark else ""
        raise InputError(f"{path}{where}: not valid YAML ({getattr(exc, 'problem', exc)})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a mapping of keys at the top level")
    return data, node


def _merged(base: dict, over: dict) -> dict:
    """``over`` laid on ``base``: nested mappings merged key by key, other values replaced."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_yaml_extending(path: Path, what: str, hint: str | None = None, names: dict[str, Path] | None = None,
                        chain: tuple[Path, ...] = ()) -> tuple[dict[str, Any], list[Path]]:  # fmt: skip
    """A YAML mapping that may start from another with ``extends: NAME_OR_PATH`` (one of ``names``, or a
    path relative to the file) and give only what differs (:func:`_merged`); returns (the merged mapping,
    the files read, this one first). A base that is missing, not a string, or a loop is one line naming
    the extending file."""
    raw = read_yaml(path, what, hint)
    files = [path]
    if "extends" not in raw:
        return raw, files
    names = names or {}
    kinds = f"one of {', '.join(names)} or a YAML path" if names else "a YAML path"
    base = raw.pop("extends")
    if not isinstance(base, str) or not base:
        raise InputError(f"{path}: extends: {base!r} is not a name or a path", f"extend {kinds}")
    here = (*chain, path.resolve())
    base_path = names.get(base, path.parent / base)
    if not base_path.is_file():
        known = "neither a shipped name nor a file" if names else "not a file"
        raise InputError(f"{path}: extends: {base!r} is {known}", f"extend {kinds} relative to {path.name}")
    if base_path.resolve() in here:
        loop = " -> ".join(p.name for p in (*here, base_path))
        raise InputError(f"{path}: extends: {base!r} makes a loop ({loop})", "make the chain end at a complete file")
    base_raw, base_files = read_yaml_extending(base_path, what, hint, names, here)
    return _merged(base_raw, raw), files + base_files


def error_text(exc: ValidationError) -> tuple[tuple, str]:
    """(location, what is wrong) of the first error of a pydantic validation, in the project's words."""
    e = exc.errors()[0]
    what = "unknown key" if e["type"] == "extra_forbidden" else e["msg"].removeprefix("Value error, ")
    what = what[:1].lower() + what[1:]
    if e["type"] != "extra_forbidden" and "input" in e and not isinstance(e["input"], dict):
        what = f"{what} (got {e['input']!r})"
    return tuple(e.get("loc", ())), what


def validation_error(path: Path, node: Any, exc: ValidationError) -> InputError:
    """``FILE line N: 'key.path': what is wrong`` for the first error of a validation."""
    loc, what = error_text(exc)
    key = ".".join(str(k) for k in loc)
    return InputError(f"{path} line {line_of(node, loc)}: '{key or '(top level)'}': {what}", "fix the key or its value")


def load_yaml_model(path: str | os.PathLike, model: type[M], what: str = "file", hint: str | None = None) -> M:
    """Parse ``path`` into ``model``; an error names the bad key and its line."""
    path = Path(path)
    data, node = read_yaml_node(path, what, hint)
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise validation_error(path, node, exc) from None
