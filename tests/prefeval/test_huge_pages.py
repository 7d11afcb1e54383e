"""prefeval asks torch for transparent huge pages unless the environment says otherwise."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

READ = "import prefeval, os; print(os.environ['THP_MEM_ALLOC_ENABLE'])"


@pytest.mark.parametrize("given, expected", [(None, "1"), ("0", "0"), ("1", "1")])
def test_importing_prefeval_enables_torch_s_huge_pages_unless_told_not_to(given, expected):
    env = {k: v for k, v in os.environ.items() if k != "THP_MEM_ALLOC_ENABLE"}
    if given is not None:
        env["THP_MEM_ALLOC_ENABLE"] = given
    out = subprocess.run([sys.executable, "-c", READ], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == expected
