"""Write gain changes back into a config YAML file, touching only the gain values.

The file is not re-dumped (that would lose comments, order and layout): the YAML node tree
gives the exact character span of each gain value, and only those spans are replaced (or a key
is inserted next to its siblings when missing). The edited text is validated by the project's
config loader before anything is written, and written atomically (temp file in the same
directory, fsync, os.replace), so a crash leaves either the old or the new file.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
from pathlib import Path
from typing import Any, Callable, Mapping

import yaml

from ..config import Config, ConfigError, _UniqueKeyLoader, parse_config
from ..fileio import atomic_write



class GainEditError(Exception):
    """The file's layout is one this editor cannot change safely; edit it by hand."""


def parse_field(text: str) -> Any:
    """An input box's text as the value to validate: int, float, or the raw string.

    A string that is not a number is passed on unchanged so the schema's own message
    ("expected a number in (0, 1000], got 'fast'") reaches the operator.
    """
    t = text.strip()
    for conv in (int, float):
        try:
            return conv(t)
        except ValueError:
            pass
    return t


def yaml_scalar(value: Any) -> str:
    """YAML text for one value that reads back as exactly that value."""
    if isinstance(value, bool) or value is None:
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(yaml_scalar(v) for v in value) + "]"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return {math.inf: ".inf", -math.inf: "-.inf"}.get(value, ".nan")
        s = repr(value)
        mant, e, exp = s.partition("e")
        if e:  # PyYAML (YAML 1.1) needs a dot in the mantissa and a signed exponent
            mant = mant if "." in mant else mant + ".0"
            exp = exp if exp[:1] in "+-" else "+" + exp
            s = f"{mant}e{exp}"
        return s
    return json.dumps(str(value))


def find_key(mapping: yaml.MappingNode, key: str):
    for k, v in mapping.value:
        if isinstance(k, yaml.ScalarNode) and k.value == key:
            return k, v
    return None


def line_end(text: str, index: int) -> int:
    n = text.find("\n", index)
    return len(text) if n < 0 else n


def _flow_insert_point(text: str, node: yaml.MappingNode) -> int:
    end = node.end_mark.index - 1           # the closing brace
    if text[end] != "}":
        raise GainEditError("unexpected layout of a flow mapping")
    return end


def _flow_entry(node: yaml.MappingNode, key: str, value_text: str) -> str:
    return f"{', ' if node.value else ''}{key}: {value_text}"


def _nested_flow(keys: tuple[str, ...], flow: str) -> str:
    """``{a: {b: FLOW}}`` for keys (a, b): the section to insert where it is missing."""
    for k in reversed(keys):
        flow = "{" + f"{k}: {flow}" + "}"
    return flow


def edit_section_text(text: str, section: tuple[str, ...], values: Mapping[str, Any]) -> str:
    """Return ``text`` with ``section.<key>`` set to each value (section e.g. ("control",
    "feedforward")); comments, order and layout elsewhere are kept. A missing key or section
    is inserted next to its siblings (as a flow mapping)."""
    doc = yaml.compose(text, Loader=_UniqueKeyLoader)
    if doc is None:
        raise GainEditError("the file is empty")
    if not isinstance(doc, yaml.MappingNode):
        raise GainEditError("the top level is not a mapping")
    dotted = ".".join(section)
    edits: list[tuple[int, int, str]] = []      # (start, end, replacement) on the original text
    vtexts = {k: yaml_scalar(v) for k, v in values.items()}
    flow = "{" + ", ".join(f"{k}: {v}" for k, v in vtexts.items()) + "}"

    node = doc
    for depth, key in enumerate(section):
        found = find_key(node, key)
        if found is None:
            inner = _nested_flow(section[depth + 1:], flow)
            if node is doc:
                sep = "" if text.endswith("\n") or not text else "\n"
                if depth + 1 < len(section):
                    body = f"\n{key}:\n  {section[depth + 1]}: {_nested_flow(section[depth + 2:], flow)}\n"
                else:
                    body = f"\n{key}: {flow}\n"
                return f"{text}{sep}{body}"
            if node.flow_style:
                at = _flow_insert_point(text, node)
                edits.append((at, at, _flow_entry(node, key, inner)))
            elif node.value:
                first_key = node.value[0][0]
                at = first_key.start_mark.index
                edits.append((at, at, f"{key}: {inner}\n{' ' * first_key.start_mark.column}"))
            else:
                raise GainEditError(f"'{'.'.join(section[:depth])}' is empty")
            return apply_edits(text, edits)
        node = found[1]
        if not isinstance(node, yaml.MappingNode):
            raise GainEditError(f"'{'.'.join(section[:depth + 1])}' is not a mapping")
    for key, vtext in vtexts.items():
        found = find_key(node, key)
        if found is not None:
            v = found[1]
            plain = isinstance(v, yaml.ScalarNode) and v.style in (None, "'", '"')
            flow_list = isinstance(v, yaml.SequenceNode) and v.flow_style
            if not (plain or flow_list):
                raise GainEditError(f"'{dotted}.{key}' is not a plain value")
            edits.append((v.start_mark.index, v.end_mark.index, vtext))
        elif node.flow_style:
            at = _flow_insert_point(text, node)
            edits.append((at, at, f"{', ' if node.value else ''}{key}: {vtext}"))
            node.value.append((yaml.ScalarNode("tag:yaml.org,2002:str", key), None))
        elif node.value:
            last_value = node.value[-1][1]
            at = line_end(text, last_value.end_mark.index)
            col = node.value[0][0].start_mark.column
            edits.append((at, at, f"\n{' ' * col}{key}: {vtext}"))
        else:
            raise GainEditError(f"'{dotted}' is empty")
    return apply_edits(text, edits)


