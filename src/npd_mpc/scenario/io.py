"""Scenario files: reading (TOML, with one-line errors that name the file and the field),
writing, and the built-in scenarios shipped in ``npd_mpc/scenarios/``.

:func:`load_scenario` takes a path or the name of a built-in scenario and raises
:class:`~npd_mpc.errors.ScenarioError` with one line that names the file, the field (dotted path
such as ``team.q0[1]``) and what was expected. :func:`scenario_from_dict` validates the same
content as a dict (for generated scenarios), and :meth:`Scenario.to_toml` writes a file that
loads back to an equal scenario.
"""

from __future__ import annotations

import difflib
import sys
import textwrap
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import tomlkit
from pydantic import BaseModel, ValidationError

from ..errors import ConfigurationError, GeometryError, ScenarioError
from .schema import (
    _STRATEGY_ADAPTER,
    _STRATEGY_MODELS,
    STRATEGY_KINDS,
    BoxSpec,
    CommandSpec,
    CylinderSpec,
    MeshSpec,
    PolygonSpec,
    RobotSpec,
    Scenario,
    TeamSpec,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["dump_toml", "list_builtin_scenarios", "load_scenario", "scenario_from_dict"]


# ---------------------------------------------------------------------------------- TOML writer
def _plain(v: Any) -> Any:
    """numpy scalars and arrays -> Python numbers and lists; tuples -> lists."""
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if hasattr(v, "tolist"):
        return _plain(v.tolist())
    return v


def _is_table_list(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, Mapping) for x in v)


def _comment(container: Any, model: Any, key: str) -> None:
    """A comment line (wrapped) with the description of field ``key`` of ``model``."""
    field = type(model).model_fields.get(key) if isinstance(model, BaseModel) else None
    if field is not None and field.description:
        for line in textwrap.wrap(field.description, 96):
            container.add(tomlkit.comment(line))


def _fill(container: Any, data: Mapping[str, Any], model: Any) -> None:
    tables = []
    for k, v in data.items():
        if v is None:
            continue
        if isinstance(v, Mapping) or _is_table_list(v):
            tables.append((k, v))
            continue
        _comment(container, model, k)
        container.add(k, v)
    for k, v in tables:
        sub = getattr(model, k, None) if isinstance(model, BaseModel) else None
        if isinstance(v, Mapping):
            table = tomlkit.table()
            _comment(table, model, k)
            _fill(table, v, sub)
            container.add(k, table)
        else:
            aot = tomlkit.aot()
            for i, item in enumerate(v):
                table = tomlkit.table()
                if i == 0:
                    _comment(table, model, k)
                _fill(table, item, sub[i] if isinstance(sub, list) and i < len(sub) else None)
                aot.append(table)
            container.add(k, aot)


def dump_toml(data: Mapping[str, Any], model: BaseModel | None = None) -> str:
    """TOML text of ``data`` (nested mappings of numbers, strings, booleans, arrays, tables and
    arrays of tables; ``None`` values are left out), written by tomlkit; floats keep every digit,
    so the text reads back to equal values. With ``model`` (the pydantic model that ``data`` was
    dumped from), every field is preceded by a comment with its description."""
    doc = tomlkit.document()
    _fill(doc, _plain(data), model)
    return tomlkit.dumps(doc)


def _strategy_from_dict(data: dict[str, Any], source: str) -> Any:
    if data.get("kind") not in STRATEGY_KINDS:
        raise ScenarioError(
            f"{source}: unknown strategy kind {data.get('kind')!r}; expected one of "
            + ", ".join(STRATEGY_KINDS)
        )
    try:
        return _STRATEGY_ADAPTER.validate_python(data)
    except ValidationError as e:
        raise ScenarioError(f"{source}: {_describe(e.errors(include_url=False)[0], data)}") from None


def setting_names(kind: str) -> tuple[str, ...]:
    """The settings of strategy ``kind`` (the top-level fields of its ``[strategy]`` table)."""
    model = _STRATEGY_MODELS.get(kind)
    return tuple(f for f in model.model_fields if f != "kind") if model is not None else ()


