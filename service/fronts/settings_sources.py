"""The command line, the environment and the TOML file of `python -m service`, generated from
the settings tree (service/fronts/settings.py): one knob per field, named three ways.

- flag: `--<prefix><field>` with dashes (`FLAG_PREFIX`), or the field's `metadata["flag"]`;
- environment: `SKEPTIC_` and the flag in capitals (`--zenoh-connect`: `SKEPTIC_ZENOH_CONNECT`;
  lists comma-separated, booleans 1/0, true/false, yes/no, on/off; empty: unset);
- file: `[section] field = value` in a TOML file given by `--config` or `SKEPTIC_CONFIG`.

Precedence: the command line, then the environment, then the file, then the tree's defaults.
An unknown section or key in the file, a value of the wrong type, or a value a section's checks
refuse is an error naming the key (and its flag and variable). Other `SKEPTIC_*` variables are
left alone: the namespace is shared with the clients' (`SKEPTIC_RERUN`).

Why a small generator of our own: it keeps the flat flags operators, compose and the benchmarks
already use; pydantic-settings' CLI would rename every flag to `--section.field`, and the tree is
plain dataclasses, whose checks the rooms below run themselves.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from service.fronts.settings import FLAG_PREFIX, ServiceSettings

ENV_PREFIX = "SKEPTIC_"
CONFIG_ENV = "SKEPTIC_CONFIG"
"""The config file's path when `--config` is not given."""
KINDS = (bool, int, float, str, Path, tuple)
METAVARS: dict[type, str] = {int: "N", float: "X", str: "NAME", Path: "PATH"}


class SettingsError(ValueError):
    """A setting refused: the message names its key, flag and environment variable."""


@dataclass(frozen=True)
class Knob:
    """One field of one section, and its three names."""

    section: str
    name: str
    kind: type
    """bool, int, float, str, Path or tuple (a list of strings)."""
    optional: bool
    default: Any
    meta: Mapping[str, Any]

    @property
    def key(self) -> str:
        return f"{self.section}.{self.name}"

    @property
    def flag(self) -> str:
        return "--" + (self.meta.get("flag")
                       or FLAG_PREFIX.get(self.section, "") + self.name.replace("_", "-"))

    @property
    def dest(self) -> str:
        return self.flag[2:].replace("-", "_")

    @property
    def env(self) -> str:
        return ENV_PREFIX + self.dest.upper()

    def names(self) -> str:
        return f"{self.key} ({self.flag}, {self.env})"


def _kind(hint: Any) -> tuple[type, bool]:
    optional = False
    if typing.get_origin(hint) in (types.UnionType, typing.Union):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        optional, hint = True, args[0]
    kind = typing.get_origin(hint) or hint
    if kind not in KINDS:
        raise TypeError(f"a setting of type {hint!r}: the generator knows {KINDS}")
    return kind, optional


