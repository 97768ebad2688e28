"""Test configuration: one BLAS thread (the matrices are tiny; see hybridcont/__init__.py)."""
import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

# Ctrl-C must reach the commands the signal tests start. A shell without job control starts a
# background job (`pytest ... &`, a script run in the background) with SIGINT ignored, and an
# ignored signal stays ignored across exec: every child would ignore SIGINT and those tests would
# hang until their timeouts. Children of a process whose SIGINT is handled start with the default.
import signal as _signal

if _signal.getsignal(_signal.SIGINT) is _signal.SIG_IGN:
    _signal.signal(_signal.SIGINT, _signal.default_int_handler)


def readme_problem(tmp_path_factory, name="soft_stop"):
    """A folder holding the README's example problem file ("Problem files") as printed, with an
    empty ``runs`` folder: the tests run the problem a reader writes from the README."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    at = text.index("`problem.py` builds the hybrid system with `SystemBuilder` and returns")
    code = re.search(r"```python\n(.*?)```", text[at:], re.S).group(1)
    d = tmp_path_factory.mktemp(name)
    (d / "problem.py").write_text(code)
    (d / "runs").mkdir()
    return d