def settings_for(kind: str, settings: Mapping[str, Any]) -> dict[str, Any]:
    """The entries of ``settings`` (name -> value, dotted names reach nested tables) that strategy
    ``kind`` has."""
    names = set(setting_names(kind))
    return {k: v for k, v in settings.items() if k.split(".")[0] in names}


def apply_settings(strategy: Any, settings: Mapping[str, Any], source: str = "--set") -> Any:
    """``strategy`` (a strategy model) with ``settings`` set: name -> value, a dotted name such
    as ``guidance.replan_margin`` reaching a nested table. Validated as a ``[strategy]`` table
    is; raises :class:`~npd_mpc.errors.ScenarioError` naming an unknown setting (and the closest
    names) or a bad value."""
    if not settings:
        return strategy
    kind = str(strategy.kind)
    data = strategy.model_dump()
    for name, value in settings.items():
        parts = str(name).split(".")
        if parts[0] not in setting_names(kind):
            close = difflib.get_close_matches(parts[0], setting_names(kind), n=3)
            hint = f"did you mean {' or '.join(close)}?" if close else (
                "`npd-mpc scenarios --show NAME` prints a scenario with its strategy's settings")
            raise ScenarioError(f"{source} {name}: strategy {kind} has no setting "
                                f"{parts[0]!r}; {hint}")
        table = data
        for i, part in enumerate(parts[:-1]):
            if not isinstance(table.get(part), dict):
                raise ScenarioError(f"{source} {name}: {'.'.join(parts[:i + 1])} of strategy "
                                    f"{kind} is a value, not a table")
            table = table[part]
        table[parts[-1]] = value
    return _strategy_from_dict(data, source)


# ---------------------------------------------------------------------------------- loading
def _builtin_dir() -> Any:
    return resources.files("npd_mpc") / "scenarios"


