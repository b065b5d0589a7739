"""docs/api.md from the docstrings: every package's curated ``__all__``, each name with its
signature and the first paragraph of its docstring.

``python -m bevhil.apidoc > docs/api.md`` writes it; tests/test_api_docs.py checks that the
page in the repository is what the code says.
"""

from __future__ import annotations

import importlib
import inspect
import re
from typing import Any

#: the packages users import from, in the order of the data path (docs/api.md's sections)
PACKAGES = ("bevhil", "bevhil.config", "bevhil.sim", "bevhil.rt", "bevhil.canio",
            "bevhil.faults", "bevhil.replay", "bevhil.testing", "bevhil.ecu", "bevhil.reports",
            "bevhil.rundir", "bevhil.sweep")

_ROLE = re.compile(r":(?:mod|func|class|data|meth|attr|obj|exc):`~?([^`]+)`")


def _first_paragraph(doc: str | None) -> str:
    if not doc:
        return ""
    para = inspect.cleandoc(doc).split("\n\n")[0]
    return _ROLE.sub(r"`\1`", " ".join(line.strip() for line in para.splitlines()))


def _signature(obj: Any) -> str:
    try:
        sig = str(inspect.signature(obj))
    except (TypeError, ValueError):
        return ""
    sig = re.sub(r" at 0x[0-9a-f]+", "", sig)
    return sig if len(sig) <= 160 else "(...)"  # a dataclass's every field: see its module


def render() -> str:
    out = ["# API", "",
           "What users import, package by package: each package's `__all__` (generated from "
           "the docstrings by `python -m bevhil.apidoc`; tests/test_api_docs.py keeps this "
           "page equal to the code). Units are SI unless a name says otherwise.", ""]
    for pkg in PACKAGES:
        mod = importlib.import_module(pkg)
        out += [f"## `{pkg}`", "", _first_paragraph(mod.__doc__), ""]
        for name in mod.__all__:
            obj = getattr(mod, name)
            if inspect.isclass(obj):
                kind = "exception" if issubclass(obj, BaseException) else "class"
                out.append(f"- **`{name}{_signature(obj) if kind == 'class' else ''}`** ({kind}): "
                           f"{_first_paragraph(obj.__doc__)}")
            elif callable(obj) and not isinstance(obj, (int, float, str)):
                doc = getattr(obj, "__doc__", None) or getattr(getattr(obj, "py_func", None),
                                                                "__doc__", None)
                out.append(f"- **`{name}{_signature(getattr(obj, 'py_func', obj))}`**: "
                           f"{_first_paragraph(doc)}")
            else:
                out.append(f"- **`{name}`** = `{obj!r}`" if isinstance(obj, (int, float, str, tuple))
                           and len(repr(obj)) < 60 else f"- **`{name}`** ({type(obj).__name__})")
        out.append("")
    return "\n".join(out).rstrip() + "\n"


if __name__ == "__main__":
    print(render(), end="")  # noqa: T201  (the generator's output is the page)
