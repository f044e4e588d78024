"""CI runs exactly what the README tells a newcomer to run."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _bash_blocks(text):
    return re.findall(r"```bash\n(.*?)```", text, flags=re.S)


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    test_cmds = [b.strip() for b in _bash_blocks(readme) if "pytest" in b]
    assert len(test_cmds) >= 1
    ci = (ROOT / ".ci" / "run").read_text()
    assert test_cmds[0] in ci.splitlines()


def test_readme_first_command_installs_and_runs_train_py():
    readme = (ROOT / "README.md").read_text()
    first = _bash_blocks(readme)[0].strip()
    assert "pip install" in first and "train.py" in first
