"""The README stays a few screens and every page it moved to docs/ is reachable; no link points nowhere."""

import re
import subprocess
import sys

import pytest

from conftest import ROOT

PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def anchors(path) -> set:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to dashes."""
    headings = re.findall(r"(?m)^#+ (.+)$", path.read_text())
    return {re.sub(r"[^\w\- ]", "", h).strip().lower().replace(" ", "-") for h in headings}


def test_readme_is_at_most_12_kb_and_links_every_docs_page():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.encode()) <= 12 * 1024
    linked = set(LINK.findall(readme))
    for page in (ROOT / "docs").glob("*.md"):
        assert f"docs/{page.name}" in linked, f"{page.name} is not reachable from the README"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_relative_links_resolve(page):
    for target in LINK.findall(page.read_text()):
        if target.startswith(("http://", "https://", "mailto:")):
            continue
        path, _, anchor = target.partition("#")
        resolved = (page.parent / path).resolve() if path else page
        assert resolved.exists(), f"{page.name}: {target} does not exist"
        if anchor and resolved.suffix == ".md":
            assert anchor in anchors(resolved), f"{page.name}: no heading #{anchor} in {resolved.name}"


def test_the_flag_tables_of_docs_flags_md_are_the_scripts_flags():
    proc = subprocess.run([sys.executable, "scripts/flags_doc.py", "--check"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_the_flag_tables_name_every_flag_of_every_script():
    import dataclasses
    import importlib

    page = (ROOT / "docs" / "flags.md").read_text()
    for path in [*ROOT.glob("pebble_*.py"), ROOT / "sac_true_reward.py", ROOT / "pref_ppo.py"]:
        for field in dataclasses.fields(importlib.import_module(path.stem).Args):
            assert f"`--{field.name.replace('_', '-')}`" in page, f"{path.name}: --{field.name} not in docs/flags.md"
