"""Plug-ins by name: "pkg.module:Class" strings, entry-point groups, URL-like prefixes.

The one way the estimator and detector registries (`perception.estimators.base`,
`perception.detectors.base`) turn a name into a class, as Gymnasium's `register` /
`make` do for envs:

- `load_entry("pkg.module:Class", Base, "estimator")` imports the module where it is called
  (so a spawned or Ray worker that gets the name string resolves it too) and checks that the
  attribute is a subclass of `Base`;
- `entry_points("boxgrasp.estimators")` are the names installed packages declare in their
  metadata (`[project.entry-points."boxgrasp.estimators"] mine = "pkg.module:Class"`);
- `build(cls, name, kwargs, "estimator")` calls the constructor, a wrong keyword or a
  constructor that raises being one `PluginError` line that names the plug-in.

Every failure is a `PluginError` (a `PerceptionError`) whose message says what was expected,
what arrived and how to fix it, so the CLI prints it as one line and exits 2.
"""

from __future__ import annotations

import functools
import importlib
import importlib.metadata
import inspect
import re

from perception.exceptions import InvalidInputError, PerceptionError, PluginError

__all__ = ["load_entry", "entry_points", "build", "is_entry", "ENTRY_FORMAT"]

ENTRY_FORMAT = "pkg.module:Class"
# A dotted module path, a colon, a dotted attribute path: "a.b:C" or "a:C.D".
_ENTRY = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")


def is_entry(text: str) -> bool:
    """True when `text` has the form "pkg.module:Class"."""
    return isinstance(text, str) and bool(_ENTRY.match(text))


def load_entry(entry: str, base: type, kind: str) -> type:
    """The class at `entry` ("pkg.module:Class"), imported now; PluginError when the module
    cannot be imported, has no such attribute, or the attribute is not a subclass of `base`.
    kind: what the class is, for messages ("estimator", "detector")."""
    if not is_entry(entry):
        raise PluginError(f"{kind} {entry!r} is not of the form {ENTRY_FORMAT!r}")
    module_name, attr = entry.split(":", 1)
    try:
        obj = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        raise PluginError(
            f"{kind} {entry!r}: cannot import module {module_name!r} ({exc}); put its folder on "
            "PYTHONPATH or pip install its package"
        ) from exc
    except Exception as exc:  # the plug-in's own module raised at import
        raise PluginError(
            f"{kind} {entry!r}: importing {module_name!r} raised {type(exc).__name__}: {exc}"
        ) from exc
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError as exc:
            raise PluginError(
                f"{kind} {entry!r}: module {module_name!r} has no attribute {attr!r}"
            ) from exc
    if not (isinstance(obj, type) and issubclass(obj, base)):
        what = type(obj).__name__ if not isinstance(obj, type) else f"class {obj.__name__}"
        raise PluginError(
            f"{kind} {entry!r} is a {what}, not a subclass of "
            f"{base.__module__}.{base.__qualname__}; subclass it and implement its methods"
        )
    if inspect.isabstract(obj):
        missing = ", ".join(sorted(getattr(obj, "__abstractmethods__", ())))
        raise PluginError(f"{kind} {entry!r} is abstract: implement {missing}")
    return obj


@functools.lru_cache(maxsize=8)
def _entry_points(group: str) -> tuple[tuple[str, str], ...]:
    return tuple((ep.name, ep.value) for ep in importlib.metadata.entry_points(group=group))


def entry_points(group: str) -> dict[str, str]:
    """name -> "pkg.module:Class" of every entry point of `group` in the installed packages
    (first wins where two packages declare a name)."""
    out: dict[str, str] = {}
    for name, value in _entry_points(group):  # read once per process: installs do not change
        out.setdefault(name, value)
    return out


def build(cls: type, name: str, kwargs: dict, kind: str, args: tuple = ()) -> object:
    """cls(*args, **kwargs), for the plug-in called `name`: InvalidInputError when it does
    not take these keywords (listing those it takes), PluginError when its constructor raises
    anything but the project's own errors (which pass as they are)."""
    try:
        inspect.signature(cls).bind(*args, **kwargs)
    except TypeError as exc:
        accepted = [
            p.name
            for p in inspect.signature(cls).parameters.values()
            if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
        ]
        raise InvalidInputError(
            f"{kind} {name!r} does not take the settings {sorted(kwargs)} ({exc}); it takes: "
            f"{', '.join(accepted) or 'none'}"
        ) from exc
    except ValueError:  # no signature (a builtin): let the call say
        pass
    try:
        return cls(*args, **kwargs)
    except PerceptionError:  # the project's own errors already say what is wrong
        raise
    except Exception as exc:
        raise PluginError(
            f"{kind} {name!r}: its constructor raised {type(exc).__name__}: {exc}"
        ) from exc
