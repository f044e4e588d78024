"""Every results page's table is what its maker prints from the committed runs."""

import pytest
from conftest import ROOT

from brax_safe.tools import safe_default, safety_report


def _printed(capsys) -> list[str]:
    return [line for line in capsys.readouterr().out.splitlines() if line.strip()]


def test_the_safe_by_default_table_is_what_its_tool_makes_of_the_committed_runs(
        monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    assert safe_default.main([]) == 0
    printed = _printed(capsys)
    assert len(printed) > 3
    for page in ("results/safe_default/README.md", "results/safety/README.md"):
        lines = (ROOT / page).read_text().splitlines()
        missing = [line for line in printed if line not in lines]
        assert not missing, (page, missing[:3])


def test_the_fleet_table_is_what_its_tool_makes_of_the_committed_runs(monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    assert safe_default.main(["--fleet"]) == 0
    printed = _printed(capsys)
    assert len(printed) > 5
    lines = (ROOT / "results/safe_default/README.md").read_text().splitlines()
    missing = [line for line in printed if line not in lines]
    assert not missing, missing[:3]


def test_the_safety_pages_tables_are_what_its_tool_makes_of_the_committed_runs(
        monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    assert safety_report.main(["--no-figures"]) == 0
    printed = [line.replace("## ", "### ", 1) if line.startswith("## ") else line
               for line in _printed(capsys)]
    lines = (ROOT / "results/safety/README.md").read_text().splitlines()
    missing = [line for line in printed if line not in lines]
    assert len(printed) > 30 and not missing, missing[:3]


@pytest.mark.parametrize("page", sorted(p.relative_to(ROOT).as_posix()
                                        for p in (ROOT / "results").rglob("*.md")))
def test_every_results_page_opens_with_what_holds_at_todays_defaults(page):
    """Its first section, at most 30 lines, says what holds today, or where that is."""
    text = (ROOT / page).read_text().splitlines()
    head = next((i for i, line in enumerate(text[1:], 1) if line.startswith("## ")), len(text))
    opening = "\n".join(text[:head])
    assert head <= 30, f"{page}: its opening runs {head} lines"
    assert "today" in opening.lower(), f"{page}: its opening does not say what holds today"


def test_the_maze_budget_table_is_what_its_tool_prints(capsys):
    from brax_safe.tools import maze_budgets

    assert maze_budgets.main([]) == 0
    printed = _printed(capsys)
    lines = (ROOT / "results/mazes/README.md").read_text().splitlines()
    missing = [line for line in printed if line not in lines]
    assert len(printed) > 10 and not missing, missing[:3]


def test_the_fleets_tables_are_what_its_tool_makes_of_the_committed_runs(monkeypatch, capsys):
    from brax_safe.tools import speed_report

    monkeypatch.chdir(ROOT)
    assert speed_report.main([]) == 0
    printed = _printed(capsys)
    lines = (ROOT / "results/speed/README.md").read_text().splitlines()
    missing = [line for line in printed if line not in lines]
    assert len(printed) > 8 and not missing, missing[:3]


def test_the_fall_audit_table_is_what_its_tool_makes_of_the_committed_audits(monkeypatch,
                                                                             capsys):
    monkeypatch.chdir(ROOT)
    lines = (ROOT / "results/safe_default/README.md").read_text().splitlines()
    for runs in ([], ["results/safe_default/fleet/audit_fall_radius/*"]):
        assert safe_default.main(["--audit", *runs]) == 0
        printed = _printed(capsys)
        assert len(printed) == 6  # the header, its rule, two mazes at 64 and 2048 envs
        missing = [line for line in printed if line not in lines]
        assert not missing, (runs, missing[:3])
