"""Config reprs that stay put when a config grows.

The repr of a config is part of stored keys: the view cache's (``evaluate.plan_cache.ViewKey``: the
pipeline config and the scene's ``TaskConfig``) and run.json's ``pipeline_config``.  A field added to such
a config would change every repr, so every stored plan would miss and every grid in progress would refuse
to resume, although nothing it computes changed.  Declare an added field with :func:`added` and give the
class ``__repr__ = stable_repr``: the field then appears in the repr only when set away from its default,
and every other repr stays the one dataclasses wrote before.  ``tests/test_config_repr.py`` pins the reprs
of the default configs against records of earlier runs.
"""

from __future__ import annotations

import dataclasses

_ADDED = "obact_added_field"


def added(default, **kwargs) -> dataclasses.Field:
    """A dataclass field added after the config's repr was stored: left out of ``stable_repr`` at ``default``."""
    return dataclasses.field(default=default, metadata={_ADDED: True}, **kwargs)


def stable_repr(self) -> str:
    """dataclasses' repr (``Name(a=1, b='x')``), without the :func:`added` fields that hold their default."""
    parts = []
    for f in dataclasses.fields(self):
        if not f.repr:
            continue
        value = getattr(self, f.name)
        if f.metadata.get(_ADDED) and value == f.default:
            continue
        parts.append(f"{f.name}={value!r}")
    return f"{type(self).__qualname__}({', '.join(parts)})"
