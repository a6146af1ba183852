"""A straight tool line whose joint curve bends past a limit between two samples is refused.

The planner samples a line every 25 mm; the controller solves it every sampling period (1 mm at
100 mm/s).  A joint that reaches a limit between two samples lying inside it made the emulated
controller refuse a line the planner had released (paper verify seeds 308 and 4850 of
10 000, "straight line not trackable"); the path model now refuses it first.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cospace.protocol.commands import PtpMove
from cospace.robots.cell import load_cell
from cospace.server.core import paths
from cospace.server.core.cell_model import CellModel
from cospace.server.core.paths import PathError, _limit_excess, _LinearConfigAt, sweep_linear
from cospace.sim_backend.controller import EmulatedController
from cospace.sim_backend.sim_events import Done, Failed

from .conftest import CELLS

# (arm2's start q in rad, target X_BT in arm2's base frame) of the two verify seeds: 308 passes
# joint 4's limit by 0.009 deg at 44 % of the line, 4850 ends 0.002 deg past it.
SEED_308 = (
    [0.10616756028215839, 0.40172392954787034, 0.5923002895497147, -3.052030871197453,
     1.709592998787378, 0.18952757719690125],
    [[0.9680770819686215, -0.21188511114029365, 0.13390841289547212, -0.12231019666690085],
     [-0.18312324137673483, -0.9626628993474845, -0.19936404060806237, -0.21004515803002607],
     [0.17115093290659258, 0.16847801606429377, -0.9707329788712459, 0.27679810978163366],
     [0.0, 0.0, 0.0, 1.0]],
)  # fmt: skip
SEED_4850 = (
    [-1.0022995861163109, 0.13030077722536412, -0.020744245967293046, 3.1156911035212804,
     1.4287349757018146, -0.6270246969112844],
    [[0.8844829865764104, -0.46656792563732913, 0.002053587921922508, -0.028430354057996488],
     [-0.4664901988052051, -0.8842358665689928, 0.022667745623740354, -0.31924093041853135],
     [-0.008760186958826417, -0.021007213986201822, -0.9997409444876129, 0.21153153974659022],
     [0.0, 0.0, 0.0, 1.0]],
)  # fmt: skip
LINES = {"seed 308 (between samples)": SEED_308, "seed 4850 (at the target)": SEED_4850}


@pytest.mark.parametrize("name", sorted(LINES))
def test_a_line_the_controller_cannot_follow_past_a_joint_limit_is_refused(
    paper_cell: CellModel, name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    q0_list, X_BT_list = LINES[name]
    q0, X_BT = np.array(q0_list), np.array(X_BT_list)
    arm = paper_cell.arms[paper_cell.arm_index("arm2")]
    X_WT = arm.kin.X_WB @ X_BT
    # the controller refuses the line ...
    config = load_cell(CELLS / "paper.toml")
    ctrl = EmulatedController(config.arm("arm2"), config.timing, q0)
    ctrl.receive(PtpMove("m", X_WT=X_WT), 0.0)
    events = []
    k = 1
    while ctrl.busy and k < 3000:
        events.extend(ctrl.step(k))
        k += 1
    assert not any(isinstance(e, Done) for e in events)
    failed = [e for e in events if isinstance(e, Failed)]
    assert failed and "not trackable" in failed[0].reason
    # ... and so does the path model, naming the joint and the limit
    with pytest.raises(PathError, match=r"joint 4's limit \([+-]180\.00 deg\)"):
        sweep_linear(arm.kin, paper_cell.grid, q0, X_WT)
    # every 25 mm sample lies inside the limits: only the check between them sees it
    monkeypatch.setattr(paths, "_check_limits_between", lambda *a: None)
    sweep = sweep_linear(arm.kin, paper_cell.grid, q0, X_WT)
    assert bool(((sweep.q >= arm.kin.q_lower - 1e-9) & (sweep.q <= arm.kin.q_upper + 1e-9)).all())


def test_the_excursion_between_sub_samples_is_estimated_by_a_parabola() -> None:
    lo, hi = np.array([-1.0]), np.array([1.0])
    x = np.linspace(0.0, 1.0, 17)
    # a joint curve peaking at 1 + 1e-4 rad halfway between two sub-samples
    peak = 0.5 + 0.5 / 16
    q = (1.0 + 1e-4 - 4.0 * (x - peak) ** 2)[None, :, None]
    sampled = float(np.max(q - hi))
    assert sampled < 0.0  # every sub-sample is inside the limit ...
    excess = _limit_excess(q, lo, hi)
    assert float(excess.max()) == pytest.approx(1e-4, rel=1e-6)  # ... the parabola is not
    # a curve inside the limits stays a (negative) margin, at the lower limit too
    inside = (-0.9 + 0.5 * (x - 0.5) ** 2)[None, :, None]
    assert float(_limit_excess(inside, lo, hi).max()) == pytest.approx(-0.1, abs=1e-12)


def test_a_line_near_a_limit_but_inside_it_is_kept(paper_cell: CellModel) -> None:
    """The seed 308 line cut short before joint 4 reaches its limit: looked at, and kept."""
    q0_list, X_BT_list = SEED_308
    q0, X_BT = np.array(q0_list), np.array(X_BT_list)
    arm = paper_cell.arms[paper_cell.arm_index("arm2")]
    line = _LinearConfigAt(arm.kin, arm.kin.fk(q0), arm.kin.X_WB @ X_BT)
    X_short = line.pose(0.4)  # joint 4 then 0.06 deg inside -180 deg, and not past it before
    sweep = sweep_linear(arm.kin, paper_cell.grid, q0, X_short)
    margin = np.minimum(sweep.q - arm.kin.q_lower, arm.kin.q_upper - sweep.q)
    assert 0.0 < float(margin.min()) < math.radians(0.1)  # the check looked at it, and kept it
