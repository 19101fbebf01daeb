"""The examples in README.md and in docstrings run as written and print what they show."""

import doctest
import re
from pathlib import Path

import numpy as np
import pytest

import rewardrisk.risk.summary

README = Path(__file__).resolve().parents[1] / "README.md"


@pytest.mark.slow  # the README trains several agents: most of a minute
def test_readme_examples_print_what_they_show():
    """Every ```pycon block of the README is a doctest; later blocks use names from earlier ones."""
    text = README.read_text()
    blocks = re.findall(r"```pycon\n(.*?)```", text, flags=re.S)
    assert len(blocks) >= 4
    parser, runner = doctest.DocTestParser(), doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE)
    globs: dict = {}
    with np.printoptions():  # the README sets numpy's print precision; leave other tests theirs
        for i, block in enumerate(blocks):
            test = parser.get_doctest(block, globs, f"README block {i + 1}", str(README), 0)
            runner.run(test, clear_globs=False)
            globs = test.globs
    assert runner.summarize(verbose=False).failed == 0
    assert "```python" not in text  # no unchecked Python examples


@pytest.mark.parametrize("module", [rewardrisk.risk.summary])
def test_doctests(module):
    result = doctest.testmod(module)
    assert result.attempted > 0 and result.failed == 0
