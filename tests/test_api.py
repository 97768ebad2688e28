"""The Python API: the README's "Python API" section runs as written (paths redirected to a
temporary folder) and gives the paper's first fold and grazing; StoredBranch against the raw
reader."""
import re
from pathlib import Path

import numpy as np
import pytest

import hybridcont as hc
from hybridcont.io.hdf5 import read_branch

ROOT = Path(__file__).resolve().parents[1]


def _readme_api_block():
    text = (ROOT / "README.md").read_text()
    sec = text[text.index("## Python API"):]
    sec = sec[:sec.index("\n## ", 5)]
    return re.search(r"```python\n(.*?)```", sec, re.S).group(1)


def test_readme_api_section_runs(tmp_path):
    pytest.importorskip("pandas")
    code = _readme_api_block()
    code = code.replace('"problems/', f'"{ROOT}/problems/').replace('"out/', f'"{tmp_path}/')
    env = {}
    exec(compile(code, "README.md (Python API)", "exec"), env)
    br = env["br"]
    # the independent values of the first fold and grazing of fig5 (README's fig5 table: shooting on exact flows)
    assert env["fold"].param == pytest.approx(72.283092, abs=2e-6)
    assert min(env["grazings"], key=lambda v: abs(v - 72.277125)) == pytest.approx(72.277125, abs=2e-6)
    assert len(env["table"]) == len(br) and list(env["table"]["T"]) == list(br.param)
    assert set(env["points"]["name"]) == {s.name for s in br.special}
    assert (tmp_path / "first_fold.png").stat().st_size > 5000
    # the branch's arrays are the file's
    raw = read_branch(tmp_path / "first_fold.h5", "first_fold")
    assert np.array_equal(br["Tc"], raw["points"]["Tc"]) and np.array_equal(br.stable, raw["points"]["stable"] != 0)
    assert br.units["Tc"] == "ms" and br.units["T"] == "ms"
    prof = env["profile"]
    assert prof["label"] == "SN" and len(prof["segments"]) == len(prof["modes"])
    with pytest.raises(hc.InputError, match="no special point 'PD7'"):
        br.point("PD7")