def apply_edits(text: str, edits: list[tuple[int, int, str]]) -> str:
    out = text
    # From the end backwards, so earlier spans keep their offsets; inserts at one point keep
    # their order (the later one is applied first and ends up after the earlier one).
    order = sorted(range(len(edits)), key=lambda i: (edits[i][0], edits[i][1], i), reverse=True)
    for i in order:
        start, end, repl = edits[i]
        out = out[:start] + repl + out[end:]
    return out


GAIN_SECTION = ("control", "gain")


def edit_gains_text(text: str, gains: Mapping[str, Any]) -> str:
    """Return ``text`` with control.gain.<key> set to each value in ``gains``; all else kept."""
    return edit_section_text(text, GAIN_SECTION, gains)


def candidate(path: str | os.PathLike, values: Mapping[str, Any],
              section: tuple[str, ...] = GAIN_SECTION) -> tuple[str, Config]:
    """The edited file text and the config it loads to; ConfigError (the loader's lines) if invalid.

    Blocking (reads the file): call it from a worker thread.
    """
    return edited_candidate(path, lambda text: edit_section_text(text, section, values),
                            GainEditError, f"{'.'.join(section)} in this file",
                            "edit it by hand")


def edited_candidate(path: str | os.PathLike, edit: Callable[[str], str],
                     edit_error: type[Exception], what: str, remedy: str) -> tuple[str, Config]:
    """Read the file, apply ``edit`` to its text and load the result with the config loader:
    (new text, config), or ConfigError naming the file (cannot read; ``edit_error`` or bad
    YAML: "cannot edit {what} ({why}); {remedy}"; the loader's own lines)."""
    p = Path(path)
    source = str(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError([f"{source}: cannot read: {exc.strerror or exc}"]) from None
    try:
        new_text = edit(text)
        data = yaml.load(new_text, Loader=_UniqueKeyLoader)
    except (edit_error, yaml.YAMLError) as exc:
        raise ConfigError([f"{source}: cannot edit {what} ({exc}); {remedy}"]) from None
    return new_text, parse_config(data, source, p.resolve().parent)


def write_atomic(path: str | os.PathLike, text: str) -> None:
    """Replace the file's contents atomically, keeping its permission bits."""
    atomic_write(path, text)


def save_section(path: str | os.PathLike, values: Mapping[str, Any],
                 section: tuple[str, ...] = GAIN_SECTION) -> Config:
    """Validate the change against the whole file and write it atomically. Blocking."""
    new_text, cfg = candidate(path, values, section)
    write_atomic(path, new_text)
    return cfg


def save_gains(path: str | os.PathLike, gains: Mapping[str, Any]) -> Config:
    return save_section(path, gains, GAIN_SECTION)


def tracked_by_git(path: str | os.PathLike) -> str | None:
    """The checkout's root when ``path`` is a file tracked by git there, else None.

    The Gains screen does not silently rewrite a tracked file of a source checkout (a shipped
    config such as configs/sim.yaml): the operator confirms. Blocking (runs git)."""
    p = Path(path).resolve()
    try:
        top = subprocess.run(["git", "-C", str(p.parent), "rev-parse", "--show-toplevel"],
                             capture_output=True, text=True, timeout=5)
        if top.returncode != 0:
            return None
        r = subprocess.run(["git", "-C", str(p.parent), "ls-files", "--error-unmatch", p.name],
                           capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None           # no git: not a checkout we can tell about
    return top.stdout.strip() if r.returncode == 0 else None
