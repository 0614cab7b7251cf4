"""The pydantic base model of every settings table: unknown fields are errors, booleans are not
numbers, and every update is validated.

Pydantic's own ``model_copy(update=...)`` and attribute assignment skip validation (a
``horizon = -5`` would get through); :class:`ValidatedModel` re-validates both, and refuses
``true``/``false`` where a number is expected (pydantic's lax mode would read ``true`` as 1).
"""

from __future__ import annotations

import typing
from collections.abc import Mapping
from typing import Any

from pydantic import BaseModel, ConfigDict, model_validator
from typing_extensions import Self

__all__ = ["ValidatedModel"]


def _mentions(annotation: Any, types: tuple[type, ...]) -> bool:
    """Whether ``annotation`` (with its Union / Annotated / list arguments) names one of
    ``types`` exactly (``bool`` is not ``int`` here)."""
    if any(annotation is t for t in types):
        return True
    return any(_mentions(a, types) for a in typing.get_args(annotation))


def _has_bool(v: Any) -> bool:
    return isinstance(v, bool) or (isinstance(v, (list, tuple)) and any(_has_bool(x) for x in v))


class ValidatedModel(BaseModel):
    """Base model: ``extra="forbid"``, validated assignment and copies, strict numbers."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    @model_validator(mode="before")
    @classmethod
    def _numbers_are_not_booleans(cls, data: Any) -> Any:
        if isinstance(data, Mapping):
            for name, v in data.items():
                field = cls.model_fields.get(name) if isinstance(name, str) else None
                if field is not None and _has_bool(v) \
                        and _mentions(field.annotation, (int, float)) \
                        and not _mentions(field.annotation, (bool,)):
                    # "@field: ..." names the field (see npd_mpc.scenario.io's messages)
                    raise ValueError(f"@{name}: expected a number, not true/false")
        return data

    def model_copy(self, *, update: Mapping[str, Any] | None = None,
                   deep: bool = False) -> Self:
        """A copy; with ``update``, the updated fields are validated like a new model's (the
        fields set before stay set, the others keep their defaults)."""
        copy = super().model_copy(deep=deep)
        if not update:
            return copy
        data = {k: getattr(copy, k) for k in copy.model_fields_set}
        data.update(update)
        return type(self).model_validate(data)