def _default(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else None


def sections() -> dict[str, type]:
    """Section name -> its dataclass, in the tree's order."""
    hints = typing.get_type_hints(ServiceSettings)
    return {f.name: hints[f.name] for f in dataclasses.fields(ServiceSettings)}


def knobs() -> list[Knob]:
    """Every field of every section, in order."""
    out = []
    for section, cls in sections().items():
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            kind, optional = _kind(hints[f.name])
            out.append(Knob(section, f.name, kind, optional, _default(f), f.metadata))
    return out


def _show(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(value) or "none"
    if isinstance(value, float):
        return f"{value:g}"
    return "unset" if value is None else str(value).lower() if isinstance(value, bool) \
        else str(value)


def build_parser(description: str | None = None) -> argparse.ArgumentParser:
    """The command line: `--config`, `--print-config`, then one group per section. A flag not
    given is absent from the namespace (SUPPRESS), so the environment and the file can set it."""
    p = argparse.ArgumentParser(prog="python -m service", description=description,
                                usage="%(prog)s [--config TOML] [--print-config] [--FLAG ...]",
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                argument_default=argparse.SUPPRESS,
                                epilog="Every flag is also SKEPTIC_<FLAG> in the environment "
                                       "(--zenoh-connect: SKEPTIC_ZENOH_CONNECT) and "
                                       "[section] field in the --config file; the command line "
                                       "wins over the environment, which wins over the file. "
                                       "docs/service.md, 'Settings'.")
    p.add_argument("--config", type=Path, metavar="TOML",
                   help=f"read settings from this TOML file (or ${CONFIG_ENV})")
    p.add_argument("--print-config", action="store_true",
                   help="print the resolved settings as TOML and exit")
    titles = {f.name: f.metadata.get("help", f.name) for f in dataclasses.fields(ServiceSettings)}
    groups = {s: p.add_argument_group(f"[{s}] {titles[s]}") for s in sections()}
    for k in knobs():
        help_ = k.meta.get("help", "")
        if "default:" not in help_:
            help_ += f" (default: {_show(k.default)})"
        opts: dict[str, Any] = {"dest": k.dest, "help": help_.replace("%", "%%")}
        metavar = k.meta.get("metavar") or METAVARS.get(k.kind)
        if metavar and k.kind is not bool and not k.meta.get("choices"):
            opts["metavar"] = metavar
        if k.kind is bool:
            opts["action"] = argparse.BooleanOptionalAction
        elif k.kind is tuple:
            opts |= {"action": "append", "type": str}
        else:
            opts |= {"type": k.kind, "choices": k.meta.get("choices")}
        groups[k.section].add_argument(k.flag, **opts)
    return p


def _from_text(k: Knob, text: str) -> Any:
    """A value from the environment's text."""
    text = text.strip()
    if text == "" and (k.optional or k.kind is tuple):
        return None if k.optional else ()
    if k.kind is tuple:
        return tuple(x.strip() for x in text.split(",") if x.strip())
    if k.kind is bool:
        low = text.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{text!r} is not a boolean (1/0, true/false, yes/no, on/off)")
    try:
        return k.kind(text)
    except ValueError:
        raise ValueError(f"{text!r} is not {k.kind.__name__}") from None


def _from_toml(k: Knob, value: Any) -> Any:
    """A value from the file, of the knob's type (an int is a float; a str a Path)."""
    want = {bool: (bool,), int: (int,), float: (int, float), str: (str,), Path: (str,),
            tuple: (list,)}[k.kind]
    wanted = "a list of strings" if k.kind is tuple else k.kind.__name__
    if (isinstance(value, bool) is not (k.kind is bool) or not isinstance(value, want)
            or (k.kind is tuple and not all(isinstance(x, str) for x in value))):
        raise ValueError(f"{value!r} is not {wanted}")
    if k.kind is tuple:
        return tuple(value)
    return k.kind(value)


def read_file(path: Path) -> dict[str, Any]:
    """The file's settings by key; an unknown section or key is refused by name."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise SettingsError(f"--config {path}: {e}") from None
    by_section: dict[str, dict[str, Knob]] = {}
    for k in knobs():
        by_section.setdefault(k.section, {})[k.name] = k
    out = {}
    for section, table in data.items():
        if section not in by_section or not isinstance(table, dict):
            raise SettingsError(f"{path}: unknown section [{section}] (sections: "
                                f"{', '.join(by_section)})")
        for name, value in table.items():
            k = by_section[section].get(name)
            if k is None:
                raise SettingsError(f"{path}: unknown setting {section}.{name} ([{section}] "
                                    f"has: {', '.join(by_section[section])})")
            try:
                out[k.key] = _from_toml(k, value)
            except ValueError as e:
                raise SettingsError(f"{path}: {k.names()}: {e}") from None
    return out


def read_env(environ: Mapping[str, str]) -> dict[str, Any]:
    out = {}
    for k in knobs():
        if k.env in environ:
            try:
                out[k.key] = _from_text(k, environ[k.env])
            except ValueError as e:
                raise SettingsError(f"{k.env}: {k.names()}: {e}") from None
    return out


def build(values: Mapping[str, Any]) -> ServiceSettings:
    """The tree from values by key (`section.field`); the sections' checks name the field."""
    by_key = {k.key: k for k in knobs()}
    unknown = sorted(set(values) - set(by_key))
    if unknown:
        raise SettingsError(f"unknown settings: {', '.join(unknown)}")
    made = {}
    for section, cls in sections().items():
        own = {k.split(".", 1)[1]: v for k, v in values.items() if k.startswith(section + ".")}
        try:
            made[section] = cls(**own)
        except ValueError as e:
            raise SettingsError(_named(section, str(e), by_key)) from None
    try:
        return ServiceSettings(**made)
    except ValueError as e:
        raise SettingsError(_named(None, str(e), by_key)) from None


def _named(section: str | None, message: str, by_key: Mapping[str, Knob]) -> str:
    first, _, rest = message.partition(" ")
    k = by_key.get(first.rstrip(":") if section is None else f"{section}.{first}")
    if k is None:
        return f"[{section}] {message}" if section else message
    return f"{k.names()}: {rest if first.endswith(':') else message}"


def settings_of(**flat: Any) -> ServiceSettings:
    """The tree from flat names (the flags' dests: `bundle=`, `max_batch=`, `zenoh_connect=`),
    for code and tests that build a process's settings directly."""
    by_dest = {k.dest: k for k in knobs()}
    unknown = sorted(set(flat) - set(by_dest))
    if unknown:
        raise TypeError(f"no such settings: {', '.join(unknown)}")
    return build({by_dest[d].key: tuple(v) if by_dest[d].kind is tuple else v
                  for d, v in flat.items()})


def resolve(parser: argparse.ArgumentParser, argv: Sequence[str] | None = None,
            environ: Mapping[str, str] | None = None, *,
            require: bool = True) -> tuple[ServiceSettings, argparse.Namespace]:
    """The settings from the command line over the environment over the file over the
    defaults; `require`: refuse a required knob (the bundle) that no source set, unless only
    `--print-config` was asked."""
    env = os.environ if environ is None else environ
    args = parser.parse_args(argv)
    given = dict(vars(args))
    config = given.pop("config", None) or env.get(CONFIG_ENV) or None
    require = require and not given.pop("print_config", False)
    values = read_file(Path(config)) if config else {}
    values |= read_env(env)
    by_dest = {k.dest: k for k in knobs()}
    values |= {by_dest[d].key: tuple(v) if by_dest[d].kind is tuple else v
               for d, v in given.items()}
    if require:
        for k in knobs():
            if k.meta.get("required") and values.get(k.key) is None:
                raise SettingsError(f"{k.names()} is required: give {k.flag}, {k.env} or "
                                    f"[{k.section}] {k.name}")
    return build(values), args


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, int):
        return str(value)
    if isinstance(value, tuple):
        return "[" + ", ".join(json.dumps(x) for x in value) + "]"
    return json.dumps(str(value))


def dumps(settings: ServiceSettings) -> str:
    """The settings as the TOML `--config` reads back (unset knobs as comments)."""
    lines = ["# python -m service --print-config: the resolved settings "
             "(docs/service.md, 'Settings')"]
    for section in sections():
        lines += ["", f"[{section}]"]
        part = getattr(settings, section)
        for k in [k for k in knobs() if k.section == section]:
            value = getattr(part, k.name)
            lines.append(f"# {k.name}: unset" if value is None
                         else f"{k.name} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def write_config(path: Path, values: Mapping[str, Mapping[str, Any]]) -> Path:
    """Write some settings (section -> field -> value) as a `--config` file, checked first, so
    a launcher (a benchmark's workers) passes one file instead of restating flags."""
    by_key = {k.key: k for k in knobs()}
    flat = {f"{s}.{n}": v for s, part in values.items() for n, v in part.items()}
    flat = {key: tuple(v) if key in by_key and by_key[key].kind is tuple else v
            for key, v in flat.items()}
    build(flat)
    lines = ["# written by a launcher; python -m service --config reads it"]
    for section, part in values.items():
        lines += ["", f"[{section}]"]
        lines += [f"{n} = {_toml_value(flat[f'{section}.{n}'])}" for n, v in part.items()
                  if v is not None]
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)
