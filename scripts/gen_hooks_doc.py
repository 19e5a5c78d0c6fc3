"""Render docs/hooks.md from tapkit/hookspecs.py, the one source of truth for the hooks.

    python scripts/gen_hooks_doc.py            # rewrite docs/hooks.md
    python scripts/gen_hooks_doc.py --check    # exit 1 if docs/hooks.md is out of date

tests/test_hooks_doc.py runs the check, so a hookspec changed without regenerating the page
fails the tests. The page is the module docstring, then each hook in source order with its
signature and docstring; Google-style ``Args:`` and ``Returns:`` sections and reST markup
(``::`` blocks, ``:role:`x``` references) are turned into Markdown.
"""

from __future__ import annotations

import argparse
import inspect
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUTPUT = ROOT / "docs" / "hooks.md"
COMMAND = "python scripts/gen_hooks_doc.py"

_ROLE = re.compile(r":[a-z]+:`~?([^`]+)`")  # :data:`hookimpl` -> `hookimpl`
_LITERAL = re.compile(r"``([^`]+)``")  # reST ``code`` -> Markdown `code`
_SECTION = re.compile(r"^(Args|Arguments|Returns|Raises|Yields|Example|Examples|Note):\s*$")


def _inline(text: str) -> str:
    """reST roles and literals to Markdown code spans."""
    text = _ROLE.sub(lambda m: f"`{m.group(1).split('.')[-1]}`", text)
    return _LITERAL.sub(r"`\1`", text)


def _markdown(doc: str) -> str:
    """A Google-style docstring (already dedented) as Markdown."""
    out: list[str] = []
    lines = doc.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        section = _SECTION.match(line)
        if line.rstrip().endswith("::"):  # a reST literal block: the indented lines after it
            out.append(_inline(line.rstrip()[:-2].rstrip() + ":"))
            block: list[str] = []
            i += 1
            while i < len(lines) and (not lines[i].strip() or lines[i].startswith(" ")):
                block.append(lines[i])
                i += 1
            out += ["", "```python", *inspect.cleandoc("\n".join(block)).splitlines(), "```", ""]
            continue
        if section:
            out += [f"**{section.group(1)}:**", ""]
            i += 1
            entries: list[str] = []
            while i < len(lines) and (not lines[i].strip() or lines[i].startswith(" ")):
                text = lines[i].strip()
                if not text:
                    pass
                elif section.group(1) in ("Args", "Arguments") and not lines[i].startswith(
                        " " * 5):
                    name, _, rest = text.partition(":")
                    entries.append(f"- `{name.strip()}`: {rest.strip()}")
                elif entries:
                    entries[-1] += " " + text
                else:
                    entries.append(text)
                i += 1
            out += [_inline(e) for e in entries]
            if i < len(lines):
                out.append("")
            continue
        out.append(_inline(line))
        i += 1
    return "\n".join(out).strip()


def _signature(function) -> str:
    """``name(arg: Type) -> Type`` from the (string) annotations, without their quotes."""
    signature = inspect.signature(function)
    params = []
    for param in signature.parameters.values():
        annotation = param.annotation
        params.append(param.name if annotation is inspect.Parameter.empty
                      else f"{param.name}: {annotation}")
    returns = signature.return_annotation
    tail = "" if returns is inspect.Signature.empty else f" -> {returns}"
    return f"{function.__name__}({', '.join(params)}){tail}"


def render() -> str:
    """The text of docs/hooks.md for the hookspecs tapkit has now."""
    from tapkit import hookspecs

    marker = f"{hookspecs.PROJECT}_spec"  # the attribute pluggy's HookspecMarker sets
    hooks = [f for name, f in vars(hookspecs).items()
             if name.startswith("tapkit_") and hasattr(f, marker)]
    hooks.sort(key=lambda f: f.__code__.co_firstlineno)  # source order
    parts = [
        "# Hook reference",
        "",
        f"<!-- Generated from tapkit/hookspecs.py by `{COMMAND}`; do not edit by hand. -->",
        "",
        _markdown(inspect.getdoc(hookspecs) or ""),
        "",
        "Writing a plugin, step by step: [plugins.md](plugins.md).",
    ]
    for hook in hooks:
        parts += ["", f"## `{_signature(hook)}`", "", _markdown(inspect.getdoc(hook) or "")]
    return "\n".join(parts) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true",
                        help="do not write; exit 1 if docs/hooks.md differs from the hookspecs")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        if OUTPUT.read_text() != text:
            print(f"{OUTPUT.relative_to(ROOT)} is out of date: run `{COMMAND}`", file=sys.stderr)
            return 1
        return 0
    OUTPUT.write_text(text)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))  # run from a checkout without installing tapkit
    sys.exit(main())
