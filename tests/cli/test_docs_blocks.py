"""The "real output" blocks of README.md and docs/*.md are what the code prints now.

tools/docs_blocks.py (``make docs``) runs every block's commands once for this module, in the
embedded mode (about 30 s); each block is compared with the markdown modulo ids, times,
durations and versions (``normalise``), and nothing else.
"""

from __future__ import annotations

import re

import pytest

from tools import docs_blocks

DOCUMENTED = docs_blocks.documented()


@pytest.fixture(scope="module")
def printed(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("docs-blocks")
    blocks = docs_blocks.generate(workdir)
    return workdir, blocks


def test_every_block_has_its_commands_and_its_marker(printed):
    _, blocks = printed
    assert set(blocks) == set(DOCUMENTED), (
        "blocks without a marker in README.md or docs/: "
        f"{sorted(set(blocks) - set(DOCUMENTED))}; markers without a step in tools/docs_blocks.py: "
        f"{sorted(set(DOCUMENTED) - set(blocks))}"
    )


@pytest.mark.parametrize("name", sorted(DOCUMENTED))
def test_the_block_is_what_the_code_prints(printed, name):
    _, blocks = printed
    doc, body = DOCUMENTED[name]
    assert name in blocks, f"{doc}: block {name!r} is produced by no step of tools/docs_blocks.py"
    diff = docs_blocks.difference(doc, name, body, blocks[name])
    assert not diff, f"{doc}: block {name!r} is not what the code prints now; run make docs\n{diff}"


def test_no_block_shows_a_machine_path(printed):
    workdir, blocks = printed
    for name, text in blocks.items():
        for path in (str(workdir), str(workdir.resolve()), str(docs_blocks.ROOT)):
            assert path not in text, (name, path)
        assert not re.search(r"(?<![\w.:])/(tmp|home|work|root|Users)/", text), name


def test_a_changed_figure_is_a_difference_and_an_id_is_not(printed):
    """normalise is narrow: another run's ids and times pass, another α does not."""
    _, blocks = printed
    text = blocks["readme-walkthrough"]
    run_id = re.search(r"\b[0-9a-f]{32}\b", text)[0]
    batch = re.search(r"\b[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}\b", text)[0]
    moved = text.replace(run_id, "0" * 32).replace(batch, "00000000-0000-4000-8000-000000000000")
    assert docs_blocks.normalise(moved) == docs_blocks.normalise(text)
    for figure in (r"\b0\.\d{3,}", r"revision \d+"):  # an α of the table, the schema's revision
        end = re.search(figure, text).end()
        changed = text[:end - 1] + str((int(text[end - 1]) + 1) % 10) + text[end:]
        assert docs_blocks.normalise(changed) != docs_blocks.normalise(text), figure
