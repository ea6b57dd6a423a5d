"""The README and docs/ stay true to the repository: the README's Python example is
``examples/custom_loop.py`` (which ``test_example.py`` runs), every relative link and anchor
resolves, no text names a machine's absolute paths, and the keys docs/faults.md says a resume
may change are the library's list."""

from __future__ import annotations

import itertools
import re
import unicodedata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "CHANGELOG.md"]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces to '-'."""
    text = re.sub(r"`", "", heading.strip().lower())
    kept = "".join(ch for ch in text if ch in " -_" or unicodedata.category(ch)[0] in ("L", "N"))
    return kept.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", path.read_text(encoding="utf-8"), flags=re.S)
    return {slug(m.group(1)) for m in re.finditer(r"^#+ (.+)$", text, flags=re.M)}


def test_readme_example_is_the_custom_loop_example():
    example = (ROOT / "examples" / "custom_loop.py").read_text(encoding="utf-8")
    code = example.split('"""', 2)[2].lstrip("\n")  # the file after its module docstring
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert f"```python\n{code}```" in readme, (
        "README's custom-loop block differs from examples/custom_loop.py: copy the file's code "
        "(after its docstring) into the README"
    )


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_and_anchors_resolve(doc):
    text = re.sub(r"```.*?```", "", doc.read_text(encoding="utf-8"), flags=re.S)
    broken = []
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target):
            continue  # an external address
        path, _, anchor = target.partition("#")
        file = (doc.parent / path).resolve() if path else doc
        if not file.exists():
            broken.append(f"{target} (no such file)")
        elif anchor and file.suffix == ".md" and anchor not in anchors(file):
            broken.append(f"{target} (no such heading)")
    assert not broken, f"{doc.name}: " + ", ".join(broken)


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_machine_paths(doc):
    found = re.findall(r"(?<![\w.~])/(?:work|root|tmp|home)/\S*", doc.read_text(encoding="utf-8"))
    assert not found, f"{doc.name} names absolute machine paths: {found[:5]}"


def test_readme_test_command_is_ci_s():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    commands = re.search(r"```bash\n(.*?)```", readme.split("## Set-up", 1)[1], flags=re.S)
    for line in commands.group(1).splitlines()[1:]:  # the venv line is the user's, not CI's
        assert line in ci, f".ci/run does not run the README's set-up command {line!r}"


def expand_keys(pattern: str) -> list[str]:
    """A config key as the docs write a family of them: ``{a,b}.{c,d}_every`` is four keys,
    ``eval.*`` the section ``eval``."""
    parts = re.split(r"\{([^}]*)\}", pattern.removesuffix(".*"))  # odd parts: alternatives
    choices = [part.split(",") if i % 2 else [part] for i, part in enumerate(parts)]
    return ["".join(combination) for combination in itertools.product(*choices)]


def test_resume_keys_in_the_docs_are_the_library_list():
    """docs/faults.md lists the keys a resume may change: exactly ``SAFE_ON_RESUME``."""
    from torchrl_modip.training.setup import SAFE_ON_RESUME

    faults = (ROOT / "docs" / "faults.md").read_text(encoding="utf-8")
    row = next(line for line in faults.splitlines() if line.startswith("| `resume=true` with"))
    listed = row.split("configuration; ", 1)[1].split(" are applied", 1)[0]
    keys = [key for pattern in re.findall(r"`([^`]+)`", listed) for key in expand_keys(pattern)]
    assert sorted(keys) == sorted(SAFE_ON_RESUME)
