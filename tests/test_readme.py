"""The README's composition example runs as written (so the README cannot drift from the code)."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _compose_example() -> str:
    section = README.read_text().split("## Compose your own pipeline", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.DOTALL)
    assert len(blocks) == 1, f"expected one python block under 'Compose your own pipeline', found {len(blocks)}"
    return blocks[0]


def test_the_compose_example_runs(capsys, monkeypatch):
    monkeypatch.chdir(README.parent)  # the example loads checkpoints/base, relative to the repository root
    exec(compile(_compose_example(), f"{README}:compose-example", "exec"), {"__name__": "readme_example"})
    assert "BC loss" in capsys.readouterr().out
