"""Closed-form IK (server.core.analytic_ik) of the spherical-wrist arms (HP3J, UPJ) and of the
UR arms (offset wrist): every solution reaches the pose, the true one is among them, arms of
the other structure are recognised as unfit, following a line gives the samples damped least
squares gives (within its tolerance), and a UR sweep occupies what it did with DLS alone."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from cospace.clients.scenarios.table3 import TABLE3
from cospace.robots.cell import load_cell
from cospace.robots.description import TOOL_FRAME, load_robot
from cospace.robots.frames import tool_pose_mm_deg
from cospace.server.core.analytic_ik import OffsetWristIk, SphericalWristIk, closed_form_ik
from cospace.server.core.cell_model import CellModel
from cospace.server.core.paths import PathError, _follow_iterative, _LinearConfigAt

SEED = np.array([0.0, 0.3, -0.3, 0.0, -1.2, 0.0])


@pytest.mark.parametrize("model", ["hp3j", "upj"])
def test_solutions_reach_the_pose_and_contain_the_true_one(model: str) -> None:
    m = load_robot(model).build_pin_model()
    d = m.createData()
    fid = m.getFrameId(TOOL_FRAME)
    ik = SphericalWristIk.from_model(m, fid)
    assert ik is not None
    rng = np.random.default_rng(8)
    qs = rng.uniform(m.lowerPositionLimit, m.upperPositionLimit, size=(200, 6))
    qs[:10, 4] = 0.0  # wrist singular: joint 4 takes the seed's value
    R = np.empty((len(qs), 3, 3))
    p = np.empty((len(qs), 3))
    for i, q in enumerate(qs):
        pin.forwardKinematics(m, d, q)
        f = pin.updateFramePlacement(m, d, fid)
        R[i], p[i] = f.rotation, f.translation
    sol, ok = ik.solutions(R, p, qs)
    for i in range(len(qs)):
        nearest = np.inf
        for j in np.flatnonzero(ok[i]):
            pin.forwardKinematics(m, d, sol[i, j])
            f = pin.updateFramePlacement(m, d, fid)
            assert np.linalg.norm(f.translation - p[i]) < 1e-9
            assert np.linalg.norm(pin.log3(f.rotation.T @ R[i])) < 1e-9
            dq = sol[i, j] - qs[i]
            nearest = min(nearest, float(np.abs(dq - 2 * np.pi * np.round(dq / 2 / np.pi)).max()))
        assert nearest < 1e-6


@pytest.mark.parametrize("model", ["ur3", "ur5"])
def test_offset_wrist_has_no_closed_form(model: str) -> None:
    m = load_robot(model).build_pin_model()
    assert SphericalWristIk.from_model(m, m.getFrameId(TOOL_FRAME)) is None


@pytest.mark.parametrize("name", ["arm1", "arm2"])
def test_following_a_line_matches_damped_least_squares(paper_cell: CellModel, name: str) -> None:
    arm = paper_cell.arm_index(name)
    kin = paper_cell.arms[arm].kin
    poses = [tool_pose_mm_deg(*pose) for _, pose in TABLE3[name]]
    q0 = kin.ik(poses[0], SEED).q
    assert q0 is not None
    for X1 in poses[1:]:
        cfg = _LinearConfigAt(kin, kin.fk(q0), X1)
        s = np.linspace(0.0, 1.0, 13)
        R, p = cfg.poses(s[1:])
        got = kin.ik_follow(R, p, q0)
        assert got is not None and got[1].all()
        dls = np.stack(_follow_iterative(cfg, q0, s))[1:]
        assert float(np.abs(got[0] - dls).max()) < 1e-3
        for qi, Ri, pi in zip(got[0], R, p, strict=True):
            X = kin.fk(qi)
            assert np.linalg.norm(X[:3, 3] - pi) < 1e-9
            assert np.linalg.norm(pin.log3(X[:3, :3].T @ Ri)) < 1e-9
        q0 = got[0][-1]


# ------------------------------------------------------------------ UR arms (offset wrist)
FloatArray = np.ndarray


@pytest.fixture(scope="module")
def ur_cell() -> CellModel:
    return CellModel(load_cell("ur_pair"))


def _tool_poses(m: pin.Model, qs: FloatArray) -> tuple[FloatArray, FloatArray]:
    d = m.createData()
    fid = m.getFrameId(TOOL_FRAME)
    R = np.empty((len(qs), 3, 3))
    p = np.empty((len(qs), 3))
    for i, q in enumerate(qs):
        pin.forwardKinematics(m, d, q)
        f = pin.updateFramePlacement(m, d, fid)
        R[i], p[i] = f.rotation, f.translation
    return R, p


def _check_solutions(m: pin.Model, ik: OffsetWristIk, qs: FloatArray) -> FloatArray:
    """Every existing solution of the poses of ``qs`` reaches the pose to 1e-9 (m, rad) and the
    true ``qs[i]`` is among them (whole turns folded); returns ``ok`` (k, 8)."""
    R, p = _tool_poses(m, qs)
    sol, ok = ik.solutions(R, p, qs)
    assert sol.shape == (len(qs), 8, 6) and ok.shape == (len(qs), 8)
    assert np.all(np.abs(sol) <= np.pi + 1e-12)
    got_R, got_p = _tool_poses(m, sol[ok])
    err_p = np.linalg.norm(got_p - np.repeat(p, ok.sum(axis=1), axis=0), axis=1)
    R_ref = np.repeat(R, ok.sum(axis=1), axis=0)
    err_R = [np.linalg.norm(pin.log3(a.T @ b)) for a, b in zip(got_R, R_ref, strict=True)]
    assert float(err_p.max()) < 1e-9 and max(err_R) < 1e-9
    dq = sol - qs[:, None, :]
    dq -= 2 * np.pi * np.round(dq / (2 * np.pi))
    nearest = np.where(ok, np.abs(dq).max(axis=2), np.inf).min(axis=1)
    assert float(nearest.max()) < 1e-6
    return ok


@pytest.mark.parametrize("model", ["ur5", "ur3"])
def test_ur_solutions_reach_the_pose_and_contain_the_true_one(model: str) -> None:
    """Random configurations (a few with the wrist singular, joint 5 at 0 or pi: there joint 4
    takes the seed's value): every solution of every branch is exact against Pinocchio's FK."""
    m = load_robot(model).build_pin_model()
    ik = OffsetWristIk.from_model(m, m.getFrameId(TOOL_FRAME))
    assert ik is not None
    rng = np.random.default_rng(19)
    qs = rng.uniform(m.lowerPositionLimit, m.upperPositionLimit, size=(300, 6))
    qs[:10, 4] = 0.0
    qs[10:20, 4] = np.pi
    ok = _check_solutions(m, ik, qs)
    # all eight branches occur, and a pose with all eight has eight different solutions
    assert ok.any(axis=0).all()
    assert int(ok.all(axis=1).sum()) > 100
    full = 20 + np.flatnonzero(ok[20:].all(axis=1))[0]  # not wrist-singular
    R, p = _tool_poses(m, qs[full : full + 1])
    sol = ik.solutions(R, p, qs[full : full + 1])[0][0]
    gaps = np.abs(sol[:, None, :] - sol[None, :, :]).max(axis=2) + np.eye(8)
    assert float(gaps.min()) > 1e-3


def test_ur_solutions_out_of_reach_do_not_exist() -> None:
    m = load_robot("ur5").build_pin_model()
    ik = OffsetWristIk.from_model(m, m.getFrameId(TOOL_FRAME))
    assert ik is not None
    R = np.broadcast_to(np.diag([1.0, -1.0, -1.0]), (3, 3, 3))
    p = np.array([[2.0, 0.0, 0.3], [0.0, 0.0, 0.3], [0.0, 0.05, 1.5]])  # far; on axis 1; above
    assert not ik.solutions(R, p, np.zeros((3, 6)))[1].any()


def test_the_lateral_offset_is_read_from_the_model() -> None:
    """A UR5 with its lateral (y) joint offsets removed still has the structure: the solver
    takes ``d = 0`` from the model and stays exact."""
    m = load_robot("ur5").build_pin_model()
    for j in range(1, 7):
        M = m.jointPlacements[j]
        t = np.array(M.translation)
        t[1] = 0.0
        m.jointPlacements[j] = pin.SE3(M.rotation, t)
    ik = OffsetWristIk.from_model(m, m.getFrameId(TOOL_FRAME))
    assert ik is not None and ik.lateral == 0.0
    rng = np.random.default_rng(3)
    _check_solutions(m, ik, rng.uniform(-np.pi, np.pi, size=(100, 6)))


@pytest.mark.parametrize("model", ["hp3j", "upj"])
def test_spherical_wrist_has_no_offset_wrist_solver(model: str) -> None:
    m = load_robot(model).build_pin_model()
    fid = m.getFrameId(TOOL_FRAME)
    assert OffsetWristIk.from_model(m, fid) is None
    assert isinstance(closed_form_ik(m, fid), SphericalWristIk)


@pytest.mark.parametrize("joint", [2, 4, 5, 6])
def test_a_tilted_axis_is_not_ur_structure(joint: int) -> None:
    """Tilting one joint's axis by 1 mrad (its children kept where they were) breaks a parallel
    or perpendicular pair: no closed form, so the arm keeps damped least squares."""
    m = load_robot("ur5").build_pin_model()
    fid = m.getFrameId(TOOL_FRAME)
    assert isinstance(closed_form_ik(m, fid), OffsetWristIk)
    tilt = pin.SE3(pin.exp3(np.array([1e-3, 0.0, 0.0])), np.zeros(3))  # about local x
    m.jointPlacements[joint] = m.jointPlacements[joint] * tilt
    if joint < 6:
        m.jointPlacements[joint + 1] = tilt.inverse() * m.jointPlacements[joint + 1]
    assert OffsetWristIk.from_model(m, fid) is None
    assert closed_form_ik(m, fid) is None


def _random_line(
    rng: np.random.Generator, cell: CellModel, arm: int
) -> tuple[FloatArray, FloatArray]:
    """A start configuration near the arm's home and a tool target up to ~0.3 m away (W)."""
    a = cell.arms[arm]
    q0 = np.clip(a.home_q + rng.normal(0.0, 0.5, 6), a.kin.q_lower, a.kin.q_upper)
    X1 = a.kin.fk(q0)
    X1[:3, 3] += rng.normal(0.0, 0.15, 3)
    return q0, X1


@pytest.mark.parametrize("arm", [0, 1])
def test_ur_following_a_line_matches_damped_least_squares(ur_cell: CellModel, arm: int) -> None:
    """Random straight tool lines: where the closed form follows a line inside the limits, its
    samples are those damped least squares seeded by the previous sample reaches (same branch,
    within DLS's tolerance), and exact."""
    kin = ur_cell.arms[arm].kin
    assert isinstance(kin.closed_form, OffsetWristIk)
    rng = np.random.default_rng(40 + arm)
    followed = 0
    for _ in range(40):
        q0, X1 = _random_line(rng, ur_cell, arm)
        cfg = _LinearConfigAt(kin, kin.fk(q0), X1)
        s = np.linspace(0.0, 1.0, 13)
        R, p = cfg.poses(s[1:])
        got = kin.ik_follow(R, p, q0)
        assert got is not None
        if not got[1].all():
            continue
        try:
            dls = np.stack(_follow_iterative(cfg, q0, s))[1:]
        except PathError:
            continue
        if float(np.abs(np.diff(dls, axis=0)).max()) > 0.35:
            continue  # DLS jumped (a singularity on the way): the planner refuses such lines
        assert float(np.abs(got[0] - dls).max()) < 1e-3
        for qi, Ri, pi in zip(got[0], R, p, strict=True):
            X = kin.fk(qi)
            assert np.linalg.norm(X[:3, 3] - pi) < 1e-9
            assert np.linalg.norm(pin.log3(X[:3, :3].T @ Ri)) < 1e-9
        followed += 1
    assert followed >= 20


def test_ur_follow_unwraps_across_pi_only_where_the_limits_allow() -> None:
    """Joint 6 turning through +pi: with the joint-limited model (+-pi) the samples past pi are
    outside the limits (no wrap to -pi, which would be a jump); with +-2pi limits they are
    inside and the path is continuous."""
    m = load_robot("ur5").build_pin_model()
    fid = m.getFrameId(TOOL_FRAME)
    q_start = np.array([0.3, -1.2, 1.5, -1.9, -1.5708, np.pi - 0.2])
    qs = q_start + np.outer(np.linspace(0.05, 0.4, 8), np.eye(6)[5])
    R, p = _tool_poses(m, qs)
    ik = OffsetWristIk.from_model(m, fid)
    assert ik is not None
    q, ok = ik.follow(R, p, q_start)
    assert np.allclose(q, qs, atol=1e-9)
    assert ok.tolist() == (qs[:, 5] <= np.pi).tolist()
    m.lowerPositionLimit = np.full(6, -2 * np.pi)
    m.upperPositionLimit = np.full(6, 2 * np.pi)
    wide = OffsetWristIk.from_model(m, fid)
    assert wide is not None
    q, ok = wide.follow(R, p, q_start)
    assert ok.all() and np.allclose(q, qs, atol=1e-9)


@pytest.mark.parametrize("arm", [0, 1])
def test_ur_sweeps_occupy_what_damped_least_squares_gave(ur_cell: CellModel, arm: int) -> None:
    """The sweep of random straight tool moves with the closed form against the same move with
    damped least squares only (``closed_form`` set to None): both refuse the same moves; the
    others have the same samples within DLS's tolerance (1e-3 rad), and the same elements but
    for a few at the knife edge: DLS stops within 10 µm of each pose, the closed form does not,
    and an element whose distance to a sphere is within that of its reach, or a sphere chord
    within that of MAX_SPHERE_STEP (one refinement more or less), can change."""
    kin = ur_cell.arms[arm].kin
    cf = kin.closed_form
    assert cf is not None
    rng = np.random.default_rng(70 + arm)
    same = compared = 0
    for _ in range(40):
        q0, X1 = _random_line(rng, ur_cell, arm)
        got: list[object] = []
        for solver in (cf, None):
            kin.closed_form = solver
            ur_cell.clear_caches()
            try:
                got.append(ur_cell.sweep(arm, q0, X_target=X1))
            except PathError as e:
                got.append(e)
            finally:
                kin.closed_form = cf
        a, b = got
        assert isinstance(a, PathError) == isinstance(b, PathError)
        if isinstance(a, PathError) or isinstance(b, PathError):
            continue
        compared += 1
        if len(a.q) == len(b.q):
            assert float(np.abs(a.q - b.q).max()) < 1e-3
        diff = np.setxor1d(a.elements, b.elements)
        assert diff.size <= max(10, a.elements.size // 200)
        same += int(diff.size == 0)
    assert compared >= 15
    assert same >= 0.75 * compared


@pytest.mark.parametrize("method", ["allocation", "guarded"])
def test_a_cyclic_program_repeats_its_sweeps_exactly_from_its_second_round(
    paper_cell: CellModel, method: str
) -> None:
    """Back and forth between two tool poses: the closed-form end configuration is a function
    of the target alone (not of the bits of the start the path began from), so from the second
    round on every move starts where that move started before and its sweep is the cached one
    (before, the end drifted in its last bits for ~75 rounds, and each of those admissions was
    cold: ``bench latency``'s repeated-admission p99)."""
    from cospace.protocol.commands import PtpMove
    from cospace.server.core.methods import make_method
    from cospace.server.core.planner import Planner
    from cospace.server.harness import latency as L

    cell = paper_cell
    cell.clear_caches()
    qa = L.start_configuration(cell, "arm1", L.A1)
    targets = [L.tool_pose_mm_deg(*L.B1), L.tool_pose_mm_deg(*L.A1)]
    p = Planner(cell, make_method(method))
    p.feedback("arm1", qa, 0.0, seq=0)
    p.feedback("arm2", L.start_configuration(cell, "arm2", L.P2), 0.0, seq=0)
    sweeps = []
    for i in range(8):
        assert p.submit("arm1", PtpMove(f"m{i}", X_WT=targets[i % 2]), 1.0 + i)
        sweeps.append(p.arm("arm1").inflight_sweep)
        p.motion_done("arm1", f"m{i}", 1.5 + i)
    # the end of every move to B is the same array of floats, whatever it started from
    ends_b = [s.q[-1] for s in sweeps[0::2]]
    assert all(np.array_equal(ends_b[0], e) for e in ends_b)
    # and from the second round on (the first move began at the bench's own start), each move
    # is the very sweep computed before
    for i in range(3, 8):
        assert sweeps[i] is sweeps[i - 2], i
