"""The Python examples of docs/api.md run as written."""

import re
from pathlib import Path

import pytest

API = Path(__file__).resolve().parents[1] / "docs" / "api.md"
BLOCKS = re.findall(r"```python\n(.*?)```", API.read_text(), flags=re.S)


def test_the_page_has_its_three_recipes():
    assert len(BLOCKS) == 3


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_api_example_runs(index, capsys):
    from cfu.controllers import CONTROLLERS
    from cfu.critics import CRITICS

    before = set(CRITICS), set(CONTROLLERS)
    try:
        exec(compile(BLOCKS[index], f"docs/api.md[{index}]", "exec"), {"__name__": f"api_example_{index}"})
    finally:
        for name in set(CRITICS) - before[0]:  # an example's critic or controller does not leak into other tests
            CRITICS.pop(name)
        for name in set(CONTROLLERS) - before[1]:
            CONTROLLERS.pop(name)
    assert capsys.readouterr().out or index == 2
