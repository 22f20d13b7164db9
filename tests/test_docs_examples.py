"""The worked examples of the manual run and print the numbers the pages show (slow).

Each page's ``console`` blocks are run in a scratch directory, in order, and every output
line the page shows must appear in the real output with its numbers (tests/docs_examples.py).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from docs_examples import check_output, examples, run_page

ROOT = Path(__file__).resolve().parents[1]
PAGES = ["docs/getting-started.md", "docs/guide/identify.md", "docs/guide/tune.md",
         "docs/guide/robust.md", "docs/guide/rig.md", "docs/guide/hil.md",
         "docs/guide/reproduce.md"]


def test_every_page_has_examples_to_run():
    for page in PAGES:
        assert examples(ROOT / page), f"{page} shows no console example"


def test_output_check_compares_numbers_and_order():
    from docs_examples import Example

    ex = Example("servotune x", ["fit (simulation)  76.908 %", "...", "wrote model.json"])
    assert check_output(ex, "a\nfit (simulation)        76.9079 %\nb\nwrote model.json\n") == []
    assert check_output(ex, "fit (simulation) 70.1 %\nwrote model.json\n") != []
    assert check_output(ex, "wrote model.json\nfit (simulation) 76.908 %\n") != []
    prefix = Example("servotune x", ["PSO tuning (single): itae = 0.00109304 ..."])
    assert check_output(prefix, "PSO tuning (single): itae = 0.00109304  [3.32 s]") == []
    assert check_output(prefix, "PSO tuning (single): itae = 0.0011  [3.32 s]") != []


@pytest.mark.slow
@pytest.mark.parametrize("page", PAGES)
def test_page_examples_print_what_the_page_shows(page, tmp_path):
    problems = run_page(ROOT / page, tmp_path)
    assert not problems, "\n".join(problems)