def list_builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped with the package (``npd-mpc run NAME`` accepts them)."""
    return sorted(p.name[:-5] for p in _builtin_dir().iterdir() if p.name.endswith(".toml"))


def _loc(loc: tuple[Any, ...]) -> str:
    """Dotted field path of a pydantic error location, without union tags."""
    out = ""
    parent: Any = None
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif (parent == "strategy" and part in STRATEGY_KINDS) or (
            isinstance(parent, int) and out.startswith("obstacles") and out.count(".") == 0
            and part in ("cylinder", "box", "polygon", "mesh")
        ) or part.startswith("function-") or part in ("list[...]",):
            pass
        else:
            out += ("." if out else "") + str(part)
        parent = part
    return out


def _model_at(loc: tuple[Any, ...], data: Any) -> Any:
    """The model class that owns field ``loc[-1]`` (for spelling suggestions), or None."""
    if len(loc) == 1:
        return Scenario
    head = loc[0]
    node = data.get(head) if isinstance(data, dict) else None
    if head == "team":
        if len(loc) == 2:
            return TeamSpec
        return RobotSpec if loc[1] == "robots" else None
    if head == "command" and len(loc) == 2:
        return CommandSpec
    if head == "strategy":
        kind = node.get("kind") if isinstance(node, dict) else None
        return _STRATEGY_MODELS.get(str(kind))
    if head == "obstacles" and isinstance(loc[1], int) and isinstance(node, list):
        item = node[loc[1]] if loc[1] < len(node) else {}
        shape = item.get("shape") if isinstance(item, dict) else None
        return {"cylinder": CylinderSpec, "box": BoxSpec, "polygon": PolygonSpec,
                "mesh": MeshSpec}.get(str(shape))
    return None




def _shown(value: Any) -> str:
    """A value as a message shows it: numbers as numbers (``8``, ``1e+300``, never
    ``np.float64(8.0)``), short strings and lists as written, long ones left out."""
    v = _plain(value)
    if isinstance(v, bool):
        text = "true" if v else "false"
    elif isinstance(v, float):
        text = format(v, ".6g")
    elif isinstance(v, (list, dict)):
        text = str(v)
    else:
        text = repr(v)
    return text if len(text) < 60 else ""


def _describe(err: Any, data: Any) -> str:
    """One human sentence for one pydantic error."""
    typ, loc, msg = err["type"], tuple(err["loc"]), err["msg"]
    inp = err.get("input")
    if typ == "union_tag_invalid":
        tag = err.get("ctx", {}).get("tag")
        field = "shape" if loc and loc[0] == "obstacles" else "kind"
        what = ", ".join(repr(k) for k in (STRATEGY_KINDS if field == "kind"
                                          else ("cylinder", "box", "polygon", "mesh")))
        return f"{_loc(loc)}.{field}: unknown {'strategy kind' if field == 'kind' else 'obstacle shape'} {tag!r}; expected one of {what}"  # noqa: E501
    if typ == "union_tag_not_found":
        field = "shape" if loc and loc[0] == "obstacles" else "kind"
        return f"{_loc(loc)}.{field}: missing; every {'[strategy]' if field == 'kind' else '[[obstacles]]'} table needs a {field}"  # noqa: E501
    path = _loc(loc)
    if typ == "missing":
        return f"{path}: missing required field"
    if typ == "extra_forbidden":
        model = _model_at(loc, data)
        hint = ""
        if model is not None:
            close = difflib.get_close_matches(str(loc[-1]), list(model.model_fields), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else \
                f" (allowed: {', '.join(model.model_fields)})"
        return f"{path}: unknown field{hint}"
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
    if msg.startswith("@"):  # a model validator naming its field
        field, msg = msg[1:].split(": ", 1)
        path = f"{path}.{field}" if path else field
    shown = _shown(inp)
    got = f", got {shown}" if shown and typ not in ("value_error",) else ""
    return f"{path or '(top level)'}: {msg[0].lower() + msg[1:]}{got}"


def scenario_from_dict(data: dict[str, Any], source: str = "<dict>",
                       base_dir: str | Path | None = None) -> Scenario:
    """Validate ``data`` as a scenario; raise :class:`ScenarioError` (one line naming ``source``).
    Relative mesh file paths are taken from ``base_dir`` (the scenario file's folder)."""
    try:
        sc = Scenario.model_validate(
            data, context=None if base_dir is None else {"base_dir": str(base_dir)})
    except ValidationError as e:
        errs = e.errors(include_url=False)
        more = f" (and {len(errs) - 1} more problem{'s' if len(errs) > 2 else ''})" \
            if len(errs) > 1 else ""
        raise ScenarioError(f"{source}: {_describe(errs[0], data)}{more}") from None
    try:
        sc.build_team()
    except ConfigurationError as e:
        raise ScenarioError(f"{source}: team.link_lengths: {e}") from None
    try:
        sc.team_geometry()
    except GeometryError as e:
        raise ScenarioError(f"{source}: team: {e}") from None
    for k in range(len(sc.obstacles)):
        try:
            Scenario.build_obstacles(sc, only=k)
        except GeometryError as e:
            raise ScenarioError(f"{source}: obstacles[{k}]: {e}") from None
        except ConfigurationError:  # a mesh file without the mesh extra: said when it is built
            pass
    return sc


def load_scenario(path_or_name: str | Path) -> Scenario:
    """Load and validate a scenario file, or a built-in scenario by name.

    Raises :class:`~npd_mpc.errors.ScenarioError` with one line naming the file, the field and
    what was expected.
    """
    p = Path(path_or_name)
    if p.is_file():
        source, text, base = str(p), None, p.parent
    else:
        name = str(path_or_name)
        builtin = _builtin_dir() / f"{name.removesuffix('.toml')}.toml"
        if "/" not in name and builtin.is_file():
            source, text = f"<built-in {name.removesuffix('.toml')}>", builtin.read_text()
            base = Path(str(_builtin_dir()))
        else:
            raise ScenarioError(
                f"{path_or_name}: no such scenario file or built-in scenario; built-ins: "
                + ", ".join(list_builtin_scenarios())
            )
    try:
        if text is None:
            text = p.read_text(encoding="utf-8")
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{source}: TOML syntax error: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(f"{source}: cannot read the file: {e}") from None
    return scenario_from_dict(data, source, base)
