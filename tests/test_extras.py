"""A missing optional dependency names the extra that installs it (``pip install "sb3_advcomm[...]"``).

The cases run in a fresh interpreter, each with its library refused at import (``sys.modules[name] =
None``, Python's own way of blocking an import), as on a machine where the extra was never installed.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

CASES = {
    "pettingzoo": (
        "pettingzoo",
        "import sb3_advcomm; sb3_advcomm.envs.parallel_env('AdvComm/CoverageMini-v0')",
        "envs",
    ),
    "mpe2": ("mpe2", "import sb3_advcomm; sb3_advcomm.make_vec_env('AdvComm/MPE-SpreadClaims-v0', 1)", "envs"),
    "vmas": ("vmas", "import sb3_advcomm; sb3_advcomm.make_vec_env('AdvComm/VMAS-Dispersion-v0', 1)", "envs"),
    "sklearn": (
        "sklearn",
        "import numpy as np; from sb3_advcomm.interpreter.decoder import mean_average_precision as m; "
        "m(np.ones((2, 3, 3)), np.ones((2, 3, 3)), np.ones((2, 3, 3)))",
        "zoo",
    ),
    "rl_zoo3": ("rl_zoo3", "import zoo.train", "zoo"),
}


SCRIPT = """
import json, sys
cases, seen = json.loads(sys.argv[1]), {}
for name, (blocked, code, _) in cases.items():
    saved = sys.modules.get(blocked)
    sys.modules[blocked] = None
    try:
        exec(code)
    except ModuleNotFoundError as error:
        seen[name] = str(error)
    else:
        seen[name] = "NO ERROR"
    finally:
        if saved is None:
            del sys.modules[blocked]
        else:
            sys.modules[blocked] = saved
print(json.dumps(seen))
"""


@pytest.fixture(scope="module")
def messages() -> dict[str, str]:
    """Each case's error message, from one fresh interpreter (the cases one after the other)."""
    result = subprocess.run(
        [sys.executable, "-c", SCRIPT, json.dumps(CASES)], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_missing_optional_library_names_its_extra(case: str, messages: dict[str, str]) -> None:
    blocked, _, extra = CASES[case]
    assert f"needs {blocked.split('.')[0]}" in messages[case], messages[case]
    assert f'pip install "sb3_advcomm[{extra}]"' in messages[case], messages[case]
