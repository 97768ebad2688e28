"""Executors: the local process pool and a Dask LocalCluster give the serial result."""
from pathlib import Path

import numpy as np
import pytest

from hybridcont import load_problem
from hybridcont.explore.basins import BasinJob, BasinSettings, GridAxis, compute_basins, read_basins
from hybridcont.explore.parallel import BARRIER, WAIT, ProcessExecutor, SerialExecutor, Task, run_streaming

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def job():
    prob = load_problem(ROOT / "problems" / "capsule")
    vals = prob.parameter_values("aluminium", {"Pd": "172.4mN", "T": "72.2ms", "D": 0.5})
    return BasinJob(prob, vals, GridAxis.linspace(prob, "Xr", "-1mm", "5mm", 14),
                    GridAxis.linspace(prob, "Vr", "-150mm/s", "150mm/s", 12), {},
                    BasinSettings(chunk=20, seed_points=30))


@pytest.fixture(scope="module")
def serial(job):
    return compute_basins(job, executor="serial", progress=False)


def _same(a, b):
    np.testing.assert_array_equal(a.labels, b.labels)
    assert [(x.k, x.description, round(x.quantity("Vavg"), 8)) for x in a.attractors] == \
           [(x.k, x.description, round(x.quantity("Vavg"), 8)) for x in b.attractors]


def _square(x):
    return x * x


def test_run_streaming_order_barrier_and_wait():
    got = []
    state = {"n": 0}

    def tasks():
        yield Task(2)
        yield BARRIER
        assert got == [4]  # the barrier waited for the first result
        yield Task(lambda: 3)
        yield WAIT
        yield Task(5, local=True)

    run_streaming(SerialExecutor(), _square, tasks(), lambda r: got.append(r), progress=False)
    assert got == [4, 9, 25]
    ex = ProcessExecutor(2)
    try:
        got.clear()
        run_streaming(ex, _square, (Task(i) for i in range(20)), lambda r: got.append(r), progress=False)
    finally:
        ex.close()
    assert sorted(got) == [i * i for i in range(20)]
    assert state["n"] == 0


def test_process_pool_equals_serial(job, serial, tmp_path):
    ex = ProcessExecutor(2)
    try:
        res = compute_basins(job, executor=ex, out=tmp_path / "p.h5", progress=False)
    finally:
        ex.close()
    _same(res, serial)
    _same(read_basins(tmp_path / "p.h5"), serial)


def test_dask_local_cluster_equals_serial(job, serial, tmp_path):
    distributed = pytest.importorskip("distributed")
    from hybridcont.explore.parallel import DaskExecutor

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        # by scheduler address, as the CLI does
        ex = DaskExecutor(scheduler=cl.scheduler_address)
        try:
            res = compute_basins(job, executor=ex, out=tmp_path / "d.h5", progress=False)
        finally:
            ex.close()
    _same(res, serial)
    _same(read_basins(tmp_path / "d.h5"), serial)


def test_dask_bad_scheduler_is_input_error():
    pytest.importorskip("distributed")
    from hybridcont.errors import InputError
    from hybridcont.explore.parallel import DaskExecutor, make_executor

    with pytest.raises(InputError, match="--scheduler"):
        make_executor("dask")
    with pytest.raises(InputError, match="cannot connect"):
        DaskExecutor(scheduler="tcp://127.0.0.1:1", timeout="1s")
