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
