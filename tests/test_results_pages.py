"""Every results page's table is what its maker prints from the committed runs."""

from conftest import ROOT

from brax_safe.tools import safe_default


def test_the_safe_by_default_table_is_what_its_tool_makes_of_the_committed_runs(
        monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    assert safe_default.main([]) == 0
    printed = [line for line in capsys.readouterr().out.splitlines() if line.strip()]
    assert len(printed) > 3
    for page in ("results/safe_default/README.md", "results/safety/README.md"):
        lines = (ROOT / page).read_text().splitlines()
        missing = [line for line in printed if line not in lines]
        assert not missing, (page, missing[:3])
