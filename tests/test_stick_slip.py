"""The stick-slip problem (problems/stick_slip: a forced block on a moving belt) and the end of an
orbit family at a discontinuity of the flow.

Going up in the drive period T, the zero-duration stick visit after the forward slip starts to
last at T* = 12.1198544 s while the force the stick needs is *falling* through the static limit:
once the block sticks it stays stuck for about 1.5 s, so the periodic orbit jumps to another
family there (the promoted short stick has a negative duration).  The branch must end at T* with
the end 'discontinuity' and not go on with orbits whose stick is entered above the release force.

Independent truths: the closed-form force at the stored end orbit (zero at the visit, falling
along the stick's flow), and simulations from the branch's orbit on both sides of T*: below T*
the simulated attractor is the branch's orbit (no lasting stick after the forward slip), above
T* the block sticks there for a finite time."""
from pathlib import Path

import json

import numpy as np
import pytest

import hybridcont as hc
from hybridcont.status import Status

ROOT = Path(__file__).resolve().parents[1]
PROBLEM = str(ROOT / "problems" / "stick_slip")
A, C, MUS, VB = 2.0, 0.05, 1.0, 0.5


def _force(X, T):
    """The force friction must balance, A cos(2 pi s / T) - x - c v, at states X (rows x, v, s)."""
    X = np.atleast_2d(X)
    return A * np.cos(2 * np.pi * X[:, 2] / T) - X[:, 0] - C * X[:, 1]


def _stick_after_forward(prob, T, x0):
    """Duration of the stick phase that follows the forward slip in the simulated attractor."""
    res = hc.simulate_problem(prob, T=T, x0=x0, periods=300)
    segs = [(sg.mode, sg.duration) for sg in res.steady.segments]
    out = [segs[(i + 1) % len(segs)][1] for i, (m, _) in enumerate(segs)
           if m == "fwd" and segs[(i + 1) % len(segs)][0] == "stick"]
    return max(out, default=0.0), segs


@pytest.fixture(scope="module")
def branch(tmp_path_factory):
    prob = hc.load_problem(PROBLEM)
    out = tmp_path_factory.mktemp("stick_slip") / "T.h5"
    br = hc.continue_branch(prob, parameter="T", range=["11 s", "12.5 s"],
                            fixed={"T": "11.9 s"}, start={"x0": {"x": "0 m", "v": "0.5 m/s", "s": "0 s"},
                                                          "periods": 200},
                            settings={"ds": 0.01, "ds_max": 0.3}, out=str(out), name="T")
    return prob, br


def test_the_family_ends_at_the_discontinuity(branch):
    prob, br = branch
    cov = json.loads(br.attrs["coverage"])
    ends = {e["direction"]: e for e in cov["ends"]}
    assert ends["up"]["status"] == Status.DISCONTINUITY and ends["up"]["reason"] == "discontinuity", ends["up"]
    assert ends["down"]["reason"] == "range"
    assert not cov["failed"]
    T_end = float(np.max(br.param))
    ms = [s for s in br.special_points("MS") if abs(s.param - T_end) < 1e-9]
    assert ms, "the branch ends at its located MS point, not beyond it"
    # the end orbit: the force at the forward slip's end (the visit) is the static limit, falling
    pr = br.profile(ms[0].name)
    k = pr["modes"].index("fwd")
    assert [tuple(v) for v in pr["vias"][k]] == [("stick", "slip_bwd")]
    x, v, s = np.asarray(pr["segments"][k])[-1]
    assert abs(v - VB) < 1e-10
    assert abs(_force([x, v, s], T_end)[0] - MUS) < 1e-8
    rate = -A * 2 * np.pi / T_end * np.sin(2 * np.pi * s / T_end) - VB  # d/dt along the stick: x' = vb, v' = 0
    assert rate < -0.1
    # every point of the branch is a valid orbit: no stick entered with the force above the limit
    for i in br.profiles:
        pr = br.profile(i)
        for mode, X in zip(pr["modes"], pr["segments"]):
            if mode == "stick":
                assert np.all(np.abs(_force(np.asarray(X), pr["param"])) <= MUS + 1e-7), (i, pr["param"])


def test_simulation_confirms_the_jump(branch):
    prob, br = branch
    T_end = float(np.max(br.param))
    pr = br.profile([s for s in br.special_points("MS") if abs(s.param - T_end) < 1e-9][0].name)
    x0 = _x0(pr)
    below, segs_b = _stick_after_forward(prob, T_end - 0.003, x0)
    above, segs_a = _stick_after_forward(prob, T_end + 0.003, x0)
    assert below < 1e-9, segs_b   # slips on through the stick: the branch's orbit
    assert above > 0.5, segs_a    # sticks for a finite time at once: another family
    # below T*, the branch's orbits are the attractors the simulation keeps
    for i in br.profiles:
        pr = br.profile(i)
        if T_end - 0.2 < pr["param"] < T_end - 1e-3:
            res = hc.simulate_problem(prob, T=pr["param"], x0=_x0(pr), periods=50)
            z = np.asarray(pr["segments"][0])[0]
            assert np.max(np.abs(res.steady.z_start - z)) < 1e-7 * (1 + np.max(np.abs(z))), (pr["param"], res.steady.z_start, z)


def _x0(pr):
    x, v, s = (float(c) for c in np.asarray(pr["segments"][0])[0])
    return {"x": f"{x!r} m", "v": f"{v!r} m/s", "s": f"{s!r} s"}


def test_profiles_with_rounding_level_negative_durations_read_back(branch, tmp_path):
    """A segment that shrinks to zero at an MS point is stored at its rounding level (-8.6e-15 of
    a 10 s period seen on this problem): the file stays readable; a clearly negative one is malformed."""
    import shutil

    import h5py

    from hybridcont.errors import InputError
    from hybridcont.io.hdf5 import read_profile

    _, br = branch
    path = tmp_path / "copy.h5"
    shutil.copy(br.path, path)
    i = br.profiles[0]
    with h5py.File(path, "r+") as f:
        g = f[f"branches/{br.name}/profiles/{i}"]
        d = json.loads(g.attrs["durations"])
        total = sum(d)
        g.attrs["durations"] = json.dumps([-1e-15 * total] + d[1:])
    assert read_profile(path, br.name, i)["durations"][0] < 0
    with h5py.File(path, "r+") as f:
        f[f"branches/{br.name}/profiles/{i}"].attrs["durations"] = json.dumps([-1e-6 * total] + d[1:])
    with pytest.raises(InputError, match="malformed"):
        read_profile(path, br.name, i)
