"""Short capsule continuation runs for the CLI, fault and fuzz tests: the stable non-impacting
orbit at T = 70 ms (aluminium, Pd = 172.4 mN, D = 0.5), continued a few steps in T."""
from pathlib import Path

CAPSULE = Path(__file__).resolve().parents[1] / "problems" / "capsule"

TEMPLATE = '''
problem = "{problem}"
surface = "aluminium"
out = "{out}"
name = "{name}"
[fixed]
Pd = "172.4 mN"
D = 0.5
T = "70 ms"
[continuation]
parameter = "T"
range = ["69.9 ms", "{end}"]
direction = "up"
[start]
x0 = {{Xr = "1.57 mm", Vr = "-108.6 mm/s"}}
periods = 200
[settings]
{settings}
'''


def capsule_run(out, *, name="short", end="70.5 ms", settings="ds = 0.05\nds_max = 0.2\nmax_steps = 8",
                extra="") -> str:
    """The text of a short run file writing ``out``."""
    return TEMPLATE.format(problem=CAPSULE, out=out, name=name, end=end, settings=settings) + extra
