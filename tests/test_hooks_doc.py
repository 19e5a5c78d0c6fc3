"""docs/hooks.md is generated from tapkit/hookspecs.py (scripts/gen_hooks_doc.py) and kept
current: a hookspec changed without regenerating the page fails here."""

from __future__ import annotations

import importlib.util
import inspect
import subprocess
import sys
from pathlib import Path

from tapkit import hookspecs

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "gen_hooks_doc.py"


def _generator():
    spec = importlib.util.spec_from_file_location("gen_hooks_doc", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_docs_hooks_md_is_up_to_date():
    generator = _generator()
    assert (REPO / "docs" / "hooks.md").read_text() == generator.render(), (
        f"docs/hooks.md is out of date with tapkit/hookspecs.py: run `{generator.COMMAND}`"
    )


def test_every_hook_and_its_documentation_is_on_the_page():
    text = _generator().render()
    hooks = [name for name in dir(hookspecs) if name.startswith("tapkit_")]
    assert hooks
    for name in hooks:
        assert f"## `{name}(" in text, name
        first_line = inspect.getdoc(getattr(hookspecs, name)).splitlines()[0]
        assert first_line.replace("``", "`") in text, name


def test_check_mode_reports_a_stale_page(tmp_path, monkeypatch):
    generator = _generator()
    stale = tmp_path / "hooks.md"
    stale.write_text("# Hook reference\n\nsomething old\n")
    monkeypatch.setattr(generator, "OUTPUT", stale)
    monkeypatch.setattr(generator, "ROOT", tmp_path)
    assert generator.main(["--check"]) == 1
    assert generator.main([]) == 0 and generator.main(["--check"]) == 0
    assert stale.read_text() == generator.render()


def test_the_script_runs_from_a_checkout():
    result = subprocess.run([sys.executable, str(SCRIPT), "--check"], cwd=REPO,
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
