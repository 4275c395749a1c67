"""The measured figures in README.md and docs/ match the committed results files (docs/results/).

Needs no Blender and renders nothing: tools/docs_figures.py only reads JSON. When a check here
fails after a code change, re-measure (make docs-figures ONLY=…) or re-render
(python tools/docs_figures.py render) and commit the results file with the pages.
"""
import json
import re
import sys
from pathlib import Path

import pytest
from support import ROOT

sys.path.insert(0, str(ROOT / "tools"))
import docs_figures  # noqa: E402


def test_every_block_matches_its_results_file():
    problems = docs_figures.check(ROOT)
    assert not problems, "figures blocks out of date or broken:\n" + "\n".join(problems)


def test_every_results_file_a_block_names_is_committed():
    blocks = [b for doc in docs_figures.documents(ROOT)
              for b in docs_figures.parse(doc, (ROOT / doc).read_text(encoding="utf-8").split("\n"))[0]]
    assert blocks, "no figures blocks found in README.md or docs/"
    missing = sorted({f"{b.where}: docs/results/{b.source}" for b in blocks
                      if not b.source or not (ROOT / "docs" / "results" / b.source).is_file()})
    assert not missing, "blocks name results files that are missing:\n" + "\n".join(missing)


def _tree(tmp_path, text, results=None):
    """A minimal repository: README.md holding ``text`` and docs/results/ with ``results``."""
    (tmp_path / "docs" / "results").mkdir(parents=True)
    (tmp_path / "README.md").write_text(text, encoding="utf-8")
    for name, data in (results or {}).items():
        (tmp_path / "docs" / "results" / name).write_text(json.dumps(data), encoding="utf-8")
    return tmp_path


DILIGENT = {"rows": [{"object": "ball", "method": "robust", "bits": 16, "mean_deg": 2.0123, "median_deg": 2.05,
                      "p95_deg": 2.79, "seconds": 1.3, "reference": ""}],
            "reference_least_squares_8bit": {"ball": 4.61}, "target_robust_16bit": {"ball": 2.5}}
STALE = ("# Title\n\ntext before\n\n<!-- figures:diligent source=diligent.json -->\n\n"
         "| object | mean ° |\n|---|---|\n| ball | 9.99 |\n\n<!-- /figures:diligent -->\n\ntext after\n")


def test_render_rewrites_a_stale_block_and_check_then_passes(tmp_path):
    root = _tree(tmp_path, STALE, {"diligent.json": DILIGENT})
    problems = docs_figures.check(root)
    assert len(problems) == 1 and "figures:diligent" in problems[0] and "differs" in problems[0]
    changed, problems = docs_figures.render(root)
    assert changed == [Path("README.md")] and not problems
    text = (root / "README.md").read_text(encoding="utf-8")
    assert "9.99" not in text and "| ball | robust | 16-bit | 2.01 |" in text
    assert text.startswith("# Title\n\ntext before\n") and text.endswith("<!-- /figures:diligent -->\n\ntext after\n")
    assert docs_figures.check(root) == []
    assert docs_figures.render(root) == ([], [])          # a second render changes nothing
    # a measured value that moves is a stale block again
    DILIGENT_MOVED = json.loads(json.dumps(DILIGENT))
    DILIGENT_MOVED["rows"][0]["mean_deg"] = 2.5
    (root / "docs" / "results" / "diligent.json").write_text(json.dumps(DILIGENT_MOVED), encoding="utf-8")
    assert any("differs" in p for p in docs_figures.check(root))


def test_a_block_naming_a_missing_results_file_fails(tmp_path):
    root = _tree(tmp_path, STALE.replace("source=diligent.json", "source=nowhere.json"), {"diligent.json": DILIGENT})
    problems = docs_figures.check(root)
    assert len(problems) == 1 and "nowhere.json" in problems[0] and "missing" in problems[0]
    before = (root / "README.md").read_text(encoding="utf-8")
    changed, problems = docs_figures.render(root)
    assert not changed and problems and (root / "README.md").read_text(encoding="utf-8") == before
    assert docs_figures.main(["--check", "--root", str(root)]) == 1


def test_broken_markers_and_unknown_names_are_reported(tmp_path):
    text = ("<!-- figures:diligent source=diligent.json -->\nno end\n\n"
            "<!-- figures:no-such-block source=diligent.json -->\n<!-- /figures:no-such-block -->\n"
            "<!-- /figures:orphan -->\n"
            "```\n<!-- figures:inside-a-fence source=x.json -->\n```\n")
    root = _tree(tmp_path, text, {"diligent.json": DILIGENT})
    problems = "\n".join(docs_figures.check(root))
    assert "not closed" in problems and "no-such-block" in problems and "orphan" in problems
    assert "inside-a-fence" not in problems


def test_the_readme_picture_is_committed_and_small():
    picture = ROOT / docs_figures.PICTURE
    assert picture.is_file(), f"{docs_figures.PICTURE} is missing: python tools/docs_figures.py collect demo"
    assert picture.stat().st_size <= docs_figures.PICTURE_MAX_BYTES
    assert picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_readme_starts_with_the_two_commands_and_stays_short():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").split("\n")
    assert len(lines) <= 260, f"README.md has {len(lines)} lines: move detail into docs/"
    head = "\n".join(lines[:8])
    assert "make run" in head and "make test" in head


def _slug(heading):
    """GitHub's anchor of a markdown heading."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text, flags=re.UNICODE).replace(" ", "-")


def test_relative_links_in_the_docs_resolve():
    broken = []
    for doc in docs_figures.documents(ROOT):
        text = (ROOT / doc).read_text(encoding="utf-8")
        text = re.sub(r"```.*?```", "", text, flags=re.S)
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target):
                continue
            path, _, anchor = target.partition("#")
            file = (ROOT / doc).parent / path if path else ROOT / doc
            if not file.exists():
                broken.append(f"{doc}: {target} (no such file)")
            elif anchor and file.suffix == ".md":
                headings = re.findall(r"^#+ (.+)$", file.read_text(encoding="utf-8"), flags=re.M)
                if anchor not in {_slug(h) for h in headings}:
                    broken.append(f"{doc}: {target} (no such heading)")
    assert not broken, "\n".join(broken)


@pytest.mark.parametrize("name", sorted(docs_figures.MEASUREMENTS))
def test_each_measurement_feeds_a_block(name):
    target = docs_figures.MEASUREMENTS[name].target
    used = {b.source for doc in docs_figures.documents(ROOT)
            for b in docs_figures.parse(doc, (ROOT / doc).read_text(encoding="utf-8").split("\n"))[0]}
    assert (ROOT / "docs" / "results" / target).is_file(), \
        f"docs/results/{target} is not committed: measure it (make docs-figures ONLY={name}) and commit it"
    assert target in used, f"docs/results/{target} is committed but no block shows it"


def test_diligent_is_skipped_with_a_message_without_its_data(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("GLOSSSCAN_DILIGENT", raising=False)
    assert docs_figures.measure(["diligent"], root=tmp_path) == []
    assert "skipped" in capsys.readouterr().out and not (tmp_path / "docs" / "results").exists()
