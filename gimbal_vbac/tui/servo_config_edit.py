"""Write servo calibration values back into a config YAML file, touching only those values.

As :mod:`gimbal_vbac.tui.config_edit` does for the gains: the file is not re-dumped (that would
lose comments, order and layout); the YAML node tree gives the character span of each
``servos[i].<key>`` value, and only those spans are replaced (a missing key is inserted next
to its siblings, a missing ``servos`` section appended with the defaults for the keys not
given). The edited text is validated by the config loader before anything is written, and
written atomically.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Mapping

import yaml

from ..config import Config, ServoConfig, _UniqueKeyLoader
from ..fileio import atomic_write
from .config_edit import apply_edits, edited_candidate, find_key, line_end, yaml_scalar

__all__ = ["ServoEditError", "edit_servos_text", "servos_candidate", "save_servos"]

SERVO_KEYS = tuple(f.name for f in dataclasses.fields(ServoConfig))


class ServoEditError(Exception):
    """The file's layout is one this editor cannot change safely; edit it by hand."""


def _default_servo_entry(i: int, values: Mapping[str, Any]) -> str:
    from ..config import _default_servos
    base = dataclasses.asdict(_default_servos()[i])
    base.update(values)
    return "{" + ", ".join(f"{k}: {yaml_scalar(base[k])}" for k in SERVO_KEYS) + "}"


def edit_servos_text(text: str, servos: Mapping[int, Mapping[str, Any]]) -> str:
    """``text`` with servos[i].<key> set to each value of ``servos[i]``; all else kept."""
    for i, values in servos.items():
        for key in values:
            if key not in SERVO_KEYS:
                raise ServoEditError(f"servos[{i}]: unknown key {key!r}")
    doc = yaml.compose(text, Loader=_UniqueKeyLoader)
    if doc is None or not isinstance(doc, yaml.MappingNode):
        raise ServoEditError("the top level is not a mapping")
    node = (find_key(doc, "servos") or (None, None))[1]
    if node is None:
        lines = ["servos:"] + [f"  - {_default_servo_entry(i, servos.get(i, {}))}"
                               for i in range(3)]
        sep = "" if text.endswith("\n") or not text else "\n"
        return f"{text}{sep}\n" + "\n".join(lines) + "\n"
    if not isinstance(node, yaml.SequenceNode) or len(node.value) != 3:
        raise ServoEditError("'servos' is not a list of three mappings")
    edits: list[tuple[int, int, str]] = []
    for i, values in servos.items():
        item = node.value[i]
        if not isinstance(item, yaml.MappingNode):
            raise ServoEditError(f"'servos[{i}]' is not a mapping")
        for key, value in values.items():
            vtext = yaml_scalar(value)
            v = (find_key(item, key) or (None, None))[1]
            if v is not None:
                if not isinstance(v, yaml.ScalarNode) or v.style not in (None, "'", '"'):
                    raise ServoEditError(f"'servos[{i}].{key}' is not a plain value")
                edits.append((v.start_mark.index, v.end_mark.index, vtext))
            elif item.flow_style:
                end = item.end_mark.index - 1
                if text[end] != "}":
                    raise ServoEditError(f"unexpected layout of servos[{i}]")
                edits.append((end, end, f"{', ' if item.value else ''}{key}: {vtext}"))
                item.value.append((yaml.ScalarNode("tag:yaml.org,2002:str", key), None))
            elif item.value:
                at = line_end(text, item.value[-1][1].end_mark.index)
                col = item.value[0][0].start_mark.column
                edits.append((at, at, f"\n{' ' * col}{key}: {vtext}"))
            else:
                raise ServoEditError(f"'servos[{i}]' is empty")
    return apply_edits(text, edits)


def servos_candidate(path: str | os.PathLike, servos: Mapping[int, Mapping[str, Any]]
                     ) -> tuple[str, Config]:
    """The edited file text and the config it loads to; ConfigError (the loader's lines)."""
    return edited_candidate(path, lambda text: edit_servos_text(text, servos), ServoEditError,
                            "the servos in this file", "edit the servos section by hand")


def save_servos(path: str | os.PathLike, servos: Mapping[int, Mapping[str, Any]]) -> Config:
    """Validate the change against the whole file and write it atomically. Blocking."""
    new_text, cfg = servos_candidate(path, servos)
    atomic_write(path, new_text)
    return cfg
