import pathlib
import re

import torch


def test_readme_example_runs(capsys):
    text = (pathlib.Path(__file__).parents[1] / "README.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    assert len(code.strip().splitlines()) <= 15
    dtype = torch.get_default_dtype()
    try:
        exec(compile(code, "README.md", "exec"), {})
    finally:
        torch.set_default_dtype(dtype)
    out = capsys.readouterr().out
    err = float(re.search(r"= ([0-9.e+-]+)", out).group(1))
    assert err < 1e-12 and "float32" in out
